"""``constant_velocity``: a training-free sanity floor for every table.

Per agent, the velocity is the displacement between its last two observed positions (agent-local
frame, divided by the time between them). K modes roll that velocity forward with a spread of
speed factors and constant yaw rates (a unicycle with fixed turn rate); the mode probabilities
are a fixed prior. Agents with a single observation stand still.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict

from trajbench.forecast import Forecast, Predictor
from trajbench.metrics.difficulty import last_observed_velocity
from trajbench.registry import PREDICTORS


@dataclass(frozen=True)
class ConstantVelocityConfig:
    """Mode set of the constant-velocity baseline.

    ``speed_factors`` and ``yaw_rates`` (rad/s) define one mode each; ``prior`` their
    probabilities (normalised). ``dt`` is the sampling period (s), ``future_steps`` the horizon.
    """

    speed_factors: tuple[float, ...] = (1.0, 1.0, 1.0, 0.75, 1.25, 0.3)
    yaw_rates: tuple[float, ...] = (0.0, 0.2, -0.2, 0.0, 0.0, 0.0)
    prior: tuple[float, ...] = (0.35, 0.15, 0.15, 0.15, 0.12, 0.08)
    dt: float = 0.1
    future_steps: int = 30


class ConstantVelocity(Predictor):
    """K unicycle roll-outs of each agent's last observed velocity."""

    config_class = ConstantVelocityConfig
    consumes = ("agents/past", "agents/past_mask")
    #: non-persistent buffers ``[K]``: mode prior (normalised), speed factors, yaw rates (rad/s)
    prior: torch.Tensor
    speed: torch.Tensor
    yaw: torch.Tensor

    def __init__(self, config: ConstantVelocityConfig = ConstantVelocityConfig()) -> None:
        super().__init__()
        if not len(config.speed_factors) == len(config.yaw_rates) == len(config.prior):
            raise ValueError("speed_factors, yaw_rates and prior must have one entry per mode")
        self.config = config
        prior = torch.tensor(config.prior, dtype=torch.float32)
        self.register_buffer("prior", prior / prior.sum(), persistent=False)
        self.register_buffer("speed", torch.tensor(config.speed_factors), persistent=False)
        self.register_buffer("yaw", torch.tensor(config.yaw_rates), persistent=False)

    def velocity(self, past: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``[B, A, 2]`` velocity (m/s) from the last two valid steps of ``past [B, A, T, 2]``."""
        b, a, t, _ = past.shape
        per_step, _, _, _ = last_observed_velocity(past.reshape(b * a, t, 2),
                                                   mask.reshape(b * a, t))
        return per_step.reshape(b, a, 2) / self.config.dt

    def forward(self, batch: TensorDict) -> Forecast:
        past, mask = batch["agents", "past"], batch["agents", "past_mask"]
        b, a = past.shape[:2]
        vel = self.velocity(past, mask)  # [B, A, 2], agent-local
        speed = torch.linalg.vector_norm(vel, dim=-1)[..., None] * self.speed  # [B, A, K]
        psi0 = torch.atan2(vel[..., 1], vel[..., 0])[..., None]  # [B, A, 1]
        time = torch.arange(1, self.config.future_steps + 1, device=past.device) * self.config.dt
        heading = psi0[..., None] + self.yaw[:, None] * time  # [B, A, K, T]
        step = speed[..., None] * self.config.dt
        dx = step * torch.cos(heading)
        dy = step * torch.sin(heading)
        origin = past[:, :, -1][:, :, None, None]  # last observed position (padded-held)
        trajs = torch.stack([dx.cumsum(-1), dy.cumsum(-1)], dim=-1) + origin
        probs = self.prior.expand(b, a, -1)
        return Forecast(trajs=trajs, probs=probs)

    def loss(self, forecast: Forecast, batch: TensorDict) -> dict[str, torch.Tensor]:
        """No trainable parameters: a zero loss that keeps training loops uniform."""
        return {"loss": forecast.trajs.new_zeros(())}


@PREDICTORS.register("constant_velocity", config=ConstantVelocityConfig)
def constant_velocity(config: ConstantVelocityConfig) -> ConstantVelocity:
    """Constant-velocity roll-outs with a spread of speeds and yaw rates (no training)."""
    return ConstantVelocity(config)
