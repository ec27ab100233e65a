"""Trajectory decoders, the reliable-future-trajectory encoder and the difficulty masker.

Sections 2.2.6, 2.2.7, 2.2.9 and 2.3. `ResMLP` is ``W2 [ReLU(LN(W1 f + b1)); f] + b2``.
The decoders predict K endpoints, refine them (the refiner sees a stop-gradient copy), decode
the first ``T - 1`` steps from the feature and the stop-gradient refined endpoint, and append
the endpoint as the last step. The final decoder adds a per-mode classifier and a softmax.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from trajbench.precision import at_least_fp32


class ResMLP(nn.Module):
    """Residual MLP: ``out = layer2([ReLU(norm(layer1(x))); x])`` with hidden width = input."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.layer1 = nn.Linear(c_in, c_in)
        self.norm = nn.LayerNorm(c_in)
        self.layer2 = nn.Linear(2 * c_in, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm(self.layer1(x)))
        return self.layer2(torch.cat([h, x], dim=-1))


class _EndpointDecoder(nn.Module):
    """The decoder body shared by `TrajectoryDecoder` and `FinalDecoder` (`decode`)."""

    def __init__(self, h: int, num_modes: int = 6, t_fut: int = 30) -> None:
        super().__init__()
        self.num_modes = num_modes
        self.t_fut = t_fut
        self.endpoint_predictor = ResMLP(h, num_modes * 2)
        self.get_trajectory = ResMLP(h + 2, (t_fut - 1) * 2)
        self.endpoint_refiner = ResMLP(h + 2, 2)

    def decode(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``feat [B, A, h]`` → trajectories ``[B, A, K, T, 2]`` and the per-mode decoder input
        ``[B, A, K, h + 2]`` (feature and stop-gradient refined endpoint)."""
        b, a, h = feat.shape
        k = self.num_modes
        endpoint = self.endpoint_predictor(feat).view(b, a, k, 2)
        per_mode = feat[:, :, None, :].expand(b, a, k, h)
        offset = self.endpoint_refiner(torch.cat([per_mode, endpoint.detach()], dim=-1))
        endpoint = endpoint + offset
        mode_input = torch.cat([per_mode, endpoint.detach()], dim=-1)
        body = self.get_trajectory(mode_input).view(b, a, k, self.t_fut - 1, 2)
        return torch.cat([body, endpoint[:, :, :, None, :]], dim=3), mode_input


class TrajectoryDecoder(_EndpointDecoder):
    """``[B, A, h]`` → endpoint-refined trajectories ``[B, A, K, T, 2]`` (first stage)."""

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.decode(feat)[0]


class FinalDecoder(_EndpointDecoder):
    """The decoder body plus the mode classifier: ``[B, A, h]`` → trajectories
    ``[B, A, K, T, 2]`` and mode probabilities ``[B, A, K]`` (softmax over modes)."""

    def __init__(self, h: int, num_modes: int = 6, t_fut: int = 30) -> None:
        super().__init__(h, num_modes, t_fut)
        c = h + 2
        self.cls = nn.Sequential(
            nn.Linear(c, c),
            nn.LayerNorm(c),
            nn.ReLU(),
            nn.Linear(c, c),
            nn.LayerNorm(c),
            nn.ReLU(),
            nn.Linear(c, 1),
        )

    def forward(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        trajs, mode_input = self.decode(feat)
        # softmax over modes in fp32 under bf16 autocast (CPU autocast would run it in bf16 and
        # quantise the probabilities the max-margin loss and brier-minFDE use); a no-op in fp32
        probs = torch.softmax(at_least_fp32(self.cls(mode_input).squeeze(-1)), dim=-1)
        return trajs, probs


class FutureEncoder(nn.Module):
    """Reliable-future-trajectory encoder: ``[B, A, K, T, 2]`` flattened → ``[B, A, d]``."""

    def __init__(self, num_modes: int = 6, t_fut: int = 30, d: int = 128) -> None:
        super().__init__()
        self.get_encoder = ResMLP(num_modes * t_fut * 2, d)

    def forward(self, trajs: torch.Tensor) -> torch.Tensor:
        return self.get_encoder(trajs.flatten(2))


def difficulty_keep(trajs: torch.Tensor, tau: float) -> torch.Tensor:
    """``[B, A]`` bool: mean distance of the K endpoints from their mean is at most `tau`."""
    # the spread and its comparison with tau in fp32 under bf16 autocast (bf16 resolves a
    # spread near 5 m to 0.03 m only, enough to flip decisions); a no-op in fp32
    end = at_least_fp32(trajs[..., -1, :])  # [B, A, K, 2]
    spread = torch.linalg.vector_norm(end - end.mean(dim=2, keepdim=True), dim=-1).mean(dim=-1)
    return spread <= tau
