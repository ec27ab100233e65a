"""Sharded, versioned, resumable feature cache (safetensors shards; no pickle anywhere).

Layout of one cache::

    OUT/<dataset>-<split>-<version>-<inputs>/
        config.json                 what produced it (adapter, root, split, feature config, code)
        shards/shard-00000.safetensors
        index.json                  written last: shards, scene count, failures

``version`` hashes the adapter's fingerprint (its source and, for AV2, the av2 version), the
feature config and the source code of the modules that shape the features, so a change to any
of them starts a new cache rather than mixing old and new scenes; ``inputs`` hashes the list of
scenario files and the shard size.

A shard holds up to ``shard_size`` consecutive scenario files: for every feature key ``k`` the
scenes' arrays concatenated along axis 0 (``a/k``) and their lengths (``n/k``); its JSON
metadata lists the input files, the scenes' string metadata and the files that failed with the
reason. Shards are written to a temporary name and renamed, so a killed run
leaves only complete shards, and a re-run skips every shard whose input files match. A shard's
bytes depend only on its content (`save_safetensors`: canonical header), so two runs over the
same files give byte-identical shards.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

import trajbench
from trajbench.features.config import FeatureConfig
from trajbench.io import durable_replace, stable_digest, temp_path

FORMAT = "trajbench-cache/1"
#: modules whose source defines the cached bytes (part of the cache version)
VERSIONED_MODULES = (
    "trajbench/scene.py",
    "trajbench/geometry.py",
    "trajbench/features/actors.py",
    "trajbench/features/frames.py",
    "trajbench/features/lanes.py",
    "trajbench/features/lane_graph.py",
    "trajbench/features/builder.py",
    "trajbench/features/config.py",
    "trajbench/data/cache.py",
)


def code_version() -> str:
    """Hash of the package version and the source of `VERSIONED_MODULES`."""
    root = Path(trajbench.__file__).parent.parent
    h = hashlib.sha256(trajbench.__version__.encode())
    for rel in VERSIONED_MODULES:
        h.update((root / rel).read_bytes())
    return h.hexdigest()[:16]


def cache_version(adapter_fingerprint: str, config: FeatureConfig) -> str:
    """Hash of what shapes the cached bytes: adapter, feature config and feature code."""
    return stable_digest([adapter_fingerprint, config.digest(), code_version()], 12)


def inputs_digest(files: list[str], shard_size: int) -> str:
    """Hash of the input file list and the sharding (a ``--limit`` run gets its own cache)."""
    return stable_digest([files, shard_size], 8)


def shard_path(cache_dir: Path, index: int) -> Path:
    return Path(cache_dir) / "shards" / f"shard-{index:05d}.safetensors"


def write_shard(
    path: Path,
    files: list[str],
    scenes: list[tuple[dict[str, Any], dict[str, np.ndarray]]],
    failures: list[dict[str, str]],
) -> None:
    """Write one shard atomically (temp file + rename). ``scenes`` are (meta, arrays) pairs."""
    tensors: dict[str, np.ndarray] = {}
    if scenes:
        for key in scenes[0][1]:
            parts = [np.asarray(arrays[key]) for _, arrays in scenes]
            if parts[0].ndim == 0 or key.startswith("scene/"):
                parts = [p[None] for p in parts]
            tensors[f"a/{key}"] = np.ascontiguousarray(np.concatenate(parts, axis=0))
            tensors[f"n/{key}"] = np.array([len(p) for p in parts], dtype=np.int64)
    metadata = {
        "format": FORMAT,
        "files": json.dumps(files),
        "scenes": json.dumps([meta for meta, _ in scenes]),
        "failures": json.dumps(failures),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    save_safetensors(tensors, tmp, metadata)
    durable_replace(tmp, path)


_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64,
           "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_}
_DTYPE_CODES = {np.dtype(t): code for code, t in _DTYPES.items()}


def save_safetensors(tensors: dict[str, np.ndarray], path: Path,
                     metadata: dict[str, str]) -> None:
    """Write a safetensors file whose bytes depend only on the arguments.

    The safetensors library writes its ``__metadata__`` table in hash-map order, which changes
    from process to process; here the header is canonical JSON: ``__metadata__`` first with
    sorted keys, then the tensors ordered by (item size descending, name), so that each tensor
    stays aligned as in the library's files; no whitespace, padded with spaces to 8 bytes. The
    data are little-endian and C-contiguous. Any safetensors reader (and `ShardReader`) reads it.
    """
    arrays = {}
    for name, value in tensors.items():
        arr = np.asarray(value)
        dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        if dtype not in _DTYPE_CODES:
            raise TypeError(f"{name}: dtype {arr.dtype} cannot be stored in a shard")
        arrays[name] = np.ascontiguousarray(arr, dtype=dtype)
    order = sorted(arrays, key=lambda k: (-arrays[k].dtype.itemsize, k))
    header: dict[str, Any] = {"__metadata__": {k: str(metadata[k]) for k in sorted(metadata)}}
    offset = 0
    for name in order:
        arr = arrays[name]
        header[name] = {"dtype": _DTYPE_CODES[arr.dtype], "shape": list(arr.shape),
                        "data_offsets": [offset, offset + arr.nbytes]}
        offset += arr.nbytes
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)
    with open(path, "wb") as f:
        f.write(len(blob).to_bytes(8, "little"))
        f.write(blob)
        for name in order:
            f.write(arrays[name].tobytes())


def _read_header(path: Path) -> dict[str, Any]:
    """The JSON header of a safetensors file (tensor table plus ``__metadata__``)."""
    with open(path, "rb") as f:
        size = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(size))
    header["__data_start__"] = 8 + size
    return header


def read_shard_metadata(path: Path) -> dict[str, Any] | None:
    """Decoded JSON metadata of a shard, or None if it is missing, partial or unreadable."""
    try:
        raw = _read_header(path).get("__metadata__") or {}
    except (OSError, ValueError):
        return None
    if raw.get("format") != FORMAT:
        return None
    return {k: json.loads(v) for k, v in raw.items() if k != "format"}


class ShardReader:
    """Random access to the scenes of one shard: one memory map, zero-copy views per tensor.

    Reads the safetensors layout directly (8-byte header size, JSON header, raw little-endian
    data), so opening costs one header parse and each scene costs only slicing.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        header = _read_header(self.path)
        meta = header.pop("__metadata__", {}) or {}
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: not a {FORMAT} shard")
        self.metas: list[dict[str, Any]] = json.loads(meta["scenes"])
        start = header.pop("__data_start__")
        mm = np.memmap(self.path, dtype=np.uint8, mode="r")
        self._tensors: dict[str, np.ndarray] = {}
        for name, info in header.items():
            lo, hi = info["data_offsets"]
            raw = mm[start + lo : start + hi]
            self._tensors[name] = raw.view(_DTYPES[info["dtype"]]).reshape(info["shape"])
        self.offsets = {
            name[2:]: np.concatenate([[0], np.cumsum(t)])
            for name, t in self._tensors.items() if name.startswith("n/")
        }

    def __len__(self) -> int:
        return len(self.metas)

    def read(self, i: int) -> dict[str, np.ndarray]:
        """Writable copies of scene `i`'s arrays (``scene/*`` lose their length-1 axis)."""
        out = {}
        for key, off in self.offsets.items():
            arr = self._tensors[f"a/{key}"][int(off[i]) : int(off[i + 1])]
            out[key] = np.array(arr[0] if key.startswith("scene/") else arr)
        return out


class FeatureCache:
    """A complete cache directory (``index.json`` present): scene count and per-scene access."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        index_file = self.path / "index.json"
        if not index_file.is_file():
            raise FileNotFoundError(
                f"{self.path}: no index.json; the preprocess run did not finish "
                "(re-run `trajbench preprocess` with the same arguments to resume)")
        self.index = json.loads(index_file.read_text())
        self.config = json.loads((self.path / "config.json").read_text())
        self.feature_config = FeatureConfig(**self.config["feature_config"])
        if self.config.get("code_version") != code_version():
            warnings.warn(f"{self.path}: built by other feature code "
                          f"({self.config.get('code_version')} != {code_version()}); re-run "
                          "`trajbench preprocess` to rebuild it", stacklevel=2)
        self._shards = [s for s in self.index["shards"] if s["scenes"] > 0]
        counts = np.array([s["scenes"] for s in self._shards], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(counts)])
        self._readers: dict[int, ShardReader] = {}

    def __len__(self) -> int:
        return int(self._starts[-1])

    def _reader(self, shard: int) -> ShardReader:
        if shard not in self._readers:
            info = self._shards[shard]
            reader = ShardReader(self.path / info["file"])
            if len(reader) != info["scenes"]:
                raise ValueError(f"{reader.path}: holds {len(reader)} scenes, index.json says "
                                 f"{info['scenes']}; the cache is stale (re-run preprocess)")
            self._readers[shard] = reader
        return self._readers[shard]

    def locate(self, i: int) -> tuple[int, int]:
        if not 0 <= i < len(self):
            raise IndexError(f"scene {i} out of range for a cache of {len(self)} scenes")
        shard = int(np.searchsorted(self._starts, i, side="right") - 1)
        return shard, int(i - self._starts[shard])

    def meta(self, i: int) -> dict[str, Any]:
        shard, j = self.locate(i)
        return self._reader(shard).metas[j]

    def arrays(self, i: int) -> dict[str, np.ndarray]:
        shard, j = self.locate(i)
        return self._reader(shard).read(j)

    @property
    def failures(self) -> list[dict[str, str]]:
        return self.index["failures"]
