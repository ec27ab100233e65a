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

A shard (format ``trajbench-cache/2``) holds up to ``shard_size`` consecutive scenario files as a
plain safetensors file with three uint8/int64 tensors:

* ``scenes/blob`` uint8: one zstd frame per scene, concatenated; scene ``i`` is
  ``blob[offsets[i]:offsets[i + 1]]``;
* ``scenes/offsets`` int64 ``[n + 1]``;
* ``scenes/meta`` uint8: the scenes' metadata dicts (a JSON list, zstd-compressed), decoded once
  when a `ShardReader` opens;

and in the safetensors ``__metadata__`` table: ``format``, ``codec`` (``zstd-3``), ``files``
(the input files, for resuming), ``failures`` (the files that failed, with the reason) and
``schemas``: for every key, in the order of the scene's dict (the order `build_primitives`
made), its dtype, its number of dimensions and its transform. All scenes of a shard normally
share one schema; a scene whose keys, dtypes or ranks differ gets its own entry (``schemas`` is a
list and each frame names its entry).

One scene's frame decompresses to: int64 ``[schema index, every key's shape...]``, then every
key's transformed bytes in schema order. The transform depends only on the dtype and rank:

* float arrays of rank >= 2: an integer delta along axis 1 (on the unsigned-integer view of the
  same width: ``u[:, j] - u[:, j - 1]`` with wrap-around; tracks and polylines vary slowly along
  that axis), then a byte shuffle (the bytes regrouped by byte position,
  ``u.view(uint8).reshape(-1, itemsize).T``: the sign/exponent bytes of all values end up
  together);
* other float arrays: the byte shuffle alone;
* integers of 2 bytes or more: the same integer delta along axis 0 (sorted edge lists, segment
  indices), then the byte shuffle;
* 1-byte integers and bools (categories, flags, masks): stored as they are.

Reading does only exact operations: decompress, unshuffle, the inverse delta (a wrap-around
cumulative sum on the same unsigned view) and reshape; no float arithmetic, so every scene reads
back bit for bit (NaN payloads and -0.0 included) on every machine. Each frame carries zstd's
content checksum: a corrupt frame raises rather than reading back wrong (the header, i.e. the
schemas and the offsets, carries no checksum of its own). A shard of another
format (``trajbench-cache/1``, before the codec) is refused with one line that names the file
and says to re-run ``trajbench preprocess``.

Why zstd (level 3): on the 19 real AV2 val scenes (AMD EPYC) the arrays take ~70 KB per scene
raw; with these transforms zstd-3 stores ~38.5 KB per scene, encoding a scene in ~0.3 ms and
decompressing it in well under 0.1 ms (a whole `ShardReader.read` with the inverse transforms:
~0.3 ms, against ~2 ms for a dataset item's assembly); zlib-6 stores ~1 KB less but encodes 4x
and decodes 5x slower. A whole shard costs ~39 KB per real AV2 scene (header and compressed
metadata included; ``trajbench-cache/1`` took ~72 KiB); `stored_bytes_per_key` breaks it down.

Shards are written to a temporary name and renamed, so a killed run leaves only complete
shards, and a re-run skips every shard whose input files match. A shard's bytes depend only on
its content (`save_safetensors`: canonical header; zstd is deterministic for a given zstd
library version), so two runs over the same files give byte-identical shards.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import threading
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import zstandard

import trajbench
from trajbench.features.config import FeatureConfig
from trajbench.io import replace_from_temp, stable_digest

FORMAT = "trajbench-cache/2"
#: zstd compression level of the scene frames and the metadata
ZSTD_LEVEL = 3
CODEC = f"zstd-{ZSTD_LEVEL}"
#: shard readers a `FeatureCache` keeps open (least recently used closed first): bounds the
#: memory maps and metadata held while a split of any size is read, and is wide enough that a
#: shuffled epoch over 4,096 scenes (32 shards of 128) never reopens a shard
OPEN_SHARDS = 32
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


def inputs_digest(files: list[str], shard_size: int, limits: list[int] | None = None) -> str:
    """Hash of the input file list and the sharding (a ``--limit`` run gets its own cache) and
    of non-default scene-size `limits` (None: the defaults, the digest of before limits). The
    files' contents are keyed per shard instead (`file_stamp`), so that a changed file rebuilds
    its shard only."""
    return stable_digest([files, shard_size] if limits is None else [files, shard_size, limits],
                         8)


def file_stamp(paths: list[Path]) -> str:
    """``size:mtime_ns`` of each of `paths` (``missing`` for an absent one), joined by ``|``:
    what a shard records of each scenario's input files; any change of a file's size or
    modification time (an edit, a copy over it) changes the stamp."""
    parts = []
    for path in paths:
        try:
            st = Path(path).stat()
        except OSError:
            parts.append("missing")
            continue
        parts.append(f"{st.st_size}:{st.st_mtime_ns}")
    return "|".join(parts)


def shard_path(cache_dir: Path, index: int) -> Path:
    return Path(cache_dir) / "shards" / f"shard-{index:05d}.safetensors"


def write_shard(
    path: Path,
    files: list[str],
    scenes: list[tuple[dict[str, Any], dict[str, np.ndarray]]],
    failures: list[dict[str, str]],
    stamps: list[str] | None = None,
) -> None:
    """Write one shard atomically (temp file + rename). ``scenes`` are (meta, arrays) pairs;
    ``stamps`` the `file_stamp` of each of ``files`` as they were read."""
    schemas: list[list[list[Any]]] = []
    cctx = _compressor()
    frames = [_encode_scene(arrays, schemas, cctx) for _, arrays in scenes]
    offsets = np.zeros(len(frames) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(f) for f in frames])
    metas = json.dumps([meta for meta, _ in scenes]).encode()
    tensors: dict[str, np.ndarray] = {
        "scenes/blob": np.frombuffer(b"".join(frames), dtype=np.uint8),
        "scenes/offsets": offsets,
        "scenes/meta": np.frombuffer(cctx.compress(metas), dtype=np.uint8),
    }
    metadata = {
        "format": FORMAT,
        "codec": CODEC,
        "files": json.dumps(files),
        "failures": json.dumps(failures),
        "schemas": json.dumps(schemas, separators=(",", ":")),
    }
    if stamps is not None:
        metadata["stamps"] = json.dumps(stamps)
    path.parent.mkdir(parents=True, exist_ok=True)
    replace_from_temp(path, lambda tmp: save_safetensors(tensors, tmp, metadata))


_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64,
           "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_}
_DTYPE_CODES = {np.dtype(t): code for code, t in _DTYPES.items()}


#: the unsigned-integer view of each item size (deltas and shuffles work on it)
_UINTS: dict[int, np.dtype] = {n: np.dtype(f"<u{n}") for n in (1, 2, 4, 8)}
#: transform name -> (axis of the integer delta or None, byte shuffle)
_TRANSFORMS: dict[str, tuple[int | None, bool]] = {
    "raw": (None, False),
    "shuffle": (None, True),
    "delta0+shuffle": (0, True),
    "delta1+shuffle": (1, True),
}
_local = threading.local()


def _transform_for(dtype: np.dtype, ndim: int) -> str:
    """The transform of an array of `dtype` and rank `ndim` (module docstring)."""
    if dtype.itemsize == 1:
        return "raw"
    if dtype.kind == "f":
        return "delta1+shuffle" if ndim >= 2 else "shuffle"
    return "delta0+shuffle" if ndim >= 1 else "shuffle"


def _compressor() -> zstandard.ZstdCompressor:
    """A new compressor (one per shard written: compressors are not thread-safe)."""
    return zstandard.ZstdCompressor(level=ZSTD_LEVEL, write_checksum=True,
                                    write_content_size=True)


def _decompress(data: Any) -> bytes:
    """Decompress one zstd frame with this thread's decompressor."""
    dctx = getattr(_local, "dctx", None)
    if dctx is None:
        dctx = _local.dctx = zstandard.ZstdDecompressor()
    return dctx.decompress(data)


def _forward(arr: np.ndarray, transform: str) -> bytes:
    """The stored bytes of the C-contiguous little-endian `arr` under `transform` (exact)."""
    axis, shuffle = _TRANSFORMS[transform]
    if not shuffle:
        return arr.tobytes()
    u = arr.reshape(-1).view(_UINTS[arr.itemsize]).reshape(arr.shape)
    if axis is not None and arr.shape[axis] > 1:
        hi = [slice(None)] * arr.ndim
        lo = [slice(None)] * arr.ndim
        hi[axis], lo[axis] = slice(1, None), slice(None, -1)
        delta = u.copy()
        delta[tuple(hi)] -= u[tuple(lo)]  # unsigned: wraps around, exact
        u = delta
    return u.reshape(-1).view(np.uint8).reshape(-1, arr.itemsize).T.tobytes()


def _unshuffle(chunk: np.ndarray, itemsize: int) -> np.ndarray:
    """``[n, itemsize]`` uint8 from the byte planes ``chunk`` (``[itemsize, n]`` flattened)."""
    planes = chunk.reshape(itemsize, -1)
    if planes.shape[1] < 256:
        return planes.T.copy()
    out = np.empty((planes.shape[1], itemsize), dtype=np.uint8)
    for k in range(itemsize):  # one plane at a time: ~4x faster than the transposed copy
        out[:, k] = planes[k]
    return out


def _inverse(chunk: np.ndarray, dtype: np.dtype, shape: list[int], transform: str) -> np.ndarray:
    """The array that `_forward` turned into the uint8 `chunk` (a new, writable array)."""
    axis, shuffle = _TRANSFORMS[transform]
    if not shuffle:
        return chunk.copy().view(dtype).reshape(shape)
    u = _unshuffle(chunk, dtype.itemsize).view(_UINTS[dtype.itemsize]).reshape(shape)
    if axis is not None and shape[axis] > 1:
        np.cumsum(u, axis=axis, dtype=u.dtype, out=u)  # unsigned: wraps around, exact
    return u.view(dtype)


def _encode_scene(arrays: dict[str, np.ndarray], schemas: list[list[list[Any]]],
                  cctx: zstandard.ZstdCompressor) -> bytes:
    """One scene's zstd frame; its schema is looked up in (or appended to) `schemas`."""
    schema: list[list[Any]] = []
    shapes: list[int] = []
    chunks: list[bytes] = []
    for key, value in arrays.items():
        arr = np.asarray(value)
        dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        if dtype not in _DTYPE_CODES:
            raise TypeError(f"{key}: dtype {arr.dtype} cannot be stored in a shard")
        arr = np.asarray(arr, dtype=dtype, order="C")  # (ascontiguousarray makes 0-d 1-d)
        transform = _transform_for(arr.dtype, arr.ndim)
        schema.append([str(key), _DTYPE_CODES[arr.dtype], arr.ndim, transform])
        shapes.extend(arr.shape)
        chunks.append(_forward(arr, transform))
    if schema not in schemas:
        schemas.append(schema)
    head = np.array([schemas.index(schema), *shapes], dtype="<i8")
    return cctx.compress(head.tobytes() + b"".join(chunks))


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


def _format_error(path: Path, found: Any) -> str:
    """The one-line error for a shard of another format (`found`: its ``format`` entry)."""
    what = f"a {found} shard (an older trajbench)" if found else "not a trajbench shard"
    return (f"{path}: {what}; this trajbench reads {FORMAT} shards only: re-run "
            "`trajbench preprocess` to rebuild the cache")


def read_shard_metadata(path: Path) -> dict[str, Any] | None:
    """``{"files", "scenes", "failures", "stamps"}`` of a shard (the input files, the scenes'
    metadata dicts, the failed files with their reason, the files' `file_stamp` s or None for a
    shard written before stamps), or None if it is missing, partial, unreadable or of another
    format."""
    try:
        header = _read_header(path)
        raw = header.get("__metadata__") or {}
        if raw.get("format") != FORMAT:
            return None
        lo, hi = header["scenes/meta"]["data_offsets"]
        with open(path, "rb") as f:
            f.seek(header["__data_start__"] + lo)
            scenes = json.loads(_decompress(f.read(hi - lo)))
        stamps = json.loads(raw["stamps"]) if "stamps" in raw else None
        return {"files": json.loads(raw["files"]), "scenes": scenes,
                "failures": json.loads(raw["failures"]), "stamps": stamps}
    except (OSError, ValueError, KeyError, TypeError, zstandard.ZstdError):
        return None


class _Entry:
    """One key of a schema: name, dtype, rank, transform."""

    __slots__ = ("key", "dtype", "ndim", "transform")

    def __init__(self, key: str, code: str, ndim: int, transform: str) -> None:
        axis = _TRANSFORMS[transform][0] if transform in _TRANSFORMS else None
        if code not in _DTYPES or transform not in _TRANSFORMS or ndim < 0 or \
                (axis is not None and axis >= ndim):
            raise ValueError(f"unknown schema entry {[key, code, ndim, transform]}")
        self.key, self.ndim, self.transform = key, int(ndim), transform
        self.dtype = np.dtype(_DTYPES[code]).newbyteorder("<")


class ShardReader:
    """Random access to the scenes of one shard: one zstd frame per scene.

    Reads the safetensors layout directly (8-byte header size, JSON header, raw little-endian
    data); opening parses the header and decompresses the scenes' metadata, each `read` reads
    one scene's frame with ``os.pread`` (no memory map of the scene data: pages a map touches
    would stay resident, so reading a whole split would grow the process by the cache's size)
    and decompresses and decodes it (module docstring).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        header = _read_header(self.path)
        meta = header.pop("__metadata__", {}) or {}
        if meta.get("format") != FORMAT:
            raise ValueError(_format_error(self.path, meta.get("format")))
        start = header.pop("__data_start__")
        mm = np.memmap(self.path, dtype=np.uint8, mode="r")
        self._tensors: dict[str, np.ndarray] = {}
        for name, info in header.items():
            lo, hi = info["data_offsets"]
            raw = mm[start + lo : start + hi]
            self._tensors[name] = raw.view(_DTYPES[info["dtype"]]).reshape(info["shape"])
        try:
            self.metas: list[dict[str, Any]] = json.loads(_decompress(self._tensors["scenes/meta"]))
            self.offsets: list[int] = self._tensors["scenes/offsets"].tolist()
            self.schemas = [[_Entry(*e) for e in s] for s in json.loads(meta["schemas"])]
            blob_lo, blob_hi = header["scenes/blob"]["data_offsets"]
        except (KeyError, TypeError, ValueError, zstandard.ZstdError) as exc:
            raise ValueError(f"{self.path}: corrupt shard ({type(exc).__name__}: {exc}); "
                             "re-run `trajbench preprocess` to rebuild it") from exc
        self._blob_start, blob_size = start + blob_lo, blob_hi - blob_lo
        if len(self.offsets) != len(self.metas) + 1 or self.offsets[-1] != blob_size:
            raise ValueError(f"{self.path}: corrupt shard (scene table and data disagree); "
                             "re-run `trajbench preprocess` to rebuild it")
        self._fd: int | None = os.open(self.path, os.O_RDONLY)

    def __del__(self) -> None:
        fd = getattr(self, "_fd", None)
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)
            self._fd = None

    def _frame(self, i: int) -> bytes:
        """The stored (compressed) bytes of scene `i`."""
        lo, hi = self.offsets[i], self.offsets[i + 1]
        assert self._fd is not None  # closed only when the reader is collected
        data = os.pread(self._fd, hi - lo, self._blob_start + lo)
        if len(data) != hi - lo:
            raise ValueError(f"{self.path}: scene {i} is cut short (the file is truncated); "
                             "re-run `trajbench preprocess` to rebuild it")
        return data

    def __len__(self) -> int:
        return len(self.metas)

    def _chunks(self, i: int) -> list[tuple[_Entry, list[int], np.ndarray]]:
        """(schema entry, shape, stored bytes) of every key of scene `i`, in schema order."""
        if not 0 <= i < len(self):
            raise IndexError(f"scene {i} out of range for a shard of {len(self)} scenes")
        raw = _decompress(self._frame(i))
        buf = np.frombuffer(raw, dtype=np.uint8)
        sid = int.from_bytes(raw[:8], "little")
        if len(raw) < 8 or sid >= len(self.schemas):
            raise ValueError(f"{self.path}: scene {i} is corrupt (schema {sid})")
        schema = self.schemas[sid]
        rank = sum(e.ndim for e in schema)
        if len(raw) < 8 * (1 + rank):
            raise ValueError(f"{self.path}: scene {i} is corrupt (shapes cut short)")
        dims = np.frombuffer(raw, dtype="<i8", count=1 + rank).tolist()[1:]
        pos, out = 8 * (1 + rank), []
        for entry in schema:
            shape, dims = dims[: entry.ndim], dims[entry.ndim :]
            nbytes = math.prod(shape) * entry.dtype.itemsize
            if min(shape, default=0) < 0 or pos + nbytes > len(raw):
                raise ValueError(f"{self.path}: scene {i} is corrupt ({entry.key} {shape})")
            out.append((entry, shape, buf[pos : pos + nbytes]))
            pos += nbytes
        if pos != len(raw):
            raise ValueError(f"{self.path}: scene {i} is corrupt ({len(raw) - pos} bytes left)")
        return out

    def read(self, i: int) -> dict[str, np.ndarray]:
        """Writable copies of scene `i`'s arrays, bit for bit as written, in the written order."""
        return {e.key: _inverse(chunk, e.dtype, shape, e.transform)
                for e, shape, chunk in self._chunks(i)}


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
        # open shards, least recently used first: a few at a time, so that a split of any size
        # is read in bounded memory (each reader holds a memory map and its scenes' metadata)
        self._readers: OrderedDict[int, ShardReader] = OrderedDict()

    def __len__(self) -> int:
        return int(self._starts[-1])

    def _reader(self, shard: int) -> ShardReader:
        if shard in self._readers:
            self._readers.move_to_end(shard)
            return self._readers[shard]
        info = self._shards[shard]
        reader = ShardReader(self.path / info["file"])
        if len(reader) != info["scenes"]:
            raise ValueError(f"{reader.path}: holds {len(reader)} scenes, index.json says "
                             f"{info['scenes']}; the cache is stale (re-run preprocess)")
        self._readers[shard] = reader
        while len(self._readers) > OPEN_SHARDS:
            self._readers.popitem(last=False)
        return reader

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


def stored_bytes_per_key(cache_dir: str | Path) -> dict[str, dict[str, float]]:
    """Bytes per scene of every feature key of a cache, raw and (estimated) compressed.

    ``{key: {"raw": ..., "compressed": ...}}`` in the key order of the first scene, each the
    mean over the cache's scenes (a scene without the key counts 0). ``raw`` is the array's
    ``nbytes`` as read; ``compressed`` is an estimate: the key's transformed bytes compressed
    alone (zstd, `ZSTD_LEVEL`, a frame of their own), whereas the shard compresses each scene's
    keys together in one frame (so each estimate includes ~10-15 bytes of frame header and
    checksum, and no key gets the context of the others). The exact total is the shard files' size
    divided by the scene count; it also holds the frames' shape headers and the metadata.
    """
    cache = FeatureCache(cache_dir)
    cctx = _compressor()
    sums: dict[str, list[int]] = {}
    for i in range(len(cache)):
        shard, j = cache.locate(i)
        for entry, _, chunk in cache._reader(shard)._chunks(j):
            acc = sums.setdefault(entry.key, [0, 0])
            acc[0] += chunk.nbytes
            acc[1] += len(cctx.compress(chunk.tobytes()))
    n = max(len(cache), 1)
    return {k: {"raw": raw / n, "compressed": packed / n} for k, (raw, packed) in sums.items()}
