"""Advisory folder locks (`trajbench.locks`): a second process cannot train a held run folder
(one error line naming the holder's pid, exit 2), a holder killed with -9 leaves a lock that the
next run takes over, and two reproduce processes never run the same job twice.

The other process is a ``python -c`` subprocess that holds a folder and sleeps.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from small_configs import SMALL_DGFNET
from torch_threads import one_torch_thread

from trajbench.cli import main
from trajbench.engine.requests import EvalRequest
from trajbench.experiments import launchers
from trajbench.experiments.jobs import Job
from trajbench.locks import LOCK_NAME, LockedError, hold, hold_cache, holder

#: holds argv[1] for argv[2] seconds, then writes the files named by argv[3:] (relative to it)
HOLDER = """\
import sys, time
from pathlib import Path
from trajbench.locks import hold
with hold(sys.argv[1], "test holder"):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
    for name in sys.argv[3:]:
        (Path(sys.argv[1]) / name).parent.mkdir(parents=True, exist_ok=True)
        (Path(sys.argv[1]) / name).write_text("x")
"""


@pytest.fixture(scope="module", autouse=True)
def locks_one_thread():
    with one_torch_thread():
        yield


@pytest.fixture()
def spawn():
    """Start a holder subprocess of a folder; returns it once it holds the folder."""
    started: list[subprocess.Popen] = []

    def start(folder: Path, seconds: float = 60.0, *files: str) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder), str(seconds),
                                 *files], stdout=subprocess.PIPE, text=True)
        started.append(proc)
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def _try_hold(folder: Path) -> subprocess.CompletedProcess:
    code = ("import sys\nfrom trajbench.locks import hold, LockedError\ntry:\n"
            "    with hold(sys.argv[1], 'probe'):\n        print('got it')\n"
            "except LockedError as exc:\n    print(exc)\n")
    return subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True,
                          text=True, timeout=30)


def lock_text(folder: Path) -> str:
    return (folder / LOCK_NAME).read_text()


# ---- the lock module ----------------------------------------------------------------------

def test_a_held_folder_refuses_another_process_in_one_line(tmp_path):
    folder = tmp_path / "run"
    with hold(folder, "training") as lock:
        assert lock == folder.resolve() / LOCK_NAME
        pid, _host, what = lock.read_text().split(maxsplit=2)
        assert int(pid) == os.getpid() and what.strip() == "training"
        assert holder(folder).startswith(f"pid {os.getpid()} on ")
        out = _try_hold(folder).stdout
        assert out.count("\n") == 1
        assert f"cannot take {folder.resolve()} for probe: it is held by pid {os.getpid()}" in out
        assert "(training)" in out
    assert _try_hold(folder).stdout == "got it\n"  # released: the other process gets it
    assert lock.is_file() and lock.read_text() == ""


def test_same_process_reentry_nests(tmp_path):
    folder = tmp_path / "run"
    with hold(folder, "job abc"), hold(folder, "training"):
        assert "job abc" in lock_text(folder)  # the outer holder's record stays
        assert "held by pid" in _try_hold(folder).stdout
    assert _try_hold(folder).stdout == "got it\n"


def test_a_stale_lock_file_of_a_dead_process_is_taken_over(tmp_path, spawn):
    folder = tmp_path / "run"
    proc = spawn(folder)
    with pytest.raises(LockedError, match=f"held by pid {proc.pid} on .* \\(test holder\\)"), \
            hold(folder, "training"):
        pass
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert f"{proc.pid} " in lock_text(folder)  # the dead holder's text is left behind
    with hold(folder, "training"):
        assert lock_text(folder).startswith(f"{os.getpid()} ")


def test_waiting_for_the_holder(tmp_path, spawn, capsys):
    folder = tmp_path / "cache"
    proc = spawn(folder, 60.0)
    t0 = time.monotonic()
    with pytest.raises(LockedError, match=r"\(waited 0 s\): it is held by pid"), \
            hold_cache(folder, timeout=0.4):
        pass
    assert 0.3 < time.monotonic() - t0 < 5
    assert f"waiting for {folder.resolve()}: held by pid {proc.pid}" in capsys.readouterr().out
    proc.kill()
    proc.wait()
    spawn(folder, 0.5)  # lets go after half a second
    with hold(folder, "preprocessing", wait=True, timeout=20):
        assert lock_text(folder).startswith(f"{os.getpid()} ")


# ---- trajbench train ----------------------------------------------------------------------

def _train_args(root: Path, out: Path) -> list[str]:
    args = ["train", "--predictor", "dgfnet", "--dataset", "av1", "--root", str(root),
            "--option", f"map_dir={root / 'map_files'}", "--option", "map_radius=30",
            "--seed", "0", "--out", str(out), "--workdir", str(out.parent), "--epochs", "1",
            "--batch-size", "4", "--threads", "1", "--no-progress"]
    for key, value in SMALL_DGFNET.items():
        args += ["--set", f"{key}={value}"]
    return args


def test_train_refuses_a_held_run_folder_then_takes_over_a_killed_holder(
        synthetic_av1_root, tmp_path, spawn, capsys):
    run_dir = tmp_path / "work" / "run"
    proc = spawn(run_dir)
    assert main(_train_args(synthetic_av1_root, run_dir)) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and f"held by pid {proc.pid}" in err[0] and str(run_dir) in err[0]
    assert not (run_dir / "config.json").exists()  # nothing was written
    os.kill(proc.pid, signal.SIGKILL)  # a holder that dies without cleaning up
    proc.wait()
    assert main(_train_args(synthetic_av1_root, run_dir)) == 0
    assert (run_dir / "DONE").is_file()
    assert _try_hold(run_dir).stdout == "got it\n"  # released after the run


# ---- the experiments runner ---------------------------------------------------------------

def _eval_job(workdir: Path, name: str) -> Job:
    run_dir = workdir / "runs" / name
    return Job(name, "constant_velocity", {}, 0, run_dir,
               EvalRequest(out=run_dir / "eval-val", predictor="constant_velocity",
                           dataset="synthetic", root=workdir / "data"))


def _finish(job: Job) -> None:
    job.eval_dir.mkdir(parents=True, exist_ok=True)
    for path in (job.metrics_path, job.store):
        path.write_text("x")


def test_a_job_held_by_another_process_is_not_run_twice(tmp_path, spawn, monkeypatch, capsys):
    ran: list[Path] = []

    def fake_run(request: EvalRequest) -> None:
        ran.append(Path(request.out))
        job = next(j for j in jobs if j.evaluation is request)
        _finish(job)

    monkeypatch.setattr(launchers, "run_request", fake_run)
    jobs = [_eval_job(tmp_path, "a"), _eval_job(tmp_path, "b")]
    a, b = jobs
    # another reproduce runs job a, and finishes it after a second
    proc = spawn(a.run_dir, 1.0, "eval-val/metrics.json", "eval-val/predictions.parquet")
    with pytest.raises(LockedError, match=f"held by pid {proc.pid}"):
        launchers.run_job(a, wait=False)
    timed_out = launchers.run_job(a, wait=True, timeout=0.2)
    assert timed_out.failed and "waited" in timed_out.detail and a.error_log.is_file()
    outcomes = launchers.LocalLauncher().launch(jobs)
    out = capsys.readouterr().out
    assert "coming back to it after the other jobs" in out
    assert f"waiting for {a.run_dir.resolve()}: held by pid {proc.pid}" in out
    assert [o.state for o in outcomes.values()] == ["done", "done"]
    assert list(outcomes) == [a.run_dir, b.run_dir]
    assert ran == [b.eval_dir]  # job a was done by the other process, never here
    assert proc.wait(timeout=30) == 0


def test_a_second_preprocess_of_a_cache_waits_for_the_first(spawn, tmp_path, capsys):
    from trajbench.data.preprocess import preprocess
    from trajbench.datasets.synthetic import generate
    from trajbench.datasets.synthetic_source import SyntheticAdapter

    root = tmp_path / "data"
    generate("av1", root, 2, seed=1, split="val", progress=False)
    first = preprocess(SyntheticAdapter(), root, "val", tmp_path / "cache", progress=False)
    holder_proc = spawn(first.cache_dir, 1.5)
    capsys.readouterr()
    start = time.monotonic()
    second = preprocess(SyntheticAdapter(), root, "val", tmp_path / "cache", progress=False)
    waited = time.monotonic() - start
    assert holder_proc.wait(timeout=30) == 0
    assert waited >= 1.0 and f"waiting for {first.cache_dir}: held by pid " in \
        capsys.readouterr().out
    assert (second.cache_dir, second.resumed_shards, second.written_shards) == \
        (first.cache_dir, 1, 0)
