"""``eval --run R`` with ``--set`` / ``--option`` (issue 23, item 2): unknown keys and keys that
change the trained parameters are refused in one line; meaningful ones apply (the forecasts
change) and are recorded in the store's provenance and ``metrics.json``; a limit taken over
from the run's ``--limit-val`` is said in one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from small_configs import SMALL_DGFNET as SMALL
from torch_threads import one_torch_thread

from trajbench.cli import main
from trajbench.datasets.synthetic import generate
from trajbench.evaluation.store import PredictionStore


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A 1-epoch DGFNet run on 4 synthetic AV1 scenes, validated on the first 2 of 3."""
    base = tmp_path_factory.mktemp("eval-run")
    generate("av1", base / "data", 4, seed=3, split="train", progress=False)
    generate("av1", base / "data", 3, seed=3, split="val", progress=False)
    args = ["train", "--predictor", "dgfnet", "--dataset", "synthetic", "--root",
            str(base / "data"), "--option", "map_radius=20", "--seed", "0", "--epochs", "1",
            "--batch-size", "2", "--limit-val", "2", "--threads", "1", "--out",
            str(base / "run"), "--no-progress"]
    for key, value in SMALL.items():
        args += ["--set", f"{key}={value}"]
    with one_torch_thread():
        assert main(args) == 0
    return base / "run"


def _eval(run: Path, out: Path, *extra: str) -> int:
    with one_torch_thread():
        return main(["eval", "--run", str(run), "--out", str(out), "--device", "cpu",
                     "--no-progress", *extra])


def test_unknown_and_shape_changing_keys_are_refused(run, tmp_path, capsys):
    assert _eval(run, tmp_path / "a", "--set", "nosuchkey=3") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nosuchkey" in err, err
    assert _eval(run, tmp_path / "b", "--set", "d_decoder_first=32") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "changes the trained parameters of" in err, err
    assert not (tmp_path / "a" / "predictions.parquet").exists()


def test_meaningful_settings_apply_and_are_recorded(run, tmp_path, capsys):
    assert _eval(run, tmp_path / "own") == 0
    out = capsys.readouterr().out
    assert f"note: scoring the first 2 val scenarios, as the run {run} was validated on" in out
    assert _eval(run, tmp_path / "tau", "--set", "tau=0.0001", "--option", "map_radius=10") == 0
    own = PredictionStore.read(tmp_path / "own" / "predictions.parquet")
    tuned = PredictionStore.read(tmp_path / "tau" / "predictions.parquet")
    assert len(own.scenarios()) == len(tuned.scenarios()) == 2
    assert abs(own.trajs - tuned.trajs).max() > 1e-4  # the settings reached the model
    extra = tuned.provenance.extra
    assert extra["overrides"] == {"tau": 0.0001} and extra["options"] == {"map_radius": "10"}
    assert tuned.provenance.config_hash != own.provenance.config_hash
    metrics = json.loads((tmp_path / "tau" / "metrics.json").read_text())
    assert metrics["provenance"]["extra"]["overrides"] == {"tau": 0.0001}
    capsys.readouterr()
    assert _eval(run, tmp_path / "all", "--limit", "3") == 0
    assert "note: scoring the first" not in capsys.readouterr().out
