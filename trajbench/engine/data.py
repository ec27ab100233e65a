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
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.features.config import FeatureConfig
from trajbench.registry import DATASETS


def build_adapter(name: str, options: dict[str, Any]):
    """The dataset adapter ``name`` with adapter `options` (as ``trajbench preprocess``)."""
    entry = DATASETS.get(name)
    try:
        return entry.build(**options) if entry.config is not None else entry.factory(**options)
    except TypeError as exc:
        raise ValueError(f"dataset {name!r}: bad --option ({exc})") from None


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
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()[:16]


def prepare_split(adapter, dataset: str, root: str | Path, split: str, cache_root: Path,
                  config: FeatureConfig, limit: int | None, progress: bool) -> Path:
    """Preprocess (resumably) one split into ``cache_root``; returns the cache folder."""
    from trajbench.data.preprocess import preprocess

    report = preprocess(adapter, root, split, cache_root, config=config, limit=limit,
                        progress=progress, dataset_name=dataset)
    if report.succeeded == 0:
        raise ValueError(f"split {split!r} under {root}: no scenario could be preprocessed\n"
                         + report.summary())
    return Path(report.cache_dir)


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


def loader(dataset: SceneDataset, batches: list[list[int]], with_rpe: bool,
           num_workers: int = 0) -> DataLoader:
    """A `DataLoader` yielding padded `TensorDict` batches for fixed index lists."""
    return DataLoader(dataset, batch_sampler=batches, num_workers=num_workers,
                      collate_fn=functools.partial(collate_scenes, with_rpe=with_rpe))
