"""The predictor contract: `Forecast` (agent-local output) and `Predictor` (the nn.Module base).

A predictor takes a padded batch (`trajbench.data.batch.collate_scenes`) and returns a `Forecast`:
trajectories ``[B, A, K, T, 2]`` in each agent's local frame and probabilities ``[B, A, K]``,
plus the intermediate outputs its loss needs (``extras``). `forecast_to_city` is the one
converter from a `Forecast` to city-frame trajectories.

Frames (section 1.6): agent-local ``p_l`` → scene ``p_s = p_l @ R(theta_n).T + c_n`` with
``(c_n, theta_n)`` = ``agents/ctrs`` and the angle of ``agents/vecs`` → city
``p = p_s @ rot.T + origin`` with ``scene/origin`` and ``scene/rot``. A mirrored sample
(``scene/mirrored``) is un-mirrored (y → -y in the scene frame) before the last step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import torch
from tensordict import TensorDict
from torch import nn


@dataclass
class Forecast:
    """Predictor output. ``trajs [B, A, K, T, 2]`` agent-local, ``probs [B, A, K]`` (sum 1)."""

    trajs: torch.Tensor
    probs: torch.Tensor
    extras: dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.trajs.dim() != 5 or self.trajs.shape[-1] != 2:
            raise ValueError(f"trajs must be [B, A, K, T, 2], got {tuple(self.trajs.shape)}")
        if self.probs.shape != self.trajs.shape[:3]:
            raise ValueError(f"probs {tuple(self.probs.shape)} != trajs[:3] "
                             f"{tuple(self.trajs.shape[:3])}")


def local_to_scene(trajs: torch.Tensor, ctrs: torch.Tensor, vecs: torch.Tensor) -> torch.Tensor:
    """Agent-local ``[B, A, K, T, 2]`` → scene frame, with ``ctrs``/``vecs [B, A, 2]``."""
    cos, sin = vecs[..., 0], vecs[..., 1]
    norm = torch.sqrt(cos * cos + sin * sin).clamp_min(1e-12)
    cos, sin = (cos / norm)[..., None, None], (sin / norm)[..., None, None]
    x, y = trajs[..., 0], trajs[..., 1]
    # p_l @ R(theta).T = (x cos - y sin, x sin + y cos)
    out = torch.stack([x * cos - y * sin, x * sin + y * cos], dim=-1)
    return out + ctrs[:, :, None, None, :]


def forecast_to_city(forecast: Forecast, batch: TensorDict) -> torch.Tensor:
    """City-frame trajectories ``[B, A, K, T, 2]`` (float64) of `forecast` for `batch`."""
    trajs = forecast.trajs.detach().to(torch.float64)
    agents = batch["agents"]
    scene = local_to_scene(trajs, agents["ctrs"].to(torch.float64),
                           agents["vecs"].to(torch.float64))
    mirrored = batch["scene", "mirrored"].to(scene.device)
    flip = torch.where(mirrored, -1.0, 1.0).to(torch.float64)[:, None, None, None]
    scene = torch.stack([scene[..., 0], scene[..., 1] * flip], dim=-1)
    rot = batch["scene", "rot"].to(torch.float64)  # [B, 2, 2]
    origin = batch["scene", "origin"].to(torch.float64)  # [B, 2]
    return torch.einsum("bakti,bji->baktj", scene, rot) + origin[:, None, None, None, :]


class Predictor(nn.Module):
    """Base class of every predictor plugin.

    Subclasses set ``config_class`` (a dataclass), ``layout`` ("av1" | "av2" | None for any),
    ``consumes`` (the batch keys the forward reads, e.g. ``("agents/history", "rpe")``), and
    implement `forward` (padded batch → `Forecast`) and `loss` (→ dict with a ``"loss"`` entry).
    A predictor whose loss is a sum of batch-wide ratios may also implement ``loss_terms``
    (→ `trajbench.losses.RatioLoss`): DDP then normalises it over the global batch.
    """

    config_class: ClassVar[type | None] = None
    layout: ClassVar[str | None] = None
    consumes: ClassVar[tuple[str, ...]] = ()

    def forward(self, batch: TensorDict) -> Forecast:  # pragma: no cover - abstract
        raise NotImplementedError

    def loss(self, forecast: Forecast, batch: TensorDict) -> dict[str, torch.Tensor]:
        raise NotImplementedError(f"{type(self).__name__} has no training loss")

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)
