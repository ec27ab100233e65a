"""Advisory folder locks: one process at a time trains a run folder, runs a job of a workdir, or
fills a feature cache.

`hold` takes an exclusive ``fcntl.flock`` on ``FOLDER/.lock`` (`LOCK_NAME`; the folder and the
file are created when missing) for the duration of a ``with`` block and writes the holder's
``pid``, host and purpose into the file. Another process asking for the folder either gets a
`LockedError` (a ValueError, so the CLI prints it as one line and exits 2) naming the folder
and the holder's pid, or, with ``wait``, waits until the holder lets go (at most ``timeout``
seconds).

Stale locks: the kernel releases a flock when the process holding it exits, however it ends
(``kill -9`` included), so a lock file left behind by a dead process is simply taken over; its
text (the dead pid) only ever serves the error message. The file itself is never deleted
(deleting it would let two processes lock two different files of the same name).

Advisory: only processes that call `hold` respect it. Within one process `hold` is re-entrant:
holding a folder this process already holds nests (e.g. a reproduce job holds its run folder
and the training run inside it holds it again); a forked child does not inherit the right.
"""

from __future__ import annotations

import fcntl
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path

#: the lock file inside a held folder
LOCK_NAME = ".lock"
#: seconds between two tries of a waiting `hold`
POLL_SECONDS = 0.2


class LockedError(ValueError):
    """The folder is held by another live process (one line: the folder and the holder)."""


@dataclass
class _Held:
    pid: int
    fd: int
    depth: int = 1


_HELD: dict[Path, _Held] = {}
_GUARD = threading.Lock()


def lock_path(folder: str | Path) -> Path:
    """The lock file of `folder`."""
    return Path(folder) / LOCK_NAME


def holder(folder: str | Path) -> str:
    """What the lock file of `folder` says about its (last) holder, e.g. ``"pid 4242 on host
    (training)"``; ``"an unknown process"`` when it says nothing readable."""
    try:
        text = lock_path(folder).read_text().split(maxsplit=2)
    except OSError:
        text = []
    if len(text) < 2 or not text[0].isdigit():
        return "an unknown process"
    what = f" ({text[2].strip()})" if len(text) > 2 else ""
    return f"pid {text[0]} on {text[1]}{what}"


def _locked_message(folder: Path, what: str, waited: float | None) -> str:
    after = f" (waited {waited:.0f} s)" if waited is not None else ""
    return (f"cannot take {folder} for {what}{after}: it is held by {holder(folder)}; wait "
            f"for that process to finish or stop it (lock file {lock_path(folder)})")


@contextmanager
def hold(folder: str | Path, what: str, wait: bool = False, timeout: float | None = None,
         announce: bool = True) -> Iterator[Path]:
    """Hold `folder` exclusively for the ``with`` block (module docstring); yields the lock file.

    Args:
        what: what this process does with the folder (``"training"``, ``"job <id>"``): written
            into the lock file and used in messages.
        wait: when another process holds it, wait for it instead of raising `LockedError`.
        timeout: with `wait`, raise `LockedError` after this many seconds (None: no limit).
        announce: with `wait`, print one line naming the holder when the wait begins.
    """
    folder = Path(folder).resolve()
    pid = os.getpid()
    with _GUARD:
        mine = _HELD.get(folder)
        if mine is not None and mine.pid == pid:
            mine.depth += 1
            nested = True
        else:
            nested = False
    if nested:
        try:
            yield lock_path(folder)
        finally:
            with _GUARD:
                _HELD[folder].depth -= 1
        return
    fd = _acquire(folder, what, wait, timeout, announce)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{pid} {socket.gethostname()} {what}\n".encode(), 0)
        with _GUARD:
            _HELD[folder] = _Held(pid, fd)
        try:
            yield lock_path(folder)
        finally:
            with _GUARD:
                _HELD.pop(folder, None)
            os.ftruncate(fd, 0)  # still held: nobody reads a half-cleared file
    finally:
        os.close(fd)  # releases the flock


def _acquire(folder: Path, what: str, wait: bool, timeout: float | None,
             announce: bool) -> int:
    """An open descriptor of `folder`'s lock file with the flock taken (or `LockedError`)."""
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock_path(folder), os.O_RDWR | os.O_CREAT, 0o644)
    start = time.monotonic()
    told = False
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return fd
            except BlockingIOError:
                pass
            waited = time.monotonic() - start
            if not wait:
                raise LockedError(_locked_message(folder, what, None))
            if timeout is not None and waited >= timeout:
                raise LockedError(_locked_message(folder, what, waited))
            if announce and not told:
                print(f"waiting for {folder}: held by {holder(folder)}", flush=True)
                told = True
            time.sleep(POLL_SECONDS if timeout is None
                       else max(0.0, min(POLL_SECONDS, timeout - waited)))
    except BaseException:
        os.close(fd)
        raise


def hold_cache(cache_dir: str | Path, wait: bool = True,
               timeout: float | None = None) -> AbstractContextManager[Path]:
    """`hold` of a feature cache folder while it is filled (waits by default: the other
    process is writing the same cache, which is then found complete)."""
    return hold(cache_dir, "preprocessing", wait=wait, timeout=timeout)
