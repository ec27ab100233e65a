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
    # an ensemble table's best / worst member rows name their seed: "<label> (seed N)"
    assert [r["label"].split(" (seed ")[0] for r in data["rows"]] == [r.label for r in spec.rows]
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
        from trajbench.precision import machine_description

        assert data["header"]["training_hardware"] == \
            f"{machine_description()} ({len(trained)} runs)"
        for metric in ("min_fde_k6", "brier_min_fde_k6"):  # learning curves beside the table
            assert (md.parent / f"{md.stem}-{metric}.png").stat().st_size > 1000
    if table == "efficiency":
        assert (md.parent / f"{table}-synthetic-smoke.png").stat().st_size > 1000
        params = {r.label: r.mean("parameters") for r in result.rows}
        assert params["DGFNet"] == 4_460_327 and params["Constant velocity"] == 0
    if table == "ensemble":
        _check_ensemble_table(result, data, text, md)
    if table == "hard_samples":
        _check_hard_samples_table(result, data, text)
    # everything is finished now: the plan is empty and a rerun trains nothing
    assert pending_requests(spec, _setup(workdir, seeds=seeds)) == []


def _check_ensemble_table(result, data, text: str, md: Path) -> None:
    rows = {r.label.split(" (seed ")[0]: r for r in result.rows}
    single = rows["DGFNet (single model)"]
    ensemble = rows["DGFNet (K-means ensemble of the seeds)"]
    assert len(single.values["min_fde_k6"]) == 2 and len(ensemble.values["min_fde_k6"]) == 1
    per_seed = single.values["brier_min_fde_k6"]  # the first metric picks best and worst
    best, worst = rows["DGFNet best member"], rows["DGFNet worst member"]
    assert best.values["brier_min_fde_k6"] == [min(per_seed)]
    assert worst.values["brier_min_fde_k6"] == [max(per_seed)]
    assert {best.label[-2], worst.label[-2]} <= {"0", "1"} and best.label.endswith(")")
    assert rows["Constant velocity (floor)"].mean("min_fde_k6") is not None
    # the knob study: one member is the model alone (re-sorted modes), whatever the init
    cells = {(c["init"], c["members"]): c for c in data["knobs"]}
    assert set(cells) == {("kmeans++", 1), ("kmeans++", 2), ("reference", 1), ("reference", 2)}
    for init in ("kmeans++", "reference"):
        alone = cells[(init, 1)]
        assert alone["subsets"] == [[0], [1]]
        for m in ("min_fde_k6", "brier_min_fde_k6", "miss_k6"):
            assert alone["values"][m] == pytest.approx(single.values[m], abs=1e-6)
    # both seeds with k-means++ seed 0 is the table's ensemble row
    assert cells[("kmeans++", 2)]["values"]["min_fde_k6"] == pytest.approx(
        ensemble.values["min_fde_k6"], abs=1e-12)
    noise = {n["metric"]: n for n in data["seed_noise"]}
    for m in ("min_fde_k6", "brier_min_fde_k6"):
        assert noise[m]["gain"] == pytest.approx(ensemble.values[m][0] - single.mean(m))
        assert noise[m]["std"] == pytest.approx(single.std(m))
    assert "## Ensemble gain against seed noise" in text
    # the verdict is the paired bootstrap of ensemble - members' mean, conditional on the members
    # (scenes only), the same interval as the ensemble row's Δ vs the single model
    from trajbench.evaluation.statistics import Bootstrap, compare_rows

    gain = ensemble.vs_reference["min_fde_k6"]
    assert ensemble.conditional and gain.sources == "scenarios"
    assert gain.estimate == pytest.approx(noise["min_fde_k6"]["gain"], abs=1e-12)
    assert gain == compare_rows(ensemble.samples["min_fde_k6"], single.samples["min_fde_k6"],
                                Bootstrap(gain.scenarios), seed_level=False)
    assert f"[{gain.low:+.3f}, {gain.high:+.3f}]" in text and "paired bootstrap over the" in text
    assert data["reference"] == "DGFNet (single model)"
    # the best / worst seed were picked on this split: no verdict
    assert best.conditional and "min_fde_k6" not in best.vs_reference
    assert best.no_verdict["min_fde_k6"] == "the best seed on this split"
    assert "## The ensemble's knobs" in text
    assert (md.parent / f"{md.stem}-knobs.png").stat().st_size > 1000
    # AV1-format data: the AV1 h5 is written, read back and scored again; AV2 is refused
    sub = data["submission"]
    assert sub["format"] == "av1" and sub["path"].endswith(".h5") and sub["bytes"] > 0
    assert sub["submission_value"] == pytest.approx(sub["store_value"], abs=1e-4)
    assert sub["other_format"] == "av2" and sub["other_format_refusal"]
    assert "## Submission format" in text and "--format av1" in text


def _check_hard_samples_table(result, data, text: str) -> None:
    assert "Regression to the mean" in text and data["header"]["caveat"]
    own = data["own_ranking"]
    assert set(own) == {r.label for r in result.rows}
    for label, entry in own.items():
        for cell in entry.values():
            if label == "LaneGCN":  # the ranking row: its own ranking is the ranking
                assert cell["own_ranking"] == pytest.approx(cell["ranked_by"], abs=1e-12)
            else:  # a row's own hardest k scenes have the largest mean of any k of its scenes
                assert cell["own_ranking"] >= cell["ranked_by"] - 1e-12
    assert "## The same subsets ranked by each row's own errors" in text
    assert data["subset_sizes"] == {f"top{p}pct": 1 for p in range(1, 6)}  # ceil(k % of 4)
    # every row against DGFNet on each subset's own scenes; here a subset is 1 scene: no
    # interval ("not computable"); the ranking row gets no verdict on the subsets it chose
    assert data["reference"] == "DGFNet"
    rows = {r.label: r for r in result.rows}
    top = rows["Agent-Base"].vs_reference["min_fde_k6_top1pct"]
    assert top.scenarios == 1 and top.verdict == "not computable"
    assert top.estimate == pytest.approx(rows["Agent-Base"].mean("min_fde_k6_top1pct")
                                         - rows["DGFNet"].mean("min_fde_k6_top1pct"))
    whole = rows["LaneGCN"].vs_reference["min_fde_k6"]  # all 4 scenes: a real comparison
    assert whole.scenarios == 4 and whole.verdict != "not computable"
    assert "min_fde_k6_top1pct" not in rows["LaneGCN"].vs_reference
    assert rows["LaneGCN"].no_verdict["min_fde_k6_top1pct"] == "its own errors chose these scenes"
    assert "Δ vs DGFNet (95 % CI)" in text
    assert "no verdict (its own errors chose these scenes)" in text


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
