"""`trajbench reproduce` end to end at a tiny size: every table spec, resume after kill -9."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from trajbench.cli.requests import command_line
from trajbench.experiments.reproduce import ReproduceSetup, pending_requests, reproduce
from trajbench.experiments.specs import SCALES, load_table

TINY = SCALES["smoke"].with_(epochs=1, batch_size=4, synthetic_train=8, synthetic_val=4,
                              precision="fp32")  # the same arithmetic on every CPU
TINY_ARGS = ["--epochs", "1", "--batch-size", "4", "--train-scenes", "8", "--val-scenes", "4",
             "--precision", "fp32"]
TABLES = ("ablation", "tau", "loss_weights", "ensemble", "hard_samples", "efficiency")


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("reproduce")


def _setup(workdir: Path, **kw) -> ReproduceSetup:
    return ReproduceSetup(scale=TINY, workdir=workdir / "work", results=workdir / "results",
                          progress=False, **kw)


@pytest.mark.parametrize("table", TABLES)
def test_every_table_runs_at_a_tiny_size(table, workdir):
    seeds = 2 if table == "ensemble" else None
    result, md, js = reproduce(table, _setup(workdir, seeds=seeds))
    assert md.name == f"{table}-synthetic-smoke.md"
    text = md.read_text()
    assert "Not comparable with the paper" in text
    data = json.loads(js.read_text())
    spec = load_table(table)
    assert [r["label"] for r in data["rows"]] == [r.label for r in spec.rows]
    for row in result.rows:
        assert row.status == "done", (row.label, row.status)
        for metric in spec.metrics:
            value = row.mean(metric)
            assert value is not None and value == value and value >= 0, (row.label, metric)
    if table == "ablation":
        trained = [r for r in result.rows if r.predictor != "constant_velocity"]
        assert all(r.learning is not None for r in trained)
        assert "Learned rows beating the constant-velocity floor on minFDE6" in text
        assert "Learned rows beating the constant-velocity floor on brier-minFDE6" in text
        assert data["header"]["training_revisions"].endswith(f"({len(trained)} runs)")
        assert "torch capability" in data["header"]["hardware"]
        for metric in ("min_fde_k6", "brier_min_fde_k6"):  # learning curves beside the table
            assert (md.parent / f"{md.stem}-{metric}.png").stat().st_size > 1000
    if table == "efficiency":
        assert (md.parent / f"{table}-synthetic-smoke.png").stat().st_size > 1000
        params = {r.label: r.mean("parameters") for r in result.rows}
        assert params["DGFNet"] == 4_460_327 and params["Constant velocity"] == 0
    if table == "ensemble":
        single, ensemble = result.rows
        assert len(single.values["min_fde_k6"]) == 2 and len(ensemble.values["min_fde_k6"]) == 1
    # everything is finished now: the plan is empty and a rerun trains nothing
    assert pending_requests(spec, _setup(workdir, seeds=seeds)) == []


def test_reproduce_resumes_after_kill(workdir, tmp_path):
    """Kill -9 a reproduce run after its first training run finished; rerunning finishes the
    table without retraining what was done, and gives the numbers of the uninterrupted run."""
    work = tmp_path / "work"
    cmd = [sys.executable, "-m", "trajbench", "reproduce", "ablation", "--workdir", str(work),
           "--results", str(tmp_path / "results"), "--no-progress", *TINY_ARGS]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    first_done = None
    while time.time() < deadline and proc.poll() is None:
        done = sorted(work.glob("runs/*/DONE"))
        if done:
            first_done = done[0]
            break
        time.sleep(0.2)
    assert first_done is not None, "no training run finished before the deadline"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    stamp = first_done.stat().st_mtime_ns
    subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=600)
    assert first_done.stat().st_mtime_ns == stamp  # the finished run was not redone
    resumed = json.loads((tmp_path / "results" / "ablation-synthetic-smoke.json").read_text())
    reference_path = workdir / "results" / "ablation-synthetic-smoke.json"
    if not reference_path.exists():  # this test ran alone
        reproduce("ablation", _setup(workdir))
    reference = json.loads(reference_path.read_text())
    for ours, ref in zip(resumed["rows"], reference["rows"], strict=True):
        assert ours["status"] == "done"
        assert ours["mean"] == pytest.approx(ref["mean"], rel=1e-6, abs=1e-9), ours["label"]


def test_plan_prints_one_command_per_pending_step(tmp_path):
    lines = [command_line(r) for r in pending_requests(load_table("ablation"), _setup(tmp_path))]
    assert sum(line.startswith("trajbench train ") for line in lines) == 6
    assert sum(line.startswith("trajbench eval ") for line in lines) == 7
