"""The actor encoder of LaneGCN (ActorNet), also DGFNet's agent encoder (section 2.2.1).

A 1-D convolutional feature pyramid over time: residual blocks with GroupNorm, one lateral per
scale and top-down linear upsampling. It acts on flat rows ``[N, C_in, T]`` (one row per real
agent; the input channels and frame are the caller's) and returns the pyramid's feature at the
last observed step, ``[N, d]``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .norm import group_norm


class Res1d(nn.Module):
    """conv3(stride) → GN → ReLU → conv3 → GN, plus an identity or 1x1-conv shortcut, → ReLU.

    ``[N, c_in, T]`` → ``[N, c_out, ceil(T / stride)]``.
    """

    def __init__(self, c_in: int, c_out: int, stride: int = 1, num_groups: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.conv2 = nn.Conv1d(c_out, c_out, 3, padding=1, bias=False)
        self.bn1 = group_norm(c_out, num_groups)
        self.bn2 = group_norm(c_out, num_groups)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv1d(c_in, c_out, 1, stride=stride, bias=False), group_norm(c_out, num_groups)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        shortcut = x if self.downsample is None else self.downsample(x)
        return F.relu(out + shortcut)


class ConvNorm1d(nn.Module):
    """conv3 (no bias) → GroupNorm, no activation: the pyramid's lateral connection.

    ``[N, c_in, T]`` → ``[N, c_out, T]``.
    """

    def __init__(self, c_in: int, c_out: int, num_groups: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, 3, padding=1, bias=False)
        self.norm = group_norm(c_out, num_groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.conv(x))


class ActorEncoder(nn.Module):
    """``[N, C_in, T]`` observed history → ``[N, d]`` (the pyramid's feature at the last step).

    Scale ``i`` has width ``32 * 2**i`` and halves the time axis for ``i > 0``, so ``T`` must
    be divisible by ``2 ** (n_scales - 1)``.
    """

    def __init__(self, c_in: int, d: int = 128, n_scales: int = 3, num_groups: int = 1) -> None:
        super().__init__()
        widths = [32 * 2**i for i in range(n_scales)]
        groups = []
        c = c_in
        for i, w in enumerate(widths):
            stride = 1 if i == 0 else 2
            groups.append(
                nn.Sequential(Res1d(c, w, stride, num_groups), Res1d(w, w, 1, num_groups))
            )
            c = w
        self.groups = nn.ModuleList(groups)
        self.lateral = nn.ModuleList(ConvNorm1d(w, d, num_groups) for w in widths)
        self.output = Res1d(d, d, 1, num_groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scales = []
        for group in self.groups:
            x = group(x)
            scales.append(x)
        out = self.lateral[-1](scales[-1])
        for i in range(len(scales) - 2, -1, -1):
            out = F.interpolate(out, scale_factor=2.0, mode="linear", align_corners=False)
            out = out + self.lateral[i](scales[i])
        return self.output(out)[:, :, -1]
