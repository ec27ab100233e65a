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


def _strict(text: str):
    def refuse(token):
        raise AssertionError(f"non-strict JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def _score_argv(root, store, *extra):
    return ["score", "--predictions", str(store), "--dataset", "synthetic", "--root", str(root),
            "--option", "map_radius=20", "--no-progress", *extra]


def test_score_refuses_a_partial_store_unless_allowed(root, cv_eval, tmp_path, capsys):
    store = PredictionStore.read(cv_eval / "predictions.parquet")
    gone = store.scenarios()[0]
    path = store.take(store.scenario_ids != gone).write(tmp_path / "part.parquet")
    assert main(_score_argv(root, path)) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == (
        f"error: {path} does not cover {root / 'val'}: 1 of the split's 5 scenario(s) have no "
        f"prediction ({gone}) (--allow-partial scores the scenarios both hold and lists the "
        f"rest)\n")
    out = tmp_path / "part.json"
    assert main(_score_argv(root, path, "--allow-partial", "--json", str(out))) == 0
    printed = capsys.readouterr().out
    assert printed.splitlines()[-1] == (
        f"note: partial score (--allow-partial): 4 scenario(s) scored; 1 of the split's 5 "
        f"scenario(s) have no prediction ({gone}) (all ids under 'coverage' in --json)")
    data = _strict(out.read_text())
    assert data["metrics"]["n"] == 4 and data["coverage"]["missing_scenarios"] == [gone]
    assert data["coverage"]["extra_scenarios"] == [] and not data["coverage"]["complete"]
    assert main(_score_argv(root, path, "--partial")) == 2
    assert "--partial applies to --submission only (and is deprecated): use --allow-partial" \
        in capsys.readouterr().err


def test_score_of_a_broken_store_writes_strict_json(root, cv_eval, tmp_path, capsys):
    store = PredictionStore.read(cv_eval / "predictions.parquet")
    focal = np.flatnonzero(store.categories == 3)[1]
    trajs = store.trajs.copy()
    trajs[focal] = np.inf
    path = PredictionStore(store.scenario_ids, store.track_ids, store.categories, trajs,
                           store.probs, store.provenance).write(tmp_path / "inf.parquet")
    out = tmp_path / "inf.json"
    assert main(_score_argv(root, path, "--json", str(out))) == 0
    printed = capsys.readouterr().out
    head = printed[printed.index("{"):printed.index("\n}") + 2]
    assert _strict(head)["min_fde_k6"] is None and _strict(head)["n"] == 5
    assert "note: 1 scored track(s) have non-finite predictions (scenario " \
           f"{store.scenario_ids[focal]} track {store.track_ids[focal]})" in printed
    data = _strict(out.read_text())
    assert data["metrics"]["min_fde_k6"] is None and data["non_finite_tracks"]["min_fde_k6"] == 1
    assert "min_fde_k6" in data["non_finite_values"]["inf"]["/metrics"]
    i = data["per_scenario"]["scenario_ids"].index(store.scenario_ids[focal])
    assert data["per_scenario"]["min_fde_k6"][i] is None  # +inf: a miss
    assert data["per_scenario"]["miss_k6"][i] == 1.0


def test_ensemble_refuses_or_drops_non_finite_stores(cv_eval, tmp_path, capsys):
    store = PredictionStore.read(cv_eval / "predictions.parquet")
    trajs = store.trajs.copy()
    trajs[3, 1, 5] = np.nan
    bad = PredictionStore(store.scenario_ids, store.track_ids, store.categories, trajs,
                          store.probs, store.provenance).write(tmp_path / "nan.parquet")
    good = cv_eval / "predictions.parquet"
    out = tmp_path / "ens.parquet"
    argv = ["ensemble", "--predictions", str(good), str(bad), "--out", str(out)]
    assert main(argv) == 2 and not out.exists()
    assert capsys.readouterr().err == (
        f"error: {bad}: scenario {store.scenario_ids[3]}, track {store.track_ids[3]}: non-finite "
        f"trajectory (mode 1, step 5) (1 track(s) of this store); refusing to ensemble it "
        f"(--drop-non-finite / drop_non_finite=True leaves such candidates out)\n")
    assert main(argv + ["--drop-non-finite"]) == 0
    assert capsys.readouterr().out == (
        f"ensemble of 2 stores ({len(store)} tracks; dropped 1 non-finite candidate set(s) "
        f"(6 modes) in 1 track(s)): {out}\n")
    merged = PredictionStore.read(out)
    assert np.isfinite(merged.trajs).all()
    assert merged.provenance.extra["dropped_non_finite"]["by_member"] == [0, 1]
