"""Worker processes die with their parent, and the cache does not depend on how it was made.

`trajbench preprocess --workers 2` killed with SIGKILL leaves no worker behind (found through
``/proc``: the parent's children, and any process whose command line names the cache folder),
and the rerun completes to a cache equal, tensor by tensor and byte by byte, to an uninterrupted
run. DataLoader workers of the training loop die with it too, and so does a worker whose
platform has no ``prctl`` (the watchdog thread). Two independent runs write byte-identical
shards.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from trajbench.cli import main
from trajbench.data.cache import FeatureCache
from trajbench.data.preprocess import preprocess
from trajbench.registry import build_adapter

REPO = Path(__file__).resolve().parents[2]
SCENES = 24

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").is_file(),
                                reason="reads processes from /proc (Linux)")


def _stat(pid: int) -> tuple[str, int, int] | None:
    """``(state, ppid, start time)`` of a process from ``/proc/PID/stat``, None when gone."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = raw[raw.rindex(")") + 2 :].split()  # after "pid (comm) "
    return fields[0], int(fields[1]), int(fields[19])


def _children(pid: int) -> list[tuple[int, int]]:
    """``(pid, start time)`` of the live children of `pid`."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            stat = _stat(int(entry.name))
            if stat is not None and stat[1] == pid and stat[0] != "Z":
                found.append((int(entry.name), stat[2]))
    return found


def _alive(pid: int, start: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[0] != "Z" and stat[2] == start


def _naming(text: str) -> list[int]:
    """Live processes whose command line contains `text`."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        stat = _stat(int(entry.name))
        if text in cmdline and stat is not None and stat[0] != "Z":
            found.append(int(entry.name))
    return found


def _wait_gone(procs: list[tuple[int, int]], seconds: float) -> list[int]:
    deadline = time.monotonic() + seconds
    while True:
        alive = [pid for pid, start in procs if _alive(pid, start)]
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.05)


def _kill_all(pids: list[int]) -> None:
    for pid in pids:  # clean up after a failing assertion: only the processes this test made
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def worker_root(tmp_path_factory) -> Path:
    from trajbench.datasets.synthetic import generate

    root = tmp_path_factory.mktemp("workers") / "data"
    generate("av2", root, SCENES, seed=3, split="train", workers=2, progress=False)
    return root


@pytest.fixture(scope="module")
def worker_reference(worker_root: Path) -> Path:
    """An uninterrupted serial run (in this process) into ``ref``: the cache folder."""
    report = preprocess(build_adapter("synthetic"), worker_root, "train",
                        worker_root.parent / "ref", shard_size=1, progress=False,
                        dataset_name="synthetic")
    assert report.succeeded == SCENES
    return report.cache_dir


def _cli(root: Path, out: Path, workers: int = 2) -> list[str]:
    return ["preprocess", "--dataset", "synthetic", "--root", str(root), "--split", "train",
            "--out", str(out), "--workers", str(workers), "--shard-size", "1", "--no-progress"]


def _shard_bytes(cache_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((cache_dir / "shards").iterdir())}


def test_preprocess_workers_die_with_a_killed_parent(worker_root, worker_reference, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "trajbench", *_cli(worker_root, out)],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[tuple[int, int]] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if len(list(out.glob("*/shards/shard-*.safetensors"))) >= 2:
                workers = _children(proc.pid)
                if len(workers) >= 2:
                    break
            time.sleep(0.01)
        assert proc.poll() is None, "preprocess finished before it could be killed"
        assert len(workers) >= 2, workers  # the pool's two workers are running
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        survivors = _wait_gone(workers, seconds=3)
        assert survivors == []
        assert _naming(str(out)) == []  # nothing else still working on this cache either
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        _kill_all([pid for pid, start in workers if _alive(pid, start)])
    cache_dir = next(out.iterdir())
    assert not (cache_dir / "index.json").exists()
    written = len(list(cache_dir.glob("shards/shard-*.safetensors")))
    assert 2 <= written < SCENES

    assert main(_cli(worker_root, out)) == 0  # the same command again: resumes, completes
    assert cache_dir.name == worker_reference.name
    got, ref = FeatureCache(cache_dir), FeatureCache(worker_reference)
    assert len(got) == len(ref) == SCENES
    for i in range(SCENES):
        assert got.meta(i) == ref.meta(i)
        a, b = got.arrays(i), ref.arrays(i)
        assert a.keys() == b.keys()
        assert all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a), i
    assert _shard_bytes(cache_dir) == _shard_bytes(worker_reference)
    assert not list(cache_dir.glob("shards/.*tmp*"))  # the killed workers' temp files are gone


def test_two_runs_write_byte_identical_shards(worker_root, worker_reference, tmp_path):
    """A second run in a fresh interpreter (2 workers) against the serial in-process run: the
    safetensors header (metadata table included) is written in a fixed order."""
    from safetensors import safe_open
    from safetensors.numpy import load_file

    from trajbench.data.cache import FORMAT, ShardReader

    subprocess.run([sys.executable, "-m", "trajbench", *_cli(worker_root, tmp_path)], cwd=REPO,
                   check=True, capture_output=True)
    cache_dir = tmp_path / worker_reference.name
    mine, ref = _shard_bytes(cache_dir), _shard_bytes(worker_reference)
    assert len(mine) == SCENES and mine == ref
    assert (cache_dir / "index.json").read_bytes() == \
        (worker_reference / "index.json").read_bytes()
    shard = sorted((cache_dir / "shards").iterdir())[0]
    standard, ours = load_file(str(shard)), ShardReader(shard)
    assert standard.keys() == ours._tensors.keys()  # still a valid safetensors file
    assert all(np.array_equal(standard[k], ours._tensors[k]) for k in standard)
    with safe_open(str(shard), "np") as f:  # and its metadata table too
        assert f.metadata()["format"] == FORMAT
        assert json.loads(f.metadata()["files"]) == [m["source"] for m in ours.metas]


_LOADER_SCRIPT = """
import sys, time
from trajbench.data.batch import SceneDataset
from trajbench.engine.data import loader

class Slow(SceneDataset):
    def __getitem__(self, index):
        time.sleep(0.2)
        return super().__getitem__(index)

ds = Slow(sys.argv[1])
it = iter(loader(ds, [[i % len(ds)] for i in range(1000)], with_rpe=False, num_workers=2))
next(it)
print("ready", flush=True)
for _ in it:
    pass
"""


def test_dataloader_workers_die_with_a_killed_parent(worker_reference):
    """Faster than torch's own watchdog (which polls every 5 s, and only between samples)."""
    proc = subprocess.Popen([sys.executable, "-c", _LOADER_SCRIPT, str(worker_reference)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    workers: list[tuple[int, int]] = []
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        workers = _children(proc.pid)
        assert len(workers) == 2, workers
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        assert _wait_gone(workers, seconds=2) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        _kill_all([pid for pid, start in workers if _alive(pid, start)])


_DIE_SCRIPT = """
import os, sys, time
from trajbench.data import preprocess as P

if sys.argv[1] == "watchdog":  # a platform without prctl
    P._set_parent_death_signal = lambda sig: False
pid = os.fork()
if pid == 0:
    P.die_with_parent(os.getppid(), poll_seconds=0.05)
    time.sleep(60)
    os._exit(0)
print(pid, flush=True)
time.sleep(60)
"""


@pytest.mark.parametrize("how", ["prctl", "watchdog"])
def test_die_with_parent(how):
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(_DIE_SCRIPT), how],
                            cwd=REPO, stdout=subprocess.PIPE, text=True)
    child: list[tuple[int, int]] = []
    try:
        assert proc.stdout is not None
        pid = int(proc.stdout.readline())
        time.sleep(0.3)  # let the child call die_with_parent
        stat = _stat(pid)
        assert stat is not None and stat[1] == proc.pid
        child = [(pid, stat[2])]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        assert _wait_gone(child, seconds=2) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        _kill_all([p for p, start in child if _alive(p, start)])
