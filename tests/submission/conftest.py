"""Fixtures of the submission tests: real AV2 / AV1 samples, oracle and constant-velocity stores."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.evaluation.ground_truth import GroundTruth, load_ground_truth
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.submission import expected_tracks

K = 6


def noisy_store(gt: GroundTruth, seed: int = 0, dataset: str = "av2",
                split: str = "val") -> PredictionStore:
    """The truth plus random walks, distinct Dirichlet probabilities (no ties), every gt row."""
    rng = np.random.default_rng(seed)
    r, t = gt.future.shape[:2]
    trajs = gt.future[:, None] + rng.normal(size=(r, K, t, 2)).cumsum(2) * 0.3
    probs = rng.dirichlet(np.ones(K), r)
    return PredictionStore(gt.scenario_ids, gt.track_ids, gt.categories, trajs, probs,
                           Provenance(dataset, split, "noisy", run_id=str(seed)))


@pytest.fixture(scope="session")
def av2_val_gt(av2_root: Path) -> GroundTruth:
    gt, failures = load_ground_truth(Av2Adapter(), av2_root, "val", tracks="scored",
                                     progress=False)
    assert failures == [] and len(gt.scenarios()) == 19
    return gt


@pytest.fixture(scope="session")
def av2_val_expected(av2_root: Path):
    return expected_tracks(Av2Adapter(), av2_root, "val", progress=False)


def _cv_store(root: Path, split: str, tmp: Path) -> PredictionStore:
    from trajbench.engine.predict import evaluate_model
    from trajbench.registry import PREDICTORS

    torch.set_num_threads(1)
    model = PREDICTORS.get("constant_velocity").build(future_steps=60)
    result = evaluate_model(model, Provenance("av2", split, "constant_velocity"), Av2Adapter(),
                            root, tmp / split, tmp / "cache", progress=False)
    return PredictionStore.read(result.store_path)


@pytest.fixture(scope="session")
def cv_val_store(av2_root: Path, tmp_path_factory) -> PredictionStore:
    """constant_velocity over the 19 real val scenarios (every agent; tied prior probabilities)."""
    return _cv_store(av2_root, "val", tmp_path_factory.mktemp("cv"))


@pytest.fixture(scope="session")
def cv_test_store(av2_root: Path, tmp_path_factory) -> PredictionStore:
    """constant_velocity over the real test-split sample (history only)."""
    return _cv_store(av2_root, "test", tmp_path_factory.mktemp("cv_test"))


@pytest.fixture(scope="session")
def noisy():
    """The `noisy_store` builder."""
    return noisy_store
