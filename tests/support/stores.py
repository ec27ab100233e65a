"""Prediction stores built from a ground truth, for scoring and ensembling tests."""

from __future__ import annotations

import numpy as np

from trajbench.evaluation.store import PredictionStore, Provenance

K = 6


def oracle_store(gt, seed: int = 0, offset: float = 5.0, dataset: str = "av2",
                  **prov) -> PredictionStore:
    """Mode 0 = the truth (most probable), modes 1.. = the truth shifted by >= `offset` m."""
    rng = np.random.default_rng(seed)
    r = len(gt)
    angle = rng.uniform(0, 2 * np.pi, size=(r, K - 1))
    radius = offset + rng.uniform(0, 3, size=(r, K - 1))
    shift = np.zeros((r, K, 1, 2))
    shift[:, 1:, 0] = np.stack([np.cos(angle), np.sin(angle)], -1) * radius[..., None]
    trajs = gt.future[:, None] + shift
    probs = rng.dirichlet(np.ones(K), r)
    probs[:, 0] += 1.0
    probs /= probs.sum(1, keepdims=True)
    return PredictionStore(gt.scenario_ids, gt.track_ids, gt.categories, trajs, probs,
                           Provenance(dataset, "val", "oracle", **prov))


def noisy_store(gt, seed: int, scale: float = 2.0) -> PredictionStore:
    rng = np.random.default_rng(seed)
    r, t = gt.future.shape[:2]
    drift = rng.normal(size=(r, K, 1, 2)) * scale * np.linspace(0, 1, t)[None, None, :, None]
    trajs = gt.future[:, None] + drift + rng.normal(size=(r, K, t, 2)) * 0.1
    probs = rng.dirichlet(np.ones(K), r)
    return PredictionStore(gt.scenario_ids, gt.track_ids, gt.categories, trajs, probs,
                           Provenance("av2", "val", f"noisy{seed}", run_id=str(seed)))
