"""Resume after ``kill -9``: same final metrics as an uninterrupted run, no duplicate log lines."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

from conftest import python_cmd, train_args

from trajbench.cli import main
from trajbench.engine import is_done
from trajbench.engine.runs import load_checkpoint

REPO = Path(__file__).resolve().parents[2]


def _log(run_dir: Path) -> list[dict]:
    path = run_dir / "log.jsonl"
    out = []
    for line in (path.read_text().splitlines() if path.is_file() else []):
        with contextlib.suppress(json.JSONDecodeError):  # a line torn by the kill
            out.append(json.loads(line))
    return out


def _kill_mid_epoch(args: list[str], run_dir: Path, timeout: float = 60) -> None:
    """Start ``python -m trajbench`` and kill -9 it once epoch 1 is checkpointed and epoch 2
    (index 1) has logged a step."""
    proc = subprocess.Popen(python_cmd("-m", "trajbench", *args), cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and proc.poll() is None:
            if (run_dir / "last.pt").is_file() and any(
                    x["kind"] == "step" and x["epoch"] >= 1 for x in _log(run_dir)):
                os.kill(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.01)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]


def test_resume_after_kill_matches_an_uninterrupted_run(reference_run, engine_data, workdir):
    run_dir = workdir / "killed"
    args = train_args(engine_data, workdir, "killed")
    _kill_mid_epoch(args, run_dir)
    assert not is_done(run_dir)
    assert load_checkpoint(run_dir / "last.pt")["epoch"] >= 1
    epochs_before = [x["epoch"] for x in _log(run_dir) if x["kind"] == "epoch"]
    assert epochs_before and max(epochs_before) < 2  # killed before the end

    assert main(args) == 0  # the same command again: resumes
    assert is_done(run_dir)
    lines = _log(run_dir)
    assert [x["epoch"] for x in lines if x["kind"] == "epoch"] == [0, 1, 2]
    assert [x["step"] for x in lines if x["kind"] == "step"] == list(range(12))

    ref = json.loads((reference_run / "metrics.json").read_text())
    got = json.loads((run_dir / "metrics.json").read_text())
    assert got["run_id"] == ref["run_id"] and got["best_epoch"] == ref["best_epoch"]
    for key in ("best", "final"):
        for name, value in ref[key].items():
            assert abs(got[key][name] - value) <= 1e-6 * max(1.0, abs(value)), (key, name)
    assert got["history"] == ref["history"]  # in fact bit-identical on CPU
    ref_steps = [x["loss"] for x in _log(reference_run) if x["kind"] == "step"]
    assert [x["loss"] for x in lines if x["kind"] == "step"] == ref_steps
