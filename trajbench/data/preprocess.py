"""``trajbench preprocess``: scenario files → feature cache, in parallel, resumable, fault-tolerant.

Scenario files are sorted and cut into shards of ``shard_size``; each worker process loads,
featurises and writes whole shards (`trajbench.data.cache.write_shard`, atomic). A scenario
that fails (`SceneError` from the adapter or the feature builder, or any unexpected exception)
is recorded in its shard with the file and the reason and skipped; the run continues. A broken
set-up (`DatasetConfigError` such as a missing AV1 map, `OSError`, `MemoryError`) stops the run
without writing the shard, so that the resumed run retries it. Re-running with the same
arguments skips every shard already written, so a run killed at any point (even ``kill -9``)
resumes where it stopped. A shard counts as written only while its inputs are unchanged: each
shard records the size and modification time of every scenario's input files
(`DatasetAdapter.input_files`, `trajbench.data.cache.file_stamp`), and a shard whose files
changed since is rebuilt (the report lists those files, `PreprocessReport.changed`).
``index.json`` is written last and marks the cache complete. Worker processes die with the
parent (`die_with_parent`): a killed run leaves no orphans writing on.

`find_complete_cache` finds, without building anything, the complete and up-to-date cache of a
whole split (the folder ``preprocess(..., limit=None)`` fills, `cache_folder`; its shards
checked as a resumed run checks them, `check_shard`), and `CompleteCache.first` the cache
indices of the first N files' scenes in it: ``--limit N`` reads those instead of building a
cache of its own (`trajbench.engine.data.prepare_split`).
"""

from __future__ import annotations

import ctypes
import gc
import json
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

import trajbench
from trajbench.adapter import DatasetAdapter, DatasetConfigError
from trajbench.config_fields import check_count
from trajbench.data.cache import (
    cache_version,
    code_version,
    file_stamp,
    inputs_digest,
    read_shard_metadata,
    shard_path,
    write_shard,
)
from trajbench.features.builder import build_primitives
from trajbench.features.config import FeatureConfig
from trajbench.io import atomic_write_text, remove_stale_temp_files
from trajbench.locks import LockedError, hold_cache
from trajbench.scene import SceneError

log = logging.getLogger(__name__)

#: ``prctl`` option: the signal a process gets when its parent thread dies (Linux)
PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int | None = None, poll_seconds: float = 1.0) -> None:
    """Make this (worker) process end when its parent dies, even by ``kill -9``.

    Called first thing in a worker (the preprocess pool's initializer, the DataLoader's
    ``worker_init_fn``). On Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills the
    worker when the parent (strictly: the parent thread that started it) exits. Elsewhere, or
    when prctl fails, a daemon thread polls ``os.getppid()`` every `poll_seconds` and exits the
    process when it changes. `parent_pid`: the pid the worker must have as parent (a parent that
    died before this call is caught too); None: the current parent.
    """
    expected = os.getppid() if parent_pid is None else parent_pid
    if _set_parent_death_signal(signal.SIGKILL):
        if os.getppid() != expected:  # the parent died before prctl took effect
            os._exit(1)
        return
    threading.Thread(target=_watch_parent, args=(expected, poll_seconds), daemon=True,
                     name="trajbench-parent-watchdog").start()


def _set_parent_death_signal(sig: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent_pid: int, poll_seconds: float) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(1)
        time.sleep(poll_seconds)


@dataclass
class PreprocessReport:
    """What a preprocess run did."""

    cache_dir: Path
    total: int
    succeeded: int
    failed: int
    resumed_shards: int
    written_shards: int
    seconds: float
    failures: list[dict[str, str]] = field(default_factory=list)
    #: input files whose size or modification time changed since their shard was written
    #: (those shards were rebuilt); shards written before stamps count all their files
    changed: list[str] = field(default_factory=list)

    @property
    def reasons(self) -> Counter:
        """Failure counts by reason (file names stripped)."""
        return Counter(f["reason"] for f in self.failures)

    def summary(self) -> str:
        lines = [
            f"cache: {self.cache_dir}",
            f"scenarios: {self.total} | succeeded: {self.succeeded} | failed: {self.failed} "
            f"| shards written: {self.written_shards}, resumed: {self.resumed_shards} "
            f"| {self.seconds:.1f} s",
        ]
        if self.changed:
            shown = ", ".join(Path(f).name for f in self.changed[:5])
            more = f" and {len(self.changed) - 5} more" if len(self.changed) > 5 else ""
            lines.append(f"  inputs changed since the cache was written, their shards rebuilt: "
                         f"{len(self.changed)} file(s): {shown}{more}")
        for reason, n in self.reasons.most_common():
            lines.append(f"  {n:6d} x {reason}")
        for failure in self.failures[:5]:
            lines.append(f"  e.g. {failure['source']}: {failure['reason']}")
        if self.failures:
            lines.append(f"  (all failures: {self.cache_dir / 'index.json'})")
        return "\n".join(lines)


#: most agents / lane segments one scene may have (a scene beyond is skipped with its reason:
#: the RPE of a batch is [B, 5, A + L, A + L], so one 20,000-track scene would take tens of GB;
#: real AV1 / AV2 scenes stay far below)
MAX_AGENTS = 2000
MAX_LANES = 4000


def size_limit_reason(n_agents: int, n_lanes: int, max_agents: int, max_lanes: int) -> str | None:
    """Why a scene of `n_agents` agents and `n_lanes` lane segments is too large (None: fits)."""
    over = [f"{n} {what} (limit {limit}: preprocess --max-{what})"
            for n, what, limit in ((n_agents, "agents", max_agents),
                                   (n_lanes, "lanes", max_lanes)) if n > limit]
    if not over:
        return None
    return "scene too large: " + " and ".join(over)


def cache_folder(adapter: DatasetAdapter, split: str, out: str | Path, files: list[str],
                 config: FeatureConfig, shard_size: int, dataset_name: str | None = None,
                 max_agents: int = MAX_AGENTS, max_lanes: int = MAX_LANES) -> Path:
    """The cache folder below `out` that `preprocess` fills with `files` (the split's scenario
    files, or the first ``limit`` of them): ``<dataset>-<split>-<version>-<inputs>``, the
    version from the adapter's fingerprint, the feature config and the feature code
    (`cache_version`), the inputs from the file list, the sharding and non-default scene-size
    limits (`inputs_digest`)."""
    name = dataset_name or adapter.name
    version = cache_version(adapter.fingerprint(), config)
    limits = None if (max_agents, max_lanes) == (MAX_AGENTS, MAX_LANES) else [max_agents,
                                                                              max_lanes]
    return Path(out) / f"{name}-{split}-{version}-{inputs_digest(files, shard_size, limits)}"


def check_shard(adapter: DatasetAdapter, path: Path, chunk: list[str]
                ) -> tuple[dict[str, Any] | None, list[str]]:
    """Whether the shard at `path` holds the scenario files `chunk` as they are now:
    ``(metadata, changed)``. ``metadata`` is None when the shard is missing, partial, of another
    format or of other files (it must be built); else ``changed`` lists the files of `chunk`
    whose `file_stamp` differs from the one the shard recorded (every file for a shard written
    before stamps): empty means the shard is up to date, otherwise it must be rebuilt."""
    meta = read_shard_metadata(path)
    if meta is None or meta["files"] != chunk:
        return None, []
    now = [file_stamp(adapter.input_files(Path(f))) for f in chunk]
    if meta["stamps"] == now:
        return meta, []
    before = meta["stamps"] or [None] * len(chunk)
    changed = [f for f, a, b in zip(chunk, before, now, strict=True) if a != b]
    return meta, changed


@dataclass(frozen=True)
class CacheSubset:
    """The scenes of the first ``total`` scenario files of a split within its full cache."""

    cache_dir: Path
    #: the cache's scene indices of those files' scenes, in file order
    indices: list[int]
    #: scenario files of the subset (some may have been skipped by preprocessing)
    total: int
    #: the skipped files of the subset, with their reasons (as in ``index.json``)
    failures: list[dict[str, str]]
    #: scenario files and scenes of the whole cache
    cache_total: int
    cache_scenes: int


@dataclass(frozen=True)
class CompleteCache:
    """A complete feature cache of a whole split (`find_complete_cache`)."""

    cache_dir: Path
    #: every scenario file of the split, in order (the cache's inputs)
    files: list[str]
    shard_size: int
    #: its ``index.json``
    index: dict[str, Any]
    #: metadata of the shards found up to date (`read_shard_metadata`), by shard number
    shards: dict[int, dict[str, Any]]

    def first(self, n: int) -> CacheSubset | None:
        """The scenes of the first `n` scenario files (all files when `n` exceeds them), or
        None when they cannot be told apart (their shards were not checked, or a shard's
        scenes and failures name none of its files).

        Preprocessing keeps every shard's scenes in file order and leaves skipped files out,
        so those scenes are the cache's first ones; in the shard holding file `n` they are
        matched to their files by source (the scenes', else the failures')."""
        n = min(int(n), len(self.files))
        size = self.shard_size
        count, failures = 0, []
        for i in range(-(-n // size)):
            meta = self.shards.get(i)
            if meta is None:
                return None
            chunk = self.files[i * size : (i + 1) * size]
            take = min(n - i * size, len(chunk))
            if take == len(chunk):
                count += len(meta["scenes"])
                failures += meta["failures"]
                continue
            located = _locate_scenes(meta, chunk)
            if located is None:
                return None
            scene_pos, failed = located
            count += sum(j < take for j in scene_pos)
            failures += [rec for j, rec in failed if j < take]
        return CacheSubset(self.cache_dir, list(range(count)), n, failures,
                           int(self.index["total"]), int(self.index["scenes"]))


def _positions(records: list[dict[str, Any]], pos: dict[str, int]) -> list[int] | None:
    """The chunk positions of the ``source`` of each of `records`, or None unless every one
    names a file of the chunk, in increasing order."""
    out: list[int] = []
    for record in records:
        j = pos.get(str(record.get("source")))
        if j is None or (out and j <= out[-1]):
            return None
        out.append(j)
    return out


def _locate_scenes(meta: dict[str, Any], chunk: list[str]
                   ) -> tuple[list[int], list[tuple[int, dict[str, str]]]] | None:
    """``(position in chunk of each scene, [(position, failure record)] of the skipped
    files)`` of one shard of `chunk`, or None when its sources do not tell (`_process_shard`
    writes one scene or one failure per file, both in file order; a failure's source may be
    another input of the scene, e.g. an AV2 map)."""
    scenes, fails = meta["scenes"], meta["failures"]
    if len(scenes) + len(fails) != len(chunk):
        return None
    pos = {f: j for j, f in enumerate(chunk)}
    scene_pos = _positions(scenes, pos)
    if scene_pos is None:
        failed = _positions(fails, pos)
        if failed is None:
            return None
        scene_pos = sorted(set(range(len(chunk))) - set(failed))
    failed_pos = sorted(set(range(len(chunk))) - set(scene_pos))
    return scene_pos, list(zip(failed_pos, fails, strict=True))


def find_complete_cache(
    adapter: DatasetAdapter,
    root: str | Path,
    split: str,
    out: str | Path,
    config: FeatureConfig | None = None,
    shard_size: int = 128,
    dataset_name: str | None = None,
    max_agents: int = MAX_AGENTS,
    max_lanes: int = MAX_LANES,
    check_first: int | None = None,
) -> CompleteCache | None:
    """The complete, up-to-date cache of the whole split, if there is one; builds nothing.

    That is the folder ``preprocess(adapter, root, split, out, config=config, limit=None,
    ...)`` fills (`cache_folder`: same adapter, feature config, feature code, file list,
    sharding and size limits) with its ``index.json`` (the run finished) and every shard
    holding its files with the stamps they have now (`check_shard`, as `preprocess` decides
    what to resume). `check_first`: check only the shards of the first `check_first` files
    (the ones a caller will read; None: every shard). None when there is no such cache, one
    of those shards is stale or the cache is being written (another process holds its lock).
    """
    files = [str(p) for p in adapter.scenario_files(Path(root), split)]
    if not files:
        return None
    config = config or FeatureConfig.for_dataset(adapter.data_format(Path(root), split))
    cache_dir = cache_folder(adapter, split, out, files, config, shard_size, dataset_name,
                             max_agents, max_lanes)
    if not (cache_dir / "index.json").is_file():
        return None  # (checked before taking the lock: a lock would create the folder)
    try:
        # not while a preprocess run writes it (that one removed index.json when it began)
        with hold_cache(cache_dir, wait=False):
            return _verified_cache(adapter, cache_dir, files, shard_size, check_first)
    except LockedError:
        return None
    except OSError:  # no lock file to take (a cache we may only read): check it unlocked
        return _verified_cache(adapter, cache_dir, files, shard_size, check_first)


def _verified_cache(adapter: DatasetAdapter, cache_dir: Path, files: list[str], shard_size: int,
                    check_first: int | None) -> CompleteCache | None:
    """`cache_dir` as a `CompleteCache` of `files` if its ``index.json`` lists their shards and
    the shards of the first `check_first` files (None: all) are up to date (`check_shard`)."""
    chunks = [files[i : i + shard_size] for i in range(0, len(files), shard_size)]
    n_check = len(chunks) if check_first is None else min(-(-check_first // shard_size),
                                                           len(chunks))
    try:
        index = json.loads((cache_dir / "index.json").read_text())
        listed = index["shards"]
        if int(index["total"]) != len(files) or len(listed) != len(chunks):
            return None
        shards: dict[int, dict[str, Any]] = {}
        for i in range(n_check):
            path = shard_path(cache_dir, i)
            meta, stale = check_shard(adapter, path, chunks[i])
            if (meta is None or stale or listed[i]["scenes"] != len(meta["scenes"])
                    or listed[i]["file"] != str(path.relative_to(cache_dir))):
                return None
            shards[i] = meta
    except (OSError, ValueError, KeyError, TypeError):
        return None  # an unreadable index.json: not a cache to use
    return CompleteCache(cache_dir, files, shard_size, index, shards)


def _process_shard(
    adapter: DatasetAdapter, files: list[str], split: str, config: FeatureConfig, out: str,
    max_agents: int = MAX_AGENTS, max_lanes: int = MAX_LANES,
) -> tuple[int, list[dict[str, str]]]:
    """Worker: featurise `files` and write the shard at `out`; return (ok count, failures)."""
    scenes: list[tuple[dict[str, Any], dict]] = []
    failures: list[dict[str, str]] = []
    # stamped before reading: a file changed while it is read is rebuilt on the next run
    stamps = [file_stamp(adapter.input_files(Path(file))) for file in files]
    for file in files:
        try:
            feats = build_primitives(adapter.load(Path(file), split), config)
            too_large = size_limit_reason(len(feats.arrays["agents/ctrs"]),
                                          len(feats.arrays["lanes/ctrs"]), max_agents, max_lanes)
            if too_large:
                raise SceneError(file, too_large)
        except SceneError as exc:
            failures.append({"source": exc.source, "reason": exc.reason})
            continue
        except (DatasetConfigError, OSError, MemoryError):
            raise  # the set-up, not the scene, is broken: stop, write nothing, retry on resume
        except Exception as exc:  # one bad scenario must never kill a run of thousands
            failures.append({"source": file, "reason": f"unexpected {type(exc).__name__}: {exc}"})
            continue
        scenes.append((feats.meta, feats.arrays))
    write_shard(Path(out), files, scenes, failures, stamps)
    return len(scenes), failures


def preprocess(
    adapter: DatasetAdapter,
    root: str | Path,
    split: str,
    out: str | Path,
    config: FeatureConfig | None = None,
    workers: int = 1,
    shard_size: int = 128,
    limit: int | None = None,
    progress: bool = True,
    dataset_name: str | None = None,
    max_agents: int = MAX_AGENTS,
    max_lanes: int = MAX_LANES,
) -> PreprocessReport:
    """Featurise every scenario of `split` under `root` into a cache below `out`.

    Args:
        adapter: the dataset adapter (from ``DATASETS.get(name).build(...)``).
        root, split: where the scenario files are (``adapter.scenario_files(root, split)``).
        out: parent folder; the cache is ``out/<dataset>-<split>-<version>``.
        config: feature layout (default: the adapter's preset).
        workers: worker processes (1 runs in this process).
        shard_size: scenario files per shard.
        limit: only the first `limit` files (smoke runs).
        max_agents, max_lanes: a scene with more agents / lane segments is skipped with its
            reason (`MAX_AGENTS`, `MAX_LANES`; other limits get a cache of their own).
    """
    t0 = time.perf_counter()
    for flag, value in (("--shard-size", shard_size), ("--workers", workers), ("--limit", limit),
                        ("--max-agents", max_agents), ("--max-lanes", max_lanes)):
        check_count(flag, value)
    name = dataset_name or adapter.name
    files = [str(p) for p in adapter.scenario_files(Path(root), split)]
    config = config or FeatureConfig.for_dataset(adapter.data_format(Path(root), split))
    if limit is not None:
        files = files[:limit]
    cache_dir = cache_folder(adapter, split, out, files, config, shard_size, name, max_agents,
                             max_lanes)
    # one writer per cache folder: a second process (another eval, a torchrun rank's twin)
    # waits here, then finds the shards written and resumes them
    with hold_cache(cache_dir):
        (cache_dir / "shards").mkdir(parents=True, exist_ok=True)
        (cache_dir / "index.json").unlink(missing_ok=True)  # complete again only when we finish
        remove_stale_temp_files(cache_dir / "shards")
        remove_stale_temp_files(cache_dir)
        atomic_write_text(cache_dir / "config.json", json.dumps({
            "dataset": name, "adapter": adapter.fingerprint(), "root": str(root), "split": split,
            "feature_config": config.to_dict(), "code_version": code_version(),
            "trajbench_version": trajbench.__version__, "num_files": len(files),
            "shard_size": shard_size,
        }, indent=2))

        chunks = [files[i : i + shard_size] for i in range(0, len(files), shard_size)]
        todo, resumed, changed = [], 0, []
        for i, chunk in enumerate(chunks):
            meta, stale = check_shard(adapter, shard_path(cache_dir, i), chunk)
            if meta is not None and not stale:
                resumed += 1
                continue
            changed += stale
            todo.append(i)

        pending = set(todo)
        already = sum(len(c) for i, c in enumerate(chunks) if i not in pending)
        bar = tqdm(total=len(files), initial=already, desc=f"preprocess {name}/{split}",
                   unit="scene", disable=not progress)
        if workers <= 1 or len(todo) <= 1:
            for i in todo:
                _, fails = _process_shard(adapter, chunks[i], split, config,
                                          str(shard_path(cache_dir, i)), max_agents, max_lanes)
                bar.update(len(chunks[i]))
                bar.set_postfix(failed=len(fails))
        else:
            ctx = multiprocessing.get_context("fork" if os.name == "posix" else "spawn")
            # forked workers inherit this process's objects: frozen, the workers' garbage
            # collections skip them (and do not copy their pages on write)
            gc.freeze()
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                       initializer=die_with_parent, initargs=(os.getpid(),))
            try:
                futures = {pool.submit(_process_shard, adapter, chunks[i], split, config,
                                       str(shard_path(cache_dir, i)), max_agents,
                                       max_lanes): i for i in todo}
                for fut in as_completed(futures):
                    fut.result()
                    bar.update(len(chunks[futures[fut]]))
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                bar.close()
                raise
            finally:
                gc.unfreeze()
            pool.shutdown()
        bar.close()
        return _finish(cache_dir, chunks, resumed, len(todo), time.perf_counter() - t0, changed)


def _finish(cache_dir: Path, chunks: list[list[str]], resumed: int, written: int,
            seconds: float, changed: list[str]) -> PreprocessReport:
    """Read back every shard's metadata, write ``index.json`` and build the report."""
    shards, failures, ok = [], [], 0
    for i, chunk in enumerate(chunks):
        path = shard_path(cache_dir, i)
        meta = read_shard_metadata(path)
        if meta is None or meta["files"] != chunk:
            raise RuntimeError(f"{path}: shard missing after preprocessing")
        shards.append({"file": str(path.relative_to(cache_dir)), "scenes": len(meta["scenes"]),
                       "failed": len(meta["failures"])})
        failures.extend(meta["failures"])
        ok += len(meta["scenes"])
    total = sum(len(c) for c in chunks)
    atomic_write_text(cache_dir / "index.json", json.dumps({
        "scenes": ok, "failed": len(failures), "total": total, "shards": shards,
        "failures": failures,
    }, indent=1))
    return PreprocessReport(cache_dir, total, ok, len(failures), resumed, written, seconds,
                            failures, changed)
