"""The per-lane encoder (section 2.2.2).

`MapEncoder` is the PointNet-style lane-segment encoder on flat rows ``[N, P, C]``: the model
feeds it only the real lanes of a padded batch. The per-agent encoder (section 2.2.1) is
LaneGCN's ActorNet, shared with LaneGCN: `trajbench.predictors.modules.ActorEncoder`.
"""

from __future__ import annotations

import torch
from torch import nn


def _linear_norm_relu(c_in: int, c_out: int) -> list[nn.Module]:
    return [nn.Linear(c_in, c_out), nn.LayerNorm(c_out), nn.ReLU()]


class PointAggregateBlock(nn.Module):
    """Per-point MLP, max-pool over points, concat the pooled vector, MLP, residual LayerNorm."""

    def __init__(self, d: int, pool_out: bool) -> None:
        super().__init__()
        self.pool_out = pool_out
        self.fc1 = nn.Sequential(*_linear_norm_relu(d, d), *_linear_norm_relu(d, d))
        self.fc2 = nn.Sequential(*_linear_norm_relu(2 * d, d), *_linear_norm_relu(d, d))
        self.norm = nn.LayerNorm(d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.fc1(x)  # [N, P, d]
        pooled = h.amax(dim=1, keepdim=True).expand_as(h)
        out = self.norm(x + self.fc2(torch.cat([h, pooled], dim=-1)))
        return out.amax(dim=1) if self.pool_out else out


class MapEncoder(nn.Module):
    """``[N, P, C_in]`` lane-segment points → ``[N, d]``."""

    def __init__(self, c_in: int, d: int = 128) -> None:
        super().__init__()
        self.proj = nn.Sequential(*_linear_norm_relu(c_in, d))
        self.aggre1 = PointAggregateBlock(d, pool_out=False)
        self.aggre2 = PointAggregateBlock(d, pool_out=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.aggre2(self.aggre1(self.proj(x)))
