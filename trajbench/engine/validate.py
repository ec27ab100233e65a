"""Validation: focal-agent metrics (K = 6 and K = 1) and the mean loss over the val cache.

Metrics use the metric core (`trajbench.metrics.displacement_metrics`, AV1 conventions:
renormalised top-K, min-FDE mode, 2 m misses) on the **focal agent** of every scenario, in the
agent-local frame straight from the batch targets (``agents/future [B, A, T, 2]``,
``agents/future_mask [B, A, T]``; distances do not depend on the frame). Values are kept per
scenario (``meta["scenario_id"]``), gathered from all ranks, de-duplicated and reduced with the
exact `MetricAccumulator`, so the result does not depend on the batch order or the sharding.
The forward passes run in the run's precision (`trajbench.precision.autocast`), the metrics and
the loss in fp32 / fp64 on the upcast outputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from trajbench.engine.data import to_device
from trajbench.engine.distributed import DistInfo, gather_objects
from trajbench.forecast import Forecast, Predictor
from trajbench.metrics import MetricAccumulator, displacement_metrics
from trajbench.metrics.modes import check_prob
from trajbench.precision import autocast, upcast
from trajbench.scene import TrackCategory

#: the metric that chooses the best checkpoint (lower is better)
BEST_METRIC = "brier_min_fde_k6"
KS = (6, 1)


@dataclass
class ValResult:
    """Means over the val scenarios (``metrics``, with ``n`` and ``loss``) and the per-scenario
    focal metrics (``scenarios {scenario_id: {metric: value}}``, rank 0 holds all of them)."""

    metrics: dict[str, float]
    scenarios: dict[str, dict[str, float]] = field(default_factory=dict)


def focal_metrics(forecast: Forecast, batch: TensorDict,
                  check_prob_values: bool = True) -> dict[str, torch.Tensor]:
    """``{metric: [B]}`` for the focal agent of each scene (float64; NaN: no focal / no GT).
    `check_prob_values` False: the caller checks the focal probabilities (`focal_probs`) on
    the host (`trajbench.metrics.displacement.displacement_metrics`)."""
    agents = batch["agents"]
    idx, has = _focal_rows(batch)
    rows = torch.arange(len(idx), device=idx.device)
    pred = forecast.trajs.detach()[rows, idx].double()  # [B, K, T, 2]
    prob = forecast.probs.detach()[rows, idx].double()  # [B, K]
    gt = agents["future"][rows, idx].double()  # [B, T, 2]
    valid = agents["future_mask"][rows, idx].bool() & has[:, None]
    return displacement_metrics(pred, gt, prob, k=KS, valid=valid,
                                check_prob_values=check_prob_values)


def _focal_rows(batch: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
    """The focal agent's slot of each scene ``[B]`` (the first, exactly one per valid scene)
    and whether the scene has one ``[B]``."""
    agents = batch["agents"]
    focal = (agents["category"].long() == int(TrackCategory.FOCAL)) & agents["mask"].bool()
    return focal.float().argmax(dim=1), focal.any(dim=1)


def focal_probs(forecast: Forecast, batch: TensorDict) -> torch.Tensor:
    """``[B, K]`` mode probabilities of each scene's focal agent (float64)."""
    idx, _ = _focal_rows(batch)
    rows = torch.arange(len(idx), device=idx.device)
    return forecast.probs.detach()[rows, idx].double()


@torch.no_grad()
def validate(model: Predictor, loader, info: DistInfo, progress: bool = False,
             desc: str = "val", precision: str = "fp32") -> ValResult:
    """Run `model` (unwrapped, eval mode) over this rank's val batches; reduce over ranks.
    `precision`: of the forward passes (concrete: ``fp32`` / ``bf16``).

    Per batch one host sync besides the model's own: the focal metrics and the batch loss
    come back in one copy."""
    was_training = model.training
    model.eval()
    scenarios: dict[str, dict[str, float]] = {}
    loss_sum = 0.0
    loss_n = 0
    for host in tqdm(loader, desc=desc, leave=False, disable=not progress):
        batch = to_device(host, info.device)
        with autocast(precision, info.device):
            forecast = model(batch)
        if precision != "fp32":
            forecast = upcast(forecast)  # metrics and loss in fp32 (`trajbench.precision`)
        metrics = focal_metrics(forecast, batch, check_prob_values=False)
        names = sorted(metrics)
        try:
            loss = model.loss(forecast, batch)["loss"].detach().double()
        except NotImplementedError:
            loss = torch.full((), float("nan"), dtype=torch.float64, device=info.device)
        stacked = torch.stack([metrics[k] for k in names])  # [M, B]
        probs = focal_probs(forecast, batch)  # [B, K]
        joined = torch.cat([stacked, probs.T, loss.reshape(1, 1).expand(1, stacked.shape[1])])
        values = joined.cpu().numpy()  # [M + K + 1, B], the one copy
        focal_p = values[len(names):-1].T  # [B, K]
        if not np.isfinite(focal_p).all():
            row = int(np.flatnonzero(~np.isfinite(focal_p).all(axis=1))[0])
            raise ValueError(f"validation: the mode probabilities of scenario "
                             f"{host['meta'][row]['scenario_id']} are not finite (NaN or inf): "
                             "the weights diverged (lower --lr-values) or the predictor is "
                             "broken")
        check_prob(torch.from_numpy(focal_p), probs.shape[0], probs.shape[1], renormalize=True)
        for i, meta in enumerate(host["meta"]):
            scenarios[str(meta["scenario_id"])] = {
                k: float(values[j, i]) for j, k in enumerate(names)}
        n = len(host["meta"])
        loss_sum += float(values[-1, 0]) * n
        loss_n += n
    model.train(was_training)
    loss_total = loss_sum
    parts = gather_objects(info, (scenarios, loss_total, loss_n))
    merged: dict[str, dict[str, float]] = {}
    for part, _, _ in parts:
        for sid, vals in part.items():
            merged.setdefault(sid, vals)  # de-duplicate scenarios seen by several ranks
    total_loss = sum(p[1] for p in parts)
    total_n = sum(p[2] for p in parts)
    return ValResult(reduce_scenarios(merged, total_loss / max(total_n, 1)), merged)


def reduce_scenarios(scenarios: dict[str, dict[str, float]], loss: float) -> dict[str, Any]:
    """Exact means of per-scenario metrics (NaN values left out), plus ``n`` and ``loss``."""
    acc = MetricAccumulator()
    ids = sorted(scenarios)
    if ids:
        names = sorted(scenarios[ids[0]])
        acc.update({k: np.array([scenarios[s][k] for s in ids]) for k in names})
    overall = acc.compute()["overall"]
    out: dict[str, Any] = {"n": int(overall.pop("n", 0)), "loss": float(loss)}
    out.update({k: float(v) for k, v in overall.items()})
    return out
