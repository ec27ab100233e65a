"""``trajbench eval`` / ``score`` / ``ensemble`` on synthetic AV1 data (no training needed)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trajbench.cli import main
from trajbench.datasets.synthetic import generate
from trajbench.evaluation.store import PredictionStore


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("cmd") / "data"
    generate("av1", root, 5, seed=11, split="val", progress=False)
    return root


@pytest.fixture(scope="module")
def cv_eval(root):
    out = root.parent / "cv"
    code = main(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic", "--root",
                 str(root), "--option", "map_radius=20", "--split", "val", "--out", str(out),
                 "--no-progress"])
    assert code == 0
    return out


def test_eval_writes_a_store_and_metrics(cv_eval):
    store = PredictionStore.read(cv_eval / "predictions.parquet")
    metrics = json.loads((cv_eval / "metrics.json").read_text())
    assert len(store.scenarios()) == 5 and store.num_modes == 6 and store.num_steps == 30
    assert store.provenance.predictor == "constant_velocity"
    assert metrics["metrics"]["n"] == 5
    assert 0 < metrics["metrics"]["min_fde_k6"] <= metrics["metrics"]["min_fde_k1"]
    assert len(metrics["av1"]["per_scenario"]["scenario_ids"]) == 5


def test_score_reproduces_the_eval_metrics(root, cv_eval, tmp_path):
    out = tmp_path / "score.json"
    code = main(["score", "--predictions", str(cv_eval), "--dataset", "synthetic", "--root",
                 str(root), "--option", "map_radius=20", "--json", str(out), "--no-progress"])
    assert code == 0
    again = json.loads(out.read_text())["metrics"]
    first = json.loads((cv_eval / "metrics.json").read_text())["metrics"]
    assert again == pytest.approx(first, rel=0, abs=1e-12)


def test_ensemble_of_stores(cv_eval, tmp_path):
    out = tmp_path / "ens.parquet"
    code = main(["ensemble", "--predictions", str(cv_eval), str(cv_eval / "predictions.parquet"),
                 "--out", str(out)])
    assert code == 0
    merged = PredictionStore.read(out)
    single = PredictionStore.read(cv_eval / "predictions.parquet")
    assert merged.provenance.predictor == "ensemble" and len(merged) == len(single)
    np.testing.assert_allclose(merged.probs.sum(axis=1), 1.0, atol=1e-9)


def test_ensemble_needs_two_stores(cv_eval, tmp_path, capsys):
    assert main(["ensemble", "--predictions", str(cv_eval), "--out",
                 str(tmp_path / "x.parquet")]) == 2
    assert "at least two" in capsys.readouterr().err


def test_eval_of_a_training_free_predictor_follows_the_data_horizon(av2_root, tmp_path):
    """Constant velocity defaults to 30 steps; on AV2 data eval makes it predict 60."""
    out = tmp_path / "cv-av2"
    code = main(["eval", "--predictor", "constant_velocity", "--dataset", "av2", "--root",
                 str(av2_root), "--split", "val", "--out", str(out), "--no-progress"])
    assert code == 0
    store = PredictionStore.read(out / "predictions.parquet")
    assert store.num_steps == 60 and len(store.scenarios()) == 19
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"av2", "av2_multi"} and metrics["protocol"] == "av2"
    assert metrics["av2_multi"]["metrics"]["avg_min_fde_k6"] > 0


def test_score_needs_a_store_or_a_submission(root):
    with pytest.raises(SystemExit):
        main(["score", "--dataset", "synthetic", "--root", str(root)])
