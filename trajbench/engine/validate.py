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

from trajbench.engine.distributed import DistInfo, gather_objects
from trajbench.forecast import Forecast, Predictor
from trajbench.metrics import MetricAccumulator, displacement_metrics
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


def focal_metrics(forecast: Forecast, batch: TensorDict) -> dict[str, torch.Tensor]:
    """``{metric: [B]}`` for the focal agent of each scene (float64; NaN: no focal / no GT)."""
    agents = batch["agents"]
    focal = (agents["category"].long() == int(TrackCategory.FOCAL)) & agents["mask"].bool()
    has = focal.any(dim=1)
    idx = focal.float().argmax(dim=1)  # first focal slot (exactly one per valid scene)
    rows = torch.arange(len(idx), device=idx.device)
    pred = forecast.trajs.detach()[rows, idx].double()  # [B, K, T, 2]
    prob = forecast.probs.detach()[rows, idx].double()  # [B, K]
    gt = agents["future"][rows, idx].double()  # [B, T, 2]
    valid = agents["future_mask"][rows, idx].bool() & has[:, None]
    return displacement_metrics(pred, gt, prob, k=KS, valid=valid)


@torch.no_grad()
def validate(model: Predictor, loader, info: DistInfo, progress: bool = False,
             desc: str = "val", precision: str = "fp32") -> ValResult:
    """Run `model` (unwrapped, eval mode) over this rank's val batches; reduce over ranks.
    `precision`: of the forward passes (concrete: ``fp32`` / ``bf16``)."""
    was_training = model.training
    model.eval()
    scenarios: dict[str, dict[str, float]] = {}
    loss_sum, loss_n = 0.0, 0
    for batch in tqdm(loader, desc=desc, leave=False, disable=not progress):
        batch = batch.to(info.device) if info.device.type != "cpu" else batch
        with autocast(precision, info.device):
            forecast = model(batch)
        if precision != "fp32":
            forecast = upcast(forecast)  # metrics and loss in fp32 (`trajbench.precision`)
        values = {k: v.cpu().numpy() for k, v in focal_metrics(forecast, batch).items()}
        for i, meta in enumerate(batch["meta"]):
            scenarios[str(meta["scenario_id"])] = {k: float(v[i]) for k, v in values.items()}
        try:
            loss = float(model.loss(forecast, batch)["loss"])
        except NotImplementedError:
            loss = float("nan")
        loss_sum += loss * len(batch["meta"])
        loss_n += len(batch["meta"])
    model.train(was_training)
    parts = gather_objects(info, (scenarios, loss_sum, loss_n))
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
