"""Training writes strict JSON, and an epoch with an infinite validation metric is never best.

Validation is made to produce +inf focal metrics (`trajbench.engine.validate.focal_metrics`
patched) for chosen epochs of a tiny in-process run (8 AV1-format synthetic train scenes, 4 val,
a width-16 DGFNet, batch 4); every JSON file of the run folder (and ``train --json``) must parse
without NaN / Infinity tokens, and the best epoch is a finite one or none.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from small_configs import SMALL_DGFNET
from torch_threads import one_torch_thread

import trajbench.engine.loop as loop
import trajbench.engine.validate as validate_mod
from trajbench.cli import main
from trajbench.evaluation.results import NON_FINITE_KEY, restore_non_finite


@pytest.fixture(scope="module", autouse=True)
def strict_one_thread():
    with one_torch_thread():
        yield


def _train_args(root: Path, out: Path, epochs: int, *extra: str) -> list[str]:
    args = ["train", "--predictor", "dgfnet", "--dataset", "av1", "--root", str(root),
            "--option", f"map_dir={root / 'map_files'}", "--option", "map_radius=30",
            "--seed", "0", "--out", str(out), "--workdir", str(out.parent),
            "--epochs", str(epochs), "--batch-size", "4", "--threads", "1", "--no-progress",
            "--val-schedule", "every", *extra]
    for key, value in SMALL_DGFNET.items():
        args += ["--set", f"{key}={value}"]
    return args


def _infinite_at(monkeypatch: pytest.MonkeyPatch, epochs: set[int]) -> None:
    """Validation of the (0-based) `epochs` gives +inf focal metrics for every scenario."""
    now = {"epoch": -1}
    real_validate, real_metrics = loop.validate, validate_mod.focal_metrics

    def validate(*args: Any, desc: str = "val", **kwargs: Any):
        now["epoch"] = int(desc.split()[-1]) - 1  # desc is "val {epoch + 1}"
        return real_validate(*args, desc=desc, **kwargs)

    def focal_metrics(*args: Any, **kwargs: Any):
        out = real_metrics(*args, **kwargs)
        if now["epoch"] in epochs:
            out = {k: v + math.inf for k, v in out.items()}
        return out

    monkeypatch.setattr(loop, "validate", validate)
    monkeypatch.setattr(validate_mod, "focal_metrics", focal_metrics)


def _refuse(token: str) -> float:
    raise AssertionError(f"non-strict JSON token {token}")


def _strict(text: str) -> Any:
    return json.loads(text, parse_constant=_refuse)


def _check_files(run_dir: Path) -> dict[str, Any]:
    """Parse every JSON file of `run_dir` strictly; returns metrics.json (non-finite restored)."""
    names = sorted(p.name for p in run_dir.iterdir() if p.suffix in (".json", ".jsonl"))
    assert {"config.json", "log.jsonl", "metrics.json", "val_last.json"} <= set(names)
    for name in names:
        text = (run_dir / name).read_text()
        for line in text.splitlines() if name.endswith(".jsonl") else [text]:
            _strict(line)
    return restore_non_finite(_strict((run_dir / "metrics.json").read_text()))


def test_an_infinite_epoch_is_never_best(synthetic_av1_root, tmp_path, monkeypatch, capsys):
    _infinite_at(monkeypatch, {1, 2})
    run_dir = tmp_path / "work" / "inf12"
    assert main(_train_args(synthetic_av1_root, run_dir, 3, "--json")) == 0
    out = capsys.readouterr().out
    assert out.count("(not finite), not a candidate for best; best stays epoch 0") == 2
    printed = out[out.index("{"):]
    assert _strict(printed)["best_epoch"] == 0
    metrics = _check_files(run_dir)
    assert metrics["best_epoch"] == 0 and metrics["non_finite_epochs"] == [1, 2]
    assert math.isfinite(metrics["best"]["brier_min_fde_k6"])
    assert metrics["history"][1]["val"]["brier_min_fde_k6"] == math.inf  # restored
    assert metrics["final"]["min_fde_k6"] == math.inf
    raw = _strict((run_dir / "metrics.json").read_text())
    assert raw["final"]["brier_min_fde_k6"] is None and "/final" in raw[NON_FINITE_KEY]["inf"]
    # val_last.json: per scenario, inf as null with the pointers beside
    val_last = _strict((run_dir / "val_last.json").read_text())
    assert all(v["min_fde_k6"] is None for k, v in val_last.items() if k != NON_FINITE_KEY)
    assert restore_non_finite(val_last)["1"]["min_fde_k6"] == math.inf
    epochs = [_strict(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    epochs = [r for r in epochs if r["kind"] == "epoch"]
    assert [r["best_epoch"] for r in epochs] == [0, 0, 0]
    assert [r.get("non_finite", False) for r in epochs] == [False, True, True]
    # the finished run read back (skipped) keeps the same best epoch
    assert main(_train_args(synthetic_av1_root, run_dir, 3)) == 0
    assert "best epoch 0 of 0-2" in capsys.readouterr().out


def test_first_epoch_infinite_then_a_finite_best(synthetic_av1_root, tmp_path, monkeypatch,
                                                 capsys):
    _infinite_at(monkeypatch, {0})
    run_dir = tmp_path / "work" / "inf0"
    assert main(_train_args(synthetic_av1_root, run_dir, 2)) == 0
    assert "not a candidate for best; no best epoch yet" in capsys.readouterr().out
    metrics = _check_files(run_dir)
    assert metrics["best_epoch"] == 1 and metrics["non_finite_epochs"] == [0]


def test_no_finite_epoch_no_best(synthetic_av1_root, tmp_path, monkeypatch, capsys):
    _infinite_at(monkeypatch, {0})
    run_dir = tmp_path / "work" / "inf-all"
    assert main(_train_args(synthetic_av1_root, run_dir, 1, "--json")) == 0
    out = capsys.readouterr().out
    assert "no best epoch: no eligible epoch had a finite val brier_min_fde_k6" in out
    printed = _strict(out[out.index("{"):])
    assert printed["best_epoch"] is None and printed["non_finite_epochs"] == [0]
    metrics = _check_files(run_dir)
    assert metrics["best_epoch"] is None and metrics["best"] is None
    assert not (run_dir / "best.pt").exists() and (run_dir / "DONE").is_file()
