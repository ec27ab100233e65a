"""Atomic file writes and the one content digest every identity in trajbench uses.

Writers put a file under a temporary name in the same folder (``.NAME.tmp-PID``), fsync it and
rename it over the target, so a kill at any moment leaves the old file or the new one, never
half of either. `stable_digest` is the hash behind run ids, job keys, cache versions and
ensemble names: SHA-256 of canonical JSON (sorted keys, no whitespace), cut to ``length`` hex
digits.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any


def stable_digest(payload: Any, length: int = 16) -> str:
    """``length`` hex digits of the SHA-256 of `payload` as canonical JSON.

    Canonical: sorted keys, ``(",", ":")`` separators, NaN refused; values JSON cannot hold are
    written with ``str`` (paths). The same payload gives the same digest in every process and on
    every platform.
    """
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False,
                      default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def temp_path(path: Path) -> Path:
    """The temporary name a writer in this process uses for `path` (``.NAME.tmp-PID``)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def durable_replace(tmp: Path, path: Path) -> None:
    """fsync `tmp`, rename it to `path`, fsync the folder: a crash leaves old or new, never half."""
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def process_running(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie (killed, not yet reaped by its parent).

    A killed worker whose parent died too stays a zombie until init reaps it, which in a
    container may be never; it still answers ``kill(pid, 0)``. Zombies are read from
    ``/proc/PID/stat`` where there is one (Linux); elsewhere ``kill(pid, 0)`` decides.
    """
    try:
        os.kill(pid, 0)  # raises if no such process
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by someone else
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat[stat.rindex(")") + 2 :].split()[0] not in ("Z", "X")


def remove_stale_temp_files(folder: Path) -> None:
    """Delete temp files left by writers that are no longer running (`process_running`)."""
    for tmp in Path(folder).glob(".*.tmp-*"):
        try:
            pid = int(tmp.name.rsplit("-", 1)[1])
        except ValueError:
            tmp.unlink(missing_ok=True)
            continue
        if not process_running(pid):
            tmp.unlink(missing_ok=True)


def replace_from_temp(path: Path, write: Callable[[Path], object]) -> None:
    """Write `path` atomically: ``write(tmp)`` fills `temp_path`, then `durable_replace`. A
    failed write (disk full, an exception of `write`) removes the temp file before raising, so
    nothing half-written stays behind."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        write(tmp)
        durable_replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: Path, text: str) -> None:
    """Write `text` to `path` atomically (module docstring)."""
    replace_from_temp(Path(path), lambda tmp: tmp.write_text(text))


class AtomicParquetWriter:
    """A Parquet file written row group by row group under `temp_path` and moved over `path` by
    `close` (`durable_replace`); `abort` removes the temporary file and leaves an older `path`
    untouched. ``kwargs`` go to ``pyarrow.parquet.ParquetWriter``."""

    def __init__(self, path: Path, schema: Any, **kwargs: Any) -> None:
        import pyarrow.parquet as pq

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = temp_path(self.path)
        self._writer: Any = pq.ParquetWriter(self._tmp, schema, **kwargs)

    @property
    def closed(self) -> bool:
        return self._writer is None

    def write_table(self, table: Any) -> None:
        """Append `table` as one row group."""
        if self._writer is None:
            raise ValueError(f"{self.path}: the writer is closed")
        self._writer.write_table(table, row_group_size=max(len(table), 1))

    def close(self, metadata: dict[str, str] | None = None) -> Path:
        """Add the file's key-value `metadata`, finish the file and move it into place."""
        if self._writer is None:
            raise ValueError(f"{self.path}: the writer is closed")
        try:
            if metadata:
                self._writer.add_key_value_metadata(metadata)
            self._writer.close()
            self._writer = None
            durable_replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise
        return self.path

    def abort(self) -> None:
        if self._writer is not None:
            with contextlib.suppress(Exception):  # the file is thrown away anyway
                self._writer.close()
            self._writer = None
        self._tmp.unlink(missing_ok=True)
