"""Data for training: adapters, cached splits, per-epoch batch orders and loaders.

Batch orders are computed here, not by a `DataLoader` sampler, so that they are a pure function
of ``(seed, epoch)`` and shard the same way for any number of ranks: each epoch's global order
is ``randperm(n)`` from a generator seeded by ``(seed, epoch)``, cut into global batches
(``drop_last``, except that a split smaller than one batch gives one smaller batch), and rank
``r`` of ``W`` takes the ``r``-th contiguous slice of every global batch.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torch.utils.data import DataLoader

from trajbench.adapter import DatasetAdapter
from trajbench.config_fields import check_count
from trajbench.data.batch import SceneDataset, collate_scenes, worker_init_fn
from trajbench.data.preprocess import PreprocessReport, find_complete_cache, preprocess
from trajbench.features.config import FeatureConfig
from trajbench.io import stable_digest


def split_files(adapter, root: str | Path, split: str, limit: int | None) -> list[Path]:
    files = list(adapter.scenario_files(Path(root), split))
    return files[:limit] if limit is not None else files


def data_fingerprint(adapter, root: str | Path, split: str, limit: int | None) -> str:
    """Hash of the split's scenario files as ``(path relative to root, size)``: the same data in
    another folder gets the same fingerprint; renamed, added or resized files change it."""
    root = Path(root)
    files = split_files(adapter, root, split, limit)
    if not files:
        raise ValueError(f"no scenario files for split {split!r} under {root}")
    rows = []
    for f in files:
        f = Path(f)
        rel = f.relative_to(root).as_posix() if f.is_relative_to(root) else f.name
        rows.append([rel, f.stat().st_size])
    return stable_digest(rows)


@dataclass(frozen=True)
class PreparedSplit:
    """A split preprocessed into the feature cache: its folder, layout and preprocess report.

    `indices`: the scenes of `cache_dir` that make up the split (cache indices, in file order)
    when only part of the cache does (``--limit N`` served by the full split's cache:
    `prepare_split` with ``reuse_full_cache``); None: every scene of the cache. Read the split
    with `dataset` (or ``SceneDataset(cache_dir, indices=indices)``), never with
    ``SceneDataset(cache_dir)`` alone.
    """

    cache_dir: Path
    layout: str
    report: PreprocessReport
    indices: list[int] | None = None

    def dataset(self, **kwargs: Any) -> SceneDataset:
        """The split's `SceneDataset` (`kwargs`: its augmentation settings)."""
        return SceneDataset(self.cache_dir, indices=self.indices, **kwargs)


def prepare_split(adapter: DatasetAdapter, dataset: str, root: str | Path, split: str,
                  cache_root: str | Path, *, config: FeatureConfig | None = None,
                  limit: int | None = None, layout: str | None = None,
                  progress: bool = True, reuse_full_cache: bool = False) -> PreparedSplit:
    """Preprocess (resumably, shared by version hash) one split into ``cache_root``.

    `config`: the feature config (default: the data layout's preset); `layout`: the layout the
    predictor needs (a mismatch with the data's is refused). Raises ValueError when no scenario
    of the split could be preprocessed; skipped scenarios are printed and kept in the report.

    `reuse_full_cache` (with a `limit`): when ``cache_root`` holds a complete cache of the
    whole split (same adapter, feature config and code) whose shards of the first `limit`
    files are up to date (`trajbench.data.preprocess.find_complete_cache`), nothing is built:
    the result is that cache with `PreparedSplit.indices` naming the scenes of the first
    `limit` scenario files (``adapter.scenario_files(...)[:limit]``, the scenes a ``--limit``
    cache would hold, in the same order), and one line says so. Otherwise, and without the
    flag, the first `limit` files get a cache of their own, as before. Opt-in because the
    caller must read the split through `PreparedSplit.indices` (`PreparedSplit.dataset`).
    """
    data_layout = adapter.data_format(Path(root), split)
    if layout is not None and layout != data_layout:
        raise ValueError(f"{root}/{split} holds {data_layout} data but the predictor needs "
                         f"the {layout} layout")
    config = config or FeatureConfig.for_dataset(data_layout)
    if reuse_full_cache and check_count("--limit", limit) is not None:
        assert limit is not None
        reused = _from_full_cache(adapter, dataset, root, split, cache_root, config, limit,
                                  data_layout)
        if reused is not None:
            return reused
    report = preprocess(adapter, root, split, cache_root, config=config, limit=limit,
                        progress=progress, dataset_name=dataset)
    return _checked(PreparedSplit(Path(report.cache_dir), data_layout, report), split, root)


def _from_full_cache(adapter: DatasetAdapter, dataset: str, root: str | Path, split: str,
                     cache_root: str | Path, config: FeatureConfig, limit: int,
                     data_layout: str) -> PreparedSplit | None:
    """The first `limit` files' scenes of the split's complete cache (`prepare_split`), or None
    when there is none up to date for them."""
    t0 = time.perf_counter()
    full = find_complete_cache(adapter, root, split, cache_root, config=config,
                               dataset_name=dataset, check_first=limit)
    subset = full.first(limit) if full is not None else None
    if full is None or subset is None:
        return None
    whole = subset.total == subset.cache_total
    skipped = f" ({len(subset.indices)} cached, {len(subset.failures)} skipped by " \
              "preprocessing)" if subset.failures else ""
    print(f"using the first {subset.total} of {subset.cache_total} scenarios of the full cache "
          f"{subset.cache_dir}{skipped}")
    shards = -(-subset.total // full.shard_size)  # the shards read (resumed)
    report = PreprocessReport(subset.cache_dir, subset.total, len(subset.indices),
                              len(subset.failures), shards, 0, time.perf_counter() - t0,
                              list(subset.failures))
    return _checked(PreparedSplit(subset.cache_dir, data_layout, report,
                                  None if whole else subset.indices), split, root)


def _checked(prepared: PreparedSplit, split: str, root: str | Path) -> PreparedSplit:
    """`prepared`, after refusing a split without a single scene and printing the skipped
    (and the rebuilt) scenarios."""
    report = prepared.report
    if report.succeeded == 0:
        raise ValueError(f"split {split!r} under {root}: no scenario could be preprocessed\n"
                         + report.summary())
    if report.failed or report.changed:
        print(report.summary())
    return prepared


def derive_seed(*parts: int | str) -> int:
    """A 63-bit seed from a tuple of ints/strings (stable across processes and platforms)."""
    blob = json.dumps([str(p) for p in parts]).encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:8], "little") >> 1


def global_batch_count(n: int, batch_size: int) -> int:
    """Optimizer steps per epoch: ``n // batch_size`` (drop_last), but 1 for ``0 < n < batch``."""
    return 1 if 0 < n < batch_size else n // batch_size


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, world_size: int = 1,
                  rank: int = 0) -> list[list[int]]:
    """This rank's index lists for one epoch (module docstring). ``batch_size`` is global."""
    if batch_size % world_size:
        raise ValueError(f"batch size {batch_size} is not divisible by the world size "
                         f"{world_size}")
    gen = torch.Generator().manual_seed(derive_seed("shuffle", seed, epoch))
    order = torch.randperm(n, generator=gen).tolist()
    size = batch_size
    if n < batch_size:  # tiny data: one smaller batch instead of dropping everything
        size = n - n % world_size
        if size == 0:
            raise ValueError(f"{n} training scenes cannot be split over {world_size} ranks")
    per_rank = size // world_size
    out = []
    for b in range(global_batch_count(n, batch_size)):
        chunk = order[b * size : (b + 1) * size]
        out.append(chunk[rank * per_rank : (rank + 1) * per_rank])
    return out


def val_batches(n: int, batch_size: int, world_size: int = 1, rank: int = 0) -> list[list[int]]:
    """This rank's val indices (every ``world_size``-th scene), in batches of ``batch_size``."""
    mine = list(range(rank, n, world_size))
    return [mine[i : i + batch_size] for i in range(0, len(mine), batch_size)]


class EpochBatches:
    """A batch sampler over the epochs of a run: iterating it yields this rank's batches of the
    current epoch (`epoch_batches`) as ``(epoch, index)`` items, so that one persistent loader
    serves every epoch and its workers draw each epoch's mirror augmentation (the dataset
    reads the epoch from the item, not from its own copy). `set_epoch` before each epoch."""

    def __init__(self, n: int, batch_size: int, seed: int, world_size: int = 1,
                 rank: int = 0) -> None:
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.world_size, self.rank = world_size, rank
        self.epoch = 0
        self._batches = epoch_batches(n, batch_size, seed, 0, world_size, rank)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self._batches = epoch_batches(self.n, self.batch_size, self.seed, epoch,
                                      self.world_size, self.rank)

    def __len__(self) -> int:
        return len(self._batches)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for batch in self._batches:
            yield [(self.epoch, i) for i in batch]


def default_workers(device: torch.device | str) -> int:
    """DataLoader workers when none are asked for: ``min(8, CPUs - 1)`` on CUDA (the CPUs of
    this process's affinity, shared by the ranks of a node), 0 (the main process) on a CPU,
    where workers would compete with the model for the same cores."""
    if torch.device(device).type != "cuda":
        return 0
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    per_rank = cpus // max(int(os.environ.get("LOCAL_WORLD_SIZE", "1")), 1)
    return max(0, min(8, per_rank - 1))


def loader(dataset: SceneDataset, batches: Iterable[list[Any]], with_rpe: bool,
           num_workers: int = 0, device: torch.device | str = "cpu") -> DataLoader:
    """A `DataLoader` yielding padded `TensorDict` batches for `batches` (index lists, or an
    `EpochBatches`); its worker processes die with the parent, even when it is killed
    (`trajbench.data.batch.worker_init`). With workers they persist across iterations (one
    spawn per run, not per epoch) and prefetch 4 batches each on CUDA; on CUDA batches come in
    pinned memory, so that ``batch.to(device, non_blocking=True)`` overlaps the copy."""
    cuda = torch.device(device).type == "cuda"
    extra: dict[str, Any] = {}
    if num_workers > 0:
        extra = {"persistent_workers": True, "prefetch_factor": 4 if cuda else 2}
    return DataLoader(dataset, batch_sampler=batches, num_workers=num_workers,
                      collate_fn=functools.partial(collate_scenes, with_rpe=with_rpe),
                      worker_init_fn=worker_init_fn(), pin_memory=cuda and
                      torch.cuda.is_available(), **extra)


def to_device(batch: TensorDict, device: torch.device) -> TensorDict:
    """`batch` on `device` (itself on a CPU; a non-blocking copy from pinned memory on CUDA)."""
    return batch if device.type == "cpu" else batch.to(device, non_blocking=True)
