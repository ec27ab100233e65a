"""My predictor: a minimal trajbench predictor (an MLP over each agent's history, AV1 layout)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from trajbench.forecast import Forecast, Predictor
from trajbench.losses import (
    last_valid_step,
    max_margin_classification,
    smooth_l1_regression,
    winner_take_all,
)


@dataclass(frozen=True)
class MyPredictorConfig:
    """Sizes of the model (the defaults match the AV1 feature layout: 3 x 20 history)."""

    in_actor: int = 3  # channels of agents/history (AV1: dx, dy, valid)
    t_obs: int = 20  # observed steps of agents/history
    t_fut: int = 30  # predicted steps
    num_modes: int = 6
    hidden: int = 128
    cls_coef: float = 0.1


class MyPredictor(Predictor):
    """Per agent: history MLP, scene context by a masked max-pool, K trajectories + scores."""

    config_class = MyPredictorConfig
    layout = "av1"
    consumes = ("agents/history", "agents/mask")

    def __init__(self, config: MyPredictorConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or MyPredictorConfig()
        h, k, t = cfg.hidden, cfg.num_modes, cfg.t_fut
        self.encode = nn.Sequential(
            nn.Linear(cfg.in_actor * cfg.t_obs, h), nn.LayerNorm(h), nn.ReLU(), nn.Linear(h, h)
        )
        self.decode = nn.Sequential(nn.Linear(2 * h, h), nn.ReLU(), nn.Linear(h, k * (t * 2 + 1)))

    def forward(self, batch) -> Forecast:
        mask = batch["agents", "mask"].bool()  # [B, A]
        history = batch["agents", "history"].float()  # [B, A, C, T_obs], agent-local frame
        b, a = mask.shape
        feat = self.encode(history.flatten(2))  # [B, A, h]
        pooled = feat.masked_fill(~mask[..., None], float("-inf")).amax(dim=1, keepdim=True)
        context = torch.where(torch.isfinite(pooled), pooled, 0.0).expand(b, a, -1)
        out = self.decode(torch.cat([feat, context], dim=-1))
        k, t = self.config.num_modes, self.config.t_fut
        trajs = out[..., : k * t * 2].reshape(b, a, k, t, 2)  # agent-local frame
        probs = torch.softmax(out[..., k * t * 2 :], dim=-1)  # [B, A, K]
        return Forecast(trajs=trajs, probs=probs)

    def loss(self, forecast: Forecast, batch) -> dict[str, torch.Tensor]:
        """Winner-take-all smooth-L1 plus the max-margin score loss, over the real agents."""
        mask = batch["agents", "mask"].bool()
        pred, prob = forecast.trajs[mask], forecast.probs[mask]  # [N, K, T, 2], [N, K]
        gt = batch["agents", "future"][mask].to(pred.dtype)  # [N, T, 2], agent-local frame
        valid = batch["agents", "future_mask"][mask].bool()  # [N, T]
        last, usable = last_valid_step(valid)  # agents with no valid future step are left out
        pred, prob, gt = pred[usable], prob[usable], gt[usable]
        valid, last = valid[usable], last[usable]
        best, dist = winner_take_all(pred, gt, last)
        reg = smooth_l1_regression(pred, best, gt, valid)
        cls = max_margin_classification(prob, dist, best)
        return {"loss": reg + self.config.cls_coef * cls, "reg_loss": reg, "cls_loss": cls}


def make_my_predictor(config: MyPredictorConfig) -> MyPredictor:
    """My predictor: history MLP + scene max-pool (a trajbench plugin template)."""
    return MyPredictor(config)


make_my_predictor.config_class = MyPredictorConfig
