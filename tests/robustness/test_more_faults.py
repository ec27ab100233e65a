"""The rest of issue 23's item 6, one test each: a diverging learning rate, a failed write (disk
full), a plugin that returns the wrong horizon or raises on one scene, a store scored against
another dataset, and a scene beyond the agent / lane limits."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest
import torch
from small_configs import SMALL_DGFNET as SMALL
from torch_threads import one_torch_thread

from trajbench.cli import main
from trajbench.cli.evaluate import check_store_dataset
from trajbench.data.batch import SceneDataset
from trajbench.data.preprocess import preprocess
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter
from trajbench.engine import runs
from trajbench.engine.predict import ForecastShapeError, evaluate_model, predict_store
from trajbench.evaluation.store import Provenance
from trajbench.forecast import Forecast
from trajbench.io import atomic_write_text, replace_from_temp
from trajbench.registry import PREDICTORS


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("more-faults") / "data"
    generate("av1", root, 4, seed=6, split="train", progress=False)
    generate("av1", root, 3, seed=6, split="val", progress=False)
    return root


@pytest.fixture(scope="module")
def val_set(data, tmp_path_factory) -> SceneDataset:
    report = preprocess(SyntheticAdapter(), data, "val", tmp_path_factory.mktemp("c"),
                        progress=False)
    return SceneDataset(report.cache_dir)


def test_a_diverging_learning_rate_is_one_line(data, tmp_path, capsys):
    args = ["train", "--predictor", "dgfnet", "--dataset", "synthetic", "--root", str(data),
            "--seed", "0", "--epochs", "2", "--batch-size", "2", "--lr-milestones", "0",
            "--lr-values", "1e10", "--threads", "1", "--out", str(tmp_path / "run"),
            "--no-progress"]
    for key, value in SMALL.items():
        args += ["--set", f"{key}={value}"]
    with one_torch_thread():
        assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: "), err
    assert "lower --lr-values" in err and ("not finite" in err or "non-finite" in err), err
    assert "prob contains" not in err


def test_a_failed_write_leaves_no_temp_file(tmp_path, monkeypatch):
    target = tmp_path / "metrics.json"
    atomic_write_text(target, "old")

    def disk_full(tmp: Path) -> None:
        tmp.write_text("half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        replace_from_temp(target, disk_full)
    monkeypatch.setattr(torch, "save", lambda obj, path: disk_full(Path(path)))
    with pytest.raises(OSError, match="No space left"):
        runs.save_checkpoint(tmp_path / "last.pt", {"epoch": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
    assert target.read_text() == "old"


class _Cut(torch.nn.Module):
    """constant_velocity with its horizon cut by one step (a broken plugin)."""

    layout = None
    consumes = ("agents/history",)

    def __init__(self) -> None:
        super().__init__()
        self.inner = PREDICTORS.get("constant_velocity").build()

    def forward(self, batch):
        out = self.inner(batch)
        return Forecast(out.trajs[..., :-1, :], out.probs)


class _FailsOn(torch.nn.Module):
    """constant_velocity that raises on one scenario (a plugin with a bug on one scene)."""

    layout = None

    def __init__(self, scenario_id: str) -> None:
        super().__init__()
        self.inner = PREDICTORS.get("constant_velocity").build()
        self.scenario_id = scenario_id

    def forward(self, batch):
        if any(m["scenario_id"] == self.scenario_id for m in batch["meta"]):
            raise IndexError("list index out of range")
        return self.inner(batch)


def test_a_wrong_horizon_is_refused_before_anything_is_written(data, tmp_path):
    with pytest.raises(ForecastShapeError, match=r"returned trajs \[2, \d+, 6, 29, 2\].*needs "
                                                 r"trajs \[2, \d+, K, 30, 2\]"):
        evaluate_model(_Cut(), Provenance("synthetic", "val", "cut"), SyntheticAdapter(), data,
                       tmp_path / "out", tmp_path / "cache", batch_size=2, progress=False,
                       num_workers=0)
    assert not (tmp_path / "out" / "predictions.parquet").exists()


def test_one_failing_scene_is_reported_and_skipped(val_set, capsys):
    ids = [val_set.cache.meta(i)["scenario_id"] for i in range(len(val_set))]
    skipped: list[dict[str, str]] = []
    store = predict_store(_FailsOn(ids[1]), val_set, Provenance("synthetic", "val", "x"),
                          batch_size=2, progress=False, num_workers=0, skipped=skipped)
    assert sorted(store.scenarios()) == sorted([ids[0], ids[2]])
    assert len(skipped) == 1 and skipped[0]["reason"] == \
        "predictor 'x' raised IndexError: list index out of range"
    assert f"skipped scenario {ids[1]}: predictor 'x' raised IndexError" in capsys.readouterr().out


def test_a_store_is_scored_against_its_own_dataset(tmp_path):
    check_store_dataset("synthetic", "synthetic", "av1", tmp_path)
    check_store_dataset("synthetic", "av1", "av1", tmp_path)  # the same files
    with pytest.raises(ValueError, match="predicted on dataset 'av2', scored with --dataset "
                                         "'synthetic'; use --dataset av2"):
        check_store_dataset("av2", "synthetic", "av1", tmp_path)


def test_a_scene_beyond_the_limits_is_skipped_with_its_reason(data, tmp_path):
    default = preprocess(SyntheticAdapter(), data, "val", tmp_path, progress=False)
    small = preprocess(SyntheticAdapter(), data, "val", tmp_path, max_agents=2, progress=False)
    assert default.failed == 0 and small.cache_dir != default.cache_dir
    assert small.failed == small.total == 3
    assert all(f["reason"].startswith("scene too large: ") and
               "agents (limit 2: preprocess --max-agents)" in f["reason"]
               for f in small.failures)
