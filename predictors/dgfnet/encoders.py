"""Per-agent and per-lane encoders (sections 2.2.1 and 2.2.2).

`ActorEncoder` is the 1-D convolutional feature pyramid over time (residual blocks with
single-group GroupNorm, laterals, top-down linear upsampling); `MapEncoder` is the PointNet-style
lane-segment encoder. Both act on flat rows (``[N, C, T]`` / ``[N, P, C]``): the model feeds
them only the real agents and lanes of a padded batch.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def _group_norm(channels: int, num_groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(num_groups, channels), channels)


class Res1d(nn.Module):
    """conv3(stride) → GN → ReLU → conv3 → GN, plus an identity or 1x1-conv shortcut, → ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, num_groups: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.conv2 = nn.Conv1d(c_out, c_out, 3, padding=1, bias=False)
        self.bn1 = _group_norm(c_out, num_groups)
        self.bn2 = _group_norm(c_out, num_groups)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv1d(c_in, c_out, 1, stride=stride, bias=False), _group_norm(c_out, num_groups)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        shortcut = x if self.downsample is None else self.downsample(x)
        return F.relu(out + shortcut)


class ConvNorm1d(nn.Module):
    """conv3 (no bias) → GroupNorm, no activation: the pyramid's lateral connection."""

    def __init__(self, c_in: int, c_out: int, num_groups: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, 3, padding=1, bias=False)
        self.norm = _group_norm(c_out, num_groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.conv(x))


class ActorEncoder(nn.Module):
    """``[N, C_in, T]`` observed history → ``[N, d]`` (the pyramid's feature at the last step)."""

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
