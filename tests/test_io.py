"""Temp files of writers that died, zombies included, are removed; a live writer's are kept."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from trajbench.io import process_running, remove_stale_temp_files, temp_path

LINUX = Path("/proc/self/stat").is_file()


def _exited_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()  # reaped: the pid no longer exists (unless the system reuses it at once)
    return proc.pid


def _zombie() -> subprocess.Popen:
    """A child that has exited and that nobody has reaped yet (state Z)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        stat = Path(f"/proc/{proc.pid}/stat").read_text()
        if stat[stat.rindex(")") + 2 :].split()[0] == "Z":
            return proc
        time.sleep(0.01)
    raise AssertionError("the child did not exit")


def test_this_process_is_running():
    assert process_running(os.getpid())


@pytest.mark.skipif(not LINUX, reason="zombies are read from /proc (Linux)")
def test_a_zombie_is_not_running_and_its_temp_file_goes(tmp_path):
    zombie = _zombie()
    try:
        assert not process_running(zombie.pid)
        stale = tmp_path / f".shard-00001.safetensors.tmp-{zombie.pid}"
        stale.write_bytes(b"half a shard")
        live = temp_path(tmp_path / "shard-00002.safetensors")  # this process: still writing
        live.write_bytes(b"in progress")
        exited = _exited_pid()
        gone = tmp_path / f".index.json.tmp-{exited}"
        gone.write_text("{")
        odd = tmp_path / ".config.json.tmp-notapid"
        odd.write_text("{")
        remove_stale_temp_files(tmp_path)
        reused = [gone.name] if process_running(exited) else []  # a pid reused meanwhile
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, *reused])
    finally:
        zombie.wait()
