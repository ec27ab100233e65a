"""Building blocks shared by several predictors (LaneGCN and the DGFNet family).

* `group_norm`: GroupNorm whose group count divides the channel count.
* `ActorEncoder` (with `Res1d`, `ConvNorm1d`): LaneGCN's ActorNet, the 1-D convolutional feature
  pyramid over an agent's history, ``[N, C_in, T]`` → ``[N, d]``.

Blocks used by a single predictor stay in that predictor's module or package.
"""

from .actor import ActorEncoder, ConvNorm1d, Res1d
from .norm import group_norm

__all__ = ["ActorEncoder", "ConvNorm1d", "Res1d", "group_norm"]
