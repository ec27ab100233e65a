"""Cached scenes → padded, masked batches (TensorDict) ready for any predictor.

`SceneDataset` reads a `FeatureCache` and optionally mirrors scenes (section 1.3, with the
``fixed`` or ``reference`` behaviour of `trajbench.features.augment`). `collate_scenes` pads
variable scene sizes into dense tensors with one scatter per key (no per-sample Python loops
over agents or lanes) and computes the RPE on the padded tokens.

Batch layout (``B`` scenes, ``A``/``L`` the largest agent / lane-segment counts, ``E`` the largest
edge count of each lane-graph relation):

* ``agents/<key>``: ``[B, A, ...]`` for every ``agents/*`` feature; ``agents/mask`` ``[B, A]``.
* ``lanes/<key>``: ``[B, L, ...]`` for every ``lanes/*`` feature; ``lanes/mask`` ``[B, L]``.
* ``lane_graph/<rel>``: ``[B, E, 2]`` node-index pairs (per scene, node = segment * 10 + k) and
  ``lane_graph/<rel>_mask`` ``[B, E]``.
* ``scene/origin`` ``[B, 2]``, ``scene/rot`` ``[B, 2, 2]`` (float64), ``scene/mirrored`` ``[B]``.
* ``rpe`` ``[B, 5, A + L, A + L]`` over tokens [agents 0..A-1, lanes 0..L-1], when
  ``with_rpe``. Padded tokens have zero centre and heading, so their rows and columns hold
  meaningless values (not zeros): mask them with ``agents/mask`` and ``lanes/mask``.
* non-tensor ``meta``: the list of the scenes' metadata dicts.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torch.utils.data import DataLoader, Dataset

from trajbench.data.cache import FeatureCache
from trajbench.data.preprocess import die_with_parent
from trajbench.features.augment import MirrorMode, mirror
from trajbench.features.builder import assemble
from trajbench.features.rpe import relative_pose_encoding

Sample = tuple[dict[str, Any], dict[str, np.ndarray]]


class SceneDataset(Dataset):
    """Scenes of a feature cache as ``(meta, arrays)`` samples of assembled reference tensors.

    Args:
        cache: a `FeatureCache` or its directory (``str`` or ``Path``).
        mirror_mode: None (no augmentation), "fixed" or "reference".
        mirror_prob: probability that a sample is mirrored (the reference's 0.3).
        seed: augmentation seed; the draw for (seed, epoch, index) is deterministic.
        indices: serve only these scenes of the cache (cache indices, in this order; e.g. the
            first N scenes of a full cache, `trajbench.engine.data.PreparedSplit.indices`);
            None: every scene. ``len`` and item ``i`` follow the subset, and the augmentation
            draw is keyed on ``i``, the position in the subset, so that a subset serves exactly
            what a cache of those scenes alone would.

    Call `set_epoch` before iterating each epoch, or index with ``(epoch, index)``; worker
    processes copy the dataset when an iterator starts, so `make_loader` (plain indices) refuses
    ``persistent_workers`` with augmentation (the workers would keep the first epoch's draws
    forever); the training loop's persistent loader passes the epoch in every item.
    """

    def __init__(self, cache: FeatureCache | str | Path, mirror_mode: MirrorMode | None = None,
                 mirror_prob: float = 0.3, seed: int = 0,
                 indices: Sequence[int] | None = None) -> None:
        self.cache = cache if isinstance(cache, FeatureCache) else FeatureCache(cache)
        self.indices: list[int] | None = None
        if indices is not None:
            self.indices = [int(i) for i in indices]
            n = len(self.cache)
            bad = [i for i in self.indices if not 0 <= i < n]
            if bad:
                raise IndexError(f"scene {bad[0]} out of range for a cache of {n} scenes "
                                 f"({self.cache.path})")
        self.config = self.cache.feature_config
        self.layout = self.config.layout
        self.mirror_mode = mirror_mode
        self.mirror_prob = mirror_prob
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.cache) if self.indices is None else len(self.indices)

    def cache_index(self, index: int) -> int:
        """The cache's index of scene `index` of this dataset (itself without `indices`)."""
        if self.indices is None:
            return index
        if not 0 <= index < len(self.indices):
            raise IndexError(f"scene {index} out of range for a subset of {len(self.indices)} "
                             "scenes")
        return self.indices[index]

    def meta(self, index: int) -> dict[str, Any]:
        """The metadata of scene `index` of this dataset, without reading its arrays."""
        return self.cache.meta(self.cache_index(index))

    def __getitem__(self, index: int | tuple[int, int]) -> Sample:
        """Scene `index`, or ``(epoch, index)``: that epoch's augmentation draw (what a
        persistent loader's workers use: `trajbench.engine.data.EpochBatches`)."""
        epoch = self.epoch
        if isinstance(index, tuple):
            epoch, index = index
        scene = self.cache_index(index)
        meta, prims = dict(self.cache.meta(scene)), self.cache.arrays(scene)
        ac = sc = prims
        mirrored = False
        if self.mirror_mode is not None:
            rng = np.random.default_rng([self.seed, epoch, index])
            mirrored = bool(rng.random() < self.mirror_prob)
            if mirrored:
                ac, sc = mirror(prims, self.layout, self.mirror_mode)
        meta["mirrored"] = mirrored
        return meta, assemble(ac, self.config, sc)


def _pad(parts: Sequence[np.ndarray], width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack ragged ``[n_i, ...]`` arrays into zero-padded ``[B, width, ...]`` plus a mask.

    One zeroed buffer (``np.zeros``: pages zeroed on first touch) and one slice copy per scene;
    the dtype is that of `np.concatenate` of the parts."""
    b = len(parts)
    out = np.zeros((b, width) + tuple(parts[0].shape[1:]), dtype=np.result_type(*parts))
    mask = np.zeros((b, width), dtype=bool)
    for i, part in enumerate(parts):
        out[i, :len(part)] = part
        mask[i, :len(part)] = True
    return torch.from_numpy(out), torch.from_numpy(mask)


def collate_scenes(samples: Sequence[Sample], with_rpe: bool = True) -> TensorDict:
    """Pad a list of samples into one `TensorDict` (layout in the module docstring)."""
    metas = [m for m, _ in samples]
    arrays = [a for _, a in samples]
    b = len(samples)
    data: dict[str, Any] = {}
    groups: dict[str, int] = {}
    for prefix in ("agents", "lanes"):
        counts = [len(a[f"{prefix}/ctrs"]) for a in arrays]
        groups[prefix] = max(max(counts), 1)
    for key in arrays[0]:
        prefix, name = key.split("/", 1)
        parts = [a[key] for a in arrays]
        if prefix in groups:
            data[key], mask = _pad(parts, groups[prefix])
            data[f"{prefix}/mask"] = mask
        elif prefix == "lane_graph":
            width = max(max(len(p) for p in parts), 1)
            data[key], data[f"{key}_mask"] = _pad([p.astype(np.int64) for p in parts], width)
        else:
            data[key] = torch.from_numpy(np.stack(parts))
    data["scene/mirrored"] = torch.tensor([bool(m.get("mirrored", False)) for m in metas])
    if with_rpe:
        ctrs = torch.cat([data["agents/ctrs"], data["lanes/ctrs"]], dim=1)
        vecs = torch.cat([data["agents/vecs"], data["lanes/vecs"]], dim=1)
        data["rpe"] = relative_pose_encoding(ctrs, vecs)
    nested: dict[str, Any] = {}
    for key, value in data.items():
        node = nested
        *parents, leaf = key.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    td = TensorDict(nested, batch_size=[b])
    td.set_non_tensor("meta", metas)
    return td


def worker_init(worker_id: int, then: Callable[[int], None] | None = None) -> None:
    """DataLoader ``worker_init_fn``: the worker dies with its parent process
    (`trajbench.data.preprocess.die_with_parent`), then `then` (a caller's own init) runs."""
    die_with_parent()
    if then is not None:
        then(worker_id)


def worker_init_fn(then: Callable[[int], None] | None = None) -> Callable[[int], None]:
    """A picklable ``worker_init_fn`` for a `DataLoader` (see `worker_init`)."""
    return functools.partial(worker_init, then=then)


def make_loader(dataset: SceneDataset, batch_size: int, shuffle: bool = False,
                num_workers: int = 0, with_rpe: bool = True, seed: int = 0,
                **kwargs: Any) -> DataLoader:
    """A `DataLoader` over `dataset` that yields padded `TensorDict` batches. Its worker
    processes (``num_workers > 0``) die with the parent (`worker_init`); a ``worker_init_fn``
    given in `kwargs` runs after that."""
    if kwargs.get("persistent_workers") and dataset.mirror_mode is not None:
        raise ValueError("persistent_workers would freeze the augmentation epoch; leave it off")
    generator = torch.Generator().manual_seed(seed)
    kwargs["worker_init_fn"] = worker_init_fn(kwargs.get("worker_init_fn"))
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, num_workers=num_workers,
                      collate_fn=functools.partial(collate_scenes, with_rpe=with_rpe),
                      generator=generator, **kwargs)
