"""``benchmarks/gpu_check.py --dry-run``: every part of the GPU check runs on the CPU and reports
what the real check reports (so the harness cannot rot without a GPU), and the loader
benchmark's verdicts and markdown from made-up measurements."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
PARTS = ["data", "device_tests", "speed_b16", "speed_b32", "loader", "train_eval", "ddp_train"]


def _script(name: str, *args: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BENCH / name), *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("gpu-check") / "gpu_check.json"
    proc = _script("gpu_check.py", "--dry-run", "--json", str(out), timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(out.read_text())


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def test_every_part_ran(report):
    assert report["dry_run"] and report["status"] == "ok" and not report["failed_parts"]
    assert list(report["parts"]) == PARTS
    assert report["revision"] and report["environment"]["cpu"]["model"]
    for name, part in report["parts"].items():
        if name == "device_tests":  # the dry run leaves the real-device suite out, saying why
            assert part["status"] == "skipped" and part["rc"] is None and part["on_purpose"]
            assert "CUDA" in part["reason"]
            continue
        assert part["status"] == "ok" and part["rc"] == 0, (name, part.get("output_tail"))
        assert report["part_rcs"][name] == 0 and _finite(part["wall_s"])
    assert report["parts"]["data"]["result"] == {"av1_train": 8, "av1_val": 4}


@pytest.mark.parametrize("batch", [16, 32])
def test_speed_has_every_precision(report, batch):
    result = report["parts"][f"speed_b{batch}"]["result"]
    assert result["precision"] == ["fp32", "tf32", "bf16"] and result["batch_size"] == batch
    for prefix in ("", "tf32_", "bf16_"):
        for key in (f"train_step_b{batch}", "fwd_b1"):
            assert _finite(result[prefix + key]) and result[prefix + key] > 0, prefix + key


def test_loader_reports_both_datasets(report):
    result = report["parts"]["loader"]["result"]
    assert {r["dataset"] for r in result["rows"]} == {"av1", "av2"}
    assert all(r["batches_per_s"] > 0 and r["scenes_per_s"] > 0 for r in result["rows"])
    assert {d["format"]: d["scenes"] for d in result["datasets"]} == {"av2": 8, "av1": 8}
    assert all(_finite(s["step_s"]) for s in result["steps"])
    assert all("needs >= " in v["line"] for v in result["verdicts"])


def test_train_eval_and_ddp_metrics_are_finite(report):
    result = report["parts"]["train_eval"]["result"]
    assert [s["step"] for s in report["parts"]["train_eval"]["steps"]] == ["train", "eval"]
    assert result["train"]["epochs"] == 1 and _finite(result["train"]["seconds"])
    for key in ("min_ade_k6", "min_fde_k6", "brier_min_fde_k6"):
        assert _finite(result["train"]["final"][key]) and _finite(result["eval"]["metrics"][key])
    ddp = report["parts"]["ddp_train"]["result"]
    assert ddp["world_size"] == 1 and _finite(ddp["final"]["brier_min_fde_k6"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without "
                    "CUDA; this one has CUDA")
def test_without_cuda_it_asks_for_dry_run(tmp_path):
    proc = _script("gpu_check.py", "--json", str(tmp_path / "x.json"), timeout=60)
    assert proc.returncode == 2 and "--dry-run" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.json").exists()


# ---- loader_throughput's verdicts and report, from made-up numbers ---------------------------

@pytest.fixture(scope="module")
def loader_throughput():
    sys.path.insert(0, str(BENCH))
    try:
        import loader_throughput
    finally:
        sys.path.remove(str(BENCH))
    return loader_throughput


def _row(dataset: str, batch: int, workers: int, rate: float) -> dict[str, Any]:
    return {"dataset": dataset, "with_rpe": True, "batch_size": batch, "workers": workers,
            "batches_per_s": rate, "scenes_per_s": rate * batch, "first_batch_ms": 5.0,
            "after_first_batches_per_s": None if workers else 2 * rate,
            "getitem_ms_per_batch": 20.0, "collate_ms_per_batch": 3.0, "batch_mib": 1.5}


def test_verdicts_count_workers(loader_throughput):
    rows = [_row("av2", 16, 0, 20.0), _row("av2", 16, 1, 6.0), _row("av2", 16, 2, 11.0),
            _row("av1", 32, 0, 4.0), _row("av1", 32, 1, 3.0), _row("av1", 32, 2, 5.0)]
    steps = [{"dataset": "av2", "with_rpe": True, "batch_size": 16, "predictor": "dgfnet",
              "step_s": 0.5}]
    found = {v["dataset"]: v for v in loader_throughput.verdicts(rows, steps, 0.1, 2)}
    # 0 workers do not overlap the step, however fast: the first worker count that reaches 10/s
    assert found["av2"]["needs_workers"] == 2 and not found["av2"]["extrapolated"]
    assert found["av2"]["best_workers"] == 0
    assert "needs >= 2 workers" in found["av2"]["line"] and "0.5 s" in found["av2"]["line"]
    assert "a 0.1 s GPU step needs 10/s" in found["av2"]["line"]
    # none reaches 10/s: 3 batches/s per worker (at 1 worker) gives ceil(10 / 3) = 4
    assert found["av1"]["needs_workers"] == 4 and found["av1"]["extrapolated"]
    assert "extrapolated" in found["av1"]["line"]


def test_markdown_report(loader_throughput):
    rows = [_row("av2", 16, 0, 2.0), _row("av2", 16, 1, 4.0)]
    steps = [{"dataset": "av2", "with_rpe": True, "batch_size": 16, "predictor": "dgfnet",
              "step_s": 1.0}]
    result = {"revision": "abc1234", "torch": "2.x", "device": "cpu", "cpu_count": 2,
              "cpu_affinity": 2, "cpu": {"model": "Some CPU", "capability": "AVX2",
                                         "flags": ["avx2"]},
              "settings": {"threads": 1, "mirror": "fixed", "mirror_prob": 0.3,
                           "epochs_timed": 2, "precision": "fp32", "step_repeats": 3,
                           "overrides": {}},
              "datasets": [{"format": "av2", "scenes": 32}], "rows": rows, "steps": steps,
              "verdicts": loader_throughput.verdicts(rows, steps, 0.1, 2)}
    text = loader_throughput.format_markdown(result)
    assert text.startswith("# Loader throughput at abc1234")
    assert "Some CPU" in text and "AVX2" in text and "AV2 32" in text
    table = [x for x in text.splitlines() if x.startswith("| AV2 |")]
    assert table == [
        "| AV2 | yes | 16 | 0 | 2.00 | 32.0 | 5 | 4.00 | 20.0 | 3.0 | 1.5 | 1 | 2.0x |",
        "| AV2 | yes | 16 | 1 | 4.00 | 64.0 | 5 | - | 20.0 | 3.0 | 1.5 | 1 | 4.0x |"]
    assert "needs >= 3 workers" in text  # 4 batches/s per worker: ceil(10 / 4)


def test_bad_input_is_one_line(loader_throughput, capsys):
    with pytest.raises(SystemExit) as exit_info:
        loader_throughput.main(["--workers", "0,x"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "error: --workers: expected comma-separated integers" in err
    assert "Traceback" not in err
