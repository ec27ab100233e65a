"""The prediction store: K city-frame trajectories per (scenario, track), with their provenance.

Everything downstream of a predictor (scoring, ensembling, submissions, plots) reads this one
format. A `PredictionStore` holds one row per (scenario, track):

* ``scenario_ids [R]`` and ``track_ids [R]`` (str), unique pairs;
* ``categories [R]`` int8 `trajbench.scene.TrackCategory` values (FOCAL 3, SCORED 2, UNSCORED 1,
  FRAGMENT 0);
* ``trajs [R, K, T, 2]`` float64, **city frame** (metres);
* ``probs [R, K]`` float64 (finite, >= 0; a predictor's softmax sums to 1 per row);
* ``provenance``: dataset, split, predictor, run, checkpoint, config hash, time, extras.

**Row order** (canonical, applied on construction): rows are grouped by scenario, scenarios in
ascending string order of their ids; inside a scenario rows keep the order they were given in
(for `PredictionStore.from_batch` the predictor's agent-slot order, focal first). The sort is
stable, so building a store from rows in any scenario order gives the same store.

**On disk** (`write` / `read`): one Parquet file (pyarrow, no pickle) with columns
``scenario_id`` (string), ``track_id`` (string), ``category`` (int8), ``trajs``
(fixed-size list of K*T*2 float32 or float64, the file's ``coordinates``) and ``probs``
(fixed-size list of K float64); the file's key-value metadata ``trajbench`` holds JSON
``{"format", "version", "K", "T", "coordinates", "provenance"}``. Version 2 files are sorted by
scenario and written in row groups of whole scenarios, so that they can be written and read in
chunks (`trajbench.evaluation.store_files`: `StoreWriter`, `StoreReader`, the precision
choice); version 1 files (float64) still read. Reading float64 trajectories back is one reshape
of the Arrow buffer (read-only views: copy before writing into them); float32 ones are upcast
exactly. Writes are atomic: a temporary file in the same folder, fsync, rename.

Non-finite trajectories are allowed (a broken predictor's output must be scoreable: the metric
core counts such modes as infinitely bad); non-finite or negative probabilities are not (the
error names the first such row). ``read(path, non_finite_probs="broken")`` reads a file whose
rows have non-finite probabilities as *broken rows* (NaN trajectories, zero probabilities,
counted in ``provenance.extra["non_finite_probs_rows"]``), which an ensemble with
``drop_non_finite`` then leaves out.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import torch

from trajbench.scene import TrackCategory

if TYPE_CHECKING:
    from trajbench.evaluation.store_files import MemoryCursor

FORMAT = "trajbench-predictions"
VERSION = 2
METADATA_KEY = b"trajbench"
ONLY = ("all", "scored", "focal")
#: precision of the trajectories a store file is written in unless told otherwise
#: (`trajbench.evaluation.store_files` says why)
DEFAULT_COORDINATES = "float32"

ArrayLike = np.ndarray | torch.Tensor


class StoreError(ValueError):
    """A file that is not a readable prediction store; the message names the file."""


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


@dataclass(frozen=True)
class Provenance:
    """Where a store's predictions come from. ``extra`` must be JSON-serialisable."""

    dataset: str
    split: str
    predictor: str
    run_id: str = ""
    checkpoint: str = ""
    config_hash: str = ""
    created: str = field(default_factory=_now)
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        try:
            json.dumps(self.extra, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"provenance extra must be plain JSON: {exc}") from exc

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Provenance:
        known = {f: data[f] for f in cls.__dataclass_fields__ if f in data}
        missing = {"dataset", "split", "predictor"} - set(known)
        if missing:
            raise ValueError(f"provenance lacks {sorted(missing)}")
        return cls(**known)


@dataclass(frozen=True)
class PaddedScenes:
    """A store's rows of S scenarios as padded arrays (slot order = the store's row order).

    ``trajs [S, A, K, T, 2]`` city frame (0 in padded slots), ``probs [S, A, K]``,
    ``mask [S, A]`` bool, ``categories [S, A]`` int8 (-1 in padded slots), ``track_ids [S, A]``
    (object, "" in padded slots), ``rows [S, A]`` int64 store row (-1 in padded slots).
    """

    scenario_ids: np.ndarray
    trajs: np.ndarray
    probs: np.ndarray
    mask: np.ndarray
    categories: np.ndarray
    track_ids: np.ndarray
    rows: np.ndarray


def _numpy(x: ArrayLike | Sequence) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _str_array(values: ArrayLike | Sequence) -> np.ndarray:
    arr = np.asarray(values)
    if arr.dtype.kind != "U":
        arr = arr.astype(str)
    return arr.reshape(-1)


def row_keys(scenario_ids: np.ndarray, track_ids: np.ndarray) -> np.ndarray:
    """``[R]`` one string key per (scenario, track) pair, for vectorised matching."""
    return np.char.add(np.char.add(scenario_ids.astype(str), "\x1f"), track_ids.astype(str))


def pair_codes(*pairs: tuple[np.ndarray, np.ndarray]) -> list[np.ndarray]:
    """int64 codes of (scenario ids, track ids) pairs, consistent across all the given pairs.

    Equal codes mean equal (scenario, track); cheaper to sort and match than string keys.
    """
    sizes = [len(sids) for sids, _ in pairs]
    _, scen = np.unique(np.concatenate([_str_array(s) for s, _ in pairs]), return_inverse=True)
    uniq_t, track = np.unique(np.concatenate([_str_array(t) for _, t in pairs]),
                              return_inverse=True)
    codes = scen.astype(np.int64) * max(len(uniq_t), 1) + track
    return np.split(codes, np.cumsum(sizes)[:-1])


def match_pairs(have: tuple[np.ndarray, np.ndarray],
                wanted: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Row of `have` (scenario ids, track ids) holding each pair of `wanted` (-1 where absent)."""
    a, b = pair_codes(have, wanted)
    return match_rows(a, b)


def match_rows(keys: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Index into unique `keys` of every key in `wanted` (``[W]`` int64, -1 where absent)."""
    if len(keys) == 0:
        return np.full(len(wanted), -1, dtype=np.int64)
    order = np.argsort(keys, kind="stable")
    pos = np.searchsorted(keys, wanted, sorter=order).clip(0, len(keys) - 1)
    idx = order[pos]
    return np.where(keys[idx] == wanted, idx, -1).astype(np.int64)


def canonical_order(scenario_ids: np.ndarray) -> np.ndarray:
    """Stable permutation that groups rows by scenario id (ascending)."""
    return np.argsort(scenario_ids, kind="stable")


class TrackRows:
    """Rows keyed by (scenario, track): ``scenario_ids [R]`` and ``track_ids [R]`` (str).

    Shared by `PredictionStore` and `trajbench.evaluation.ground_truth.GroundTruth`.
    """

    scenario_ids: np.ndarray
    track_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.scenario_ids)

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """``(scenario_ids, track_ids)``, for `match_pairs` / `pair_codes`."""
        return self.scenario_ids, self.track_ids

    def keys(self) -> np.ndarray:
        """``[R]`` string keys of the (scenario, track) pairs (see `row_keys`)."""
        return row_keys(self.scenario_ids, self.track_ids)

    def scenarios(self) -> np.ndarray:
        """Sorted unique scenario ids."""
        return np.unique(self.scenario_ids)


@dataclass(eq=False)
class PredictionStore(TrackRows):
    """K city-frame trajectories per (scenario, track); see the module docstring for the rules."""

    scenario_ids: np.ndarray
    track_ids: np.ndarray
    categories: np.ndarray
    trajs: np.ndarray
    probs: np.ndarray
    provenance: Provenance

    def __post_init__(self) -> None:
        self.scenario_ids = _str_array(self.scenario_ids)
        self.track_ids = _str_array(self.track_ids)
        self.categories = _numpy(self.categories)
        self.trajs = _numpy(self.trajs)
        self.probs = _numpy(self.probs)
        self._validate()
        order = canonical_order(self.scenario_ids)
        if np.any(order != np.arange(len(order))):
            for name in ("scenario_ids", "track_ids", "categories", "trajs", "probs"):
                setattr(self, name, getattr(self, name)[order])

    def _validate(self) -> None:
        r = len(self.scenario_ids)
        if not isinstance(self.provenance, Provenance):
            raise TypeError("provenance must be a Provenance")
        if self.trajs.ndim != 4 or self.trajs.shape[0] != r or self.trajs.shape[-1] != 2:
            raise ValueError(f"trajs must be [R={r}, K, T, 2], got {self.trajs.shape}")
        if self.trajs.dtype != np.float64 or self.probs.dtype != np.float64:
            raise ValueError(f"trajs / probs must be float64, got {self.trajs.dtype} / "
                             f"{self.probs.dtype}")
        if self.probs.shape != self.trajs.shape[:2]:
            raise ValueError(f"probs must be [R, K] = {self.trajs.shape[:2]}, got "
                             f"{self.probs.shape}")
        if self.track_ids.shape != (r,) or self.categories.shape != (r,):
            raise ValueError(f"track_ids {self.track_ids.shape} / categories "
                             f"{self.categories.shape} must be [R] = ({r},)")
        if self.categories.dtype != np.int8:
            raise ValueError(f"categories must be int8, got {self.categories.dtype}")
        if r and (self.categories.min() < TrackCategory.FRAGMENT
                  or self.categories.max() > TrackCategory.FOCAL):
            raise ValueError("categories must be TrackCategory values 0..3")
        bad = ~(np.isfinite(self.probs) & (self.probs >= 0)).all(1) if r else np.zeros(0, bool)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"probs must be finite and >= 0: {int(bad.sum())} row(s) are not, "
                             f"e.g. scenario {self.scenario_ids[i]}, track {self.track_ids[i]}: "
                             f"{np.round(self.probs[i], 6).tolist()}")
        (codes,) = pair_codes((self.scenario_ids, self.track_ids))
        uniq, first, counts = np.unique(codes, return_index=True, return_counts=True)
        if len(uniq) != r:
            i = first[np.flatnonzero(counts > 1)[0]]
            raise ValueError(f"duplicate (scenario, track) pair: {self.scenario_ids[i]} / "
                             f"{self.track_ids[i]} ({int((counts > 1).sum())} duplicated)")

    # --- shape -----------------------------------------------------------------------------

    @property
    def num_modes(self) -> int:
        return self.trajs.shape[1]

    @property
    def num_steps(self) -> int:
        return self.trajs.shape[2]

    # --- subsets ---------------------------------------------------------------------------

    def take(self, rows: np.ndarray) -> PredictionStore:
        """A store of the given rows (int indices or a bool mask), same provenance."""
        return PredictionStore(self.scenario_ids[rows], self.track_ids[rows],
                               self.categories[rows], self.trajs[rows], self.probs[rows],
                               self.provenance)

    def select(self, scenario_ids: Iterable[str] | None = None,
               categories: Iterable[int] | None = None) -> PredictionStore:
        """Rows of the given scenarios and / or track categories (None: no filter)."""
        keep = np.ones(len(self), dtype=bool)
        if scenario_ids is not None:
            keep &= np.isin(self.scenario_ids, _str_array(list(scenario_ids)))
        if categories is not None:
            keep &= np.isin(self.categories, np.array([int(c) for c in categories]))
        return self.take(keep)

    def focal(self) -> PredictionStore:
        """The FOCAL rows (one per scenario when the store covers the focal tracks)."""
        return self.take(self.categories == TrackCategory.FOCAL)

    def padded(self, scenario_ids: Sequence[str] | np.ndarray | None = None) -> PaddedScenes:
        """Rows of `scenario_ids` (default: all, sorted) as padded ``[S, A_max, ...]`` arrays.

        Raises ``KeyError`` naming the scenarios that have no row in the store.
        """
        wanted = self.scenarios() if scenario_ids is None else _str_array(list(scenario_ids))
        uniq, inverse, slot = scenario_slots(self.scenario_ids)
        counts = np.bincount(inverse, minlength=len(uniq))
        pos = np.searchsorted(uniq, wanted).clip(0, max(len(uniq) - 1, 0))
        found = (uniq[pos] == wanted) if len(uniq) else np.zeros(len(wanted), bool)
        if not np.all(found):
            missing = wanted[~found]
            raise KeyError(f"{len(missing)} scenario(s) not in the store, e.g. {missing[:3]}")
        s = len(wanted)
        a = int(counts[pos].max()) if s else 0
        out_of = np.full(len(uniq), -1, dtype=np.int64)  # store scenario -> output index
        out_of[pos] = np.arange(s)
        target = out_of[inverse]
        sel = target >= 0
        rows = np.full((s, a), -1, dtype=np.int64)
        rows[target[sel], slot[sel]] = np.flatnonzero(sel)
        mask = rows >= 0
        safe = np.where(mask, rows, 0)
        trajs = np.where(mask[..., None, None, None], self.trajs[safe], 0.0)
        probs = np.where(mask[..., None], self.probs[safe], 0.0)
        cats = np.where(mask, self.categories[safe], -1).astype(np.int8)
        tids = np.where(mask, self.track_ids[safe].astype(object), "").astype(object)
        return PaddedScenes(wanted, trajs, probs, mask, cats, tids, rows)

    # --- construction ----------------------------------------------------------------------

    @classmethod
    def from_batch(
        cls,
        city_trajs: ArrayLike,
        probs: ArrayLike,
        agent_mask: ArrayLike,
        categories: ArrayLike,
        metas: Sequence[Mapping[str, Any]],
        provenance: Provenance,
        only: str = "all",
    ) -> PredictionStore:
        """Rows of the real agents of one padded batch.

        Args:
            city_trajs: ``[B, A, K, T, 2]`` city frame (`trajbench.forecast.forecast_to_city`).
            probs: ``[B, A, K]``.
            agent_mask: ``[B, A]`` bool, True for real agents (``agents/mask``).
            categories: ``[B, A]`` `TrackCategory` values (``agents/category``).
            metas: the B scene metadata dicts (``batch["meta"]``): ``scenario_id`` and
                ``agent_ids`` (the real agents' track ids, in slot order).
            only: ``"all"`` agents, ``"scored"`` (FOCAL and SCORED) or ``"focal"``.
        """
        if only not in ONLY:
            raise ValueError(f"only must be one of {ONLY}, got {only!r}")
        trajs = _numpy(city_trajs).astype(np.float64, copy=False)
        p = _numpy(probs).astype(np.float64, copy=False)
        mask = _numpy(agent_mask).astype(bool)
        cats = _numpy(categories).astype(np.int8)
        b, a = mask.shape
        if trajs.shape[:2] != (b, a) or trajs.ndim != 5 or p.shape != trajs.shape[:3]:
            raise ValueError(f"expected city_trajs [B, A, K, T, 2] and probs [B, A, K] for a "
                             f"[{b}, {a}] mask, got {trajs.shape}, {p.shape}")
        if cats.shape != (b, a) or len(metas) != b:
            raise ValueError(f"categories {cats.shape} / {len(metas)} metas for a [{b}, {a}] mask")
        ids = np.full((b, a), "", dtype=object)
        sids = np.empty(b, dtype=object)
        for i, meta in enumerate(metas):
            agent_ids = list(meta["agent_ids"])
            slots = np.flatnonzero(mask[i])
            if len(agent_ids) != len(slots):
                raise ValueError(f"scenario {meta['scenario_id']}: {len(agent_ids)} agent ids "
                                 f"for {len(slots)} real agent slots")
            ids[i, slots] = agent_ids
            sids[i] = str(meta["scenario_id"])
        keep = mask.copy()
        if only == "scored":
            keep &= cats >= TrackCategory.SCORED
        elif only == "focal":
            keep &= cats == TrackCategory.FOCAL
        bi, ai = np.nonzero(keep)
        return cls(sids[bi].astype(str), ids[bi, ai].astype(str), cats[bi, ai],
                   trajs[bi, ai], p[bi, ai], provenance)

    @classmethod
    def concat(cls, stores: Sequence[PredictionStore]) -> PredictionStore:
        """One store of several (e.g. the shards of a run): same dataset, split, K and T.

        The result keeps the first store's provenance; when the others differ (other run,
        checkpoint ...), their provenances are listed in ``extra["concat_of"]``.
        """
        if not stores:
            raise ValueError("concat needs at least one store")
        first = stores[0]
        for s in stores[1:]:
            if (s.provenance.dataset, s.provenance.split) != (first.provenance.dataset,
                                                              first.provenance.split):
                raise ValueError(
                    f"cannot concat stores of {first.provenance.dataset}/"
                    f"{first.provenance.split} and {s.provenance.dataset}/{s.provenance.split}")
            if s.trajs.shape[1:] != first.trajs.shape[1:]:
                raise ValueError(f"cannot concat stores with [K, T, 2] = {first.trajs.shape[1:]} "
                                 f"and {s.trajs.shape[1:]}")
        prov = first.provenance
        others = [s.provenance.to_dict() for s in stores]
        if not all(_same_run(s.provenance, prov) for s in stores[1:]):
            prov = Provenance(**{**prov.to_dict(), "extra": {**prov.extra, "concat_of": others}})
        return cls(
            np.concatenate([s.scenario_ids for s in stores]),
            np.concatenate([s.track_ids for s in stores]),
            np.concatenate([s.categories for s in stores]),
            np.concatenate([s.trajs for s in stores]),
            np.concatenate([s.probs for s in stores]),
            prov,
        )

    # --- disk ------------------------------------------------------------------------------

    def to_arrow(self, coordinates: str = DEFAULT_COORDINATES) -> pa.Table:
        """The store as an Arrow table with the ``trajbench`` schema metadata (version 2)."""
        meta = store_metadata(self.num_modes, self.num_steps, coordinates, self.provenance)
        return store_table(self, coordinates).replace_schema_metadata(
            {METADATA_KEY: json.dumps(meta).encode()})

    def write(self, path: str | Path, coordinates: str = DEFAULT_COORDINATES) -> Path:
        """Write atomically to `path` (``.parquet``), trajectories in `coordinates` (``float32``
        or ``float64``, `trajbench.evaluation.store_files`); returns the path."""
        from trajbench.evaluation.store_files import StoreWriter

        with StoreWriter(path, self.provenance, self.num_modes, self.num_steps,
                         coordinates) as writer:
            writer.append(self)
        return Path(path)

    @classmethod
    def read(cls, path: str | Path, non_finite_probs: str = "raise") -> PredictionStore:
        """Read a whole store file; `StoreError` (naming `path`) for anything else.

        `non_finite_probs`: ``"raise"`` (a row with non-finite probabilities is an error naming
        its scenario and track) or ``"broken"`` (such rows are read as broken rows: NaN
        trajectories, zero probabilities; their number is ``provenance.extra
        ["non_finite_probs_rows"]``). `trajbench.evaluation.store_files.StoreReader` reads a
        file in scenario chunks instead.
        """
        from trajbench.evaluation.store_files import StoreReader

        return StoreReader(path, non_finite_probs).read_all()

    def cursor(self) -> MemoryCursor:
        """A forward walk over the rows in scenario order (as `StoreReader.cursor` on a file)."""
        from trajbench.evaluation.store_files import MemoryCursor

        return MemoryCursor(self)


def store_metadata(num_modes: int, num_steps: int, coordinates: str,
                   provenance: Provenance) -> dict[str, Any]:
    """The ``trajbench`` metadata of a store file (version `VERSION`)."""
    return {"format": FORMAT, "version": VERSION, "K": num_modes, "T": num_steps,
            "coordinates": coordinates, "provenance": provenance.to_dict()}


def scenario_starts(scenario_ids: np.ndarray) -> np.ndarray:
    """``[S]`` the first row of each scenario of rows grouped by scenario (ids contiguous)."""
    if not len(scenario_ids):
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.r_[True, scenario_ids[1:] != scenario_ids[:-1]])


def arrow_schema(num_modes: int, num_steps: int, coordinates: str) -> pa.Schema:
    """The columns of a store file whose trajectories are `coordinates` (float32 / float64)."""
    coord = {"float32": pa.float32(), "float64": pa.float64()}[coordinates]
    return pa.schema([("scenario_id", pa.string()), ("track_id", pa.string()),
                      ("category", pa.int8()),
                      ("trajs", pa.list_(coord, num_modes * num_steps * 2)),
                      ("probs", pa.list_(pa.float64(), num_modes))])


def store_table(store: PredictionStore, coordinates: str) -> pa.Table:
    """`store`'s rows as an Arrow table of `arrow_schema` (no metadata)."""
    k, t = store.num_modes, store.num_steps
    dtype = np.float32 if coordinates == "float32" else np.float64
    schema = arrow_schema(k, t, coordinates)
    flat = pa.array(np.ascontiguousarray(store.trajs, dtype=dtype).reshape(-1),
                    type=schema.field("trajs").type.value_type)
    pflat = pa.array(np.ascontiguousarray(store.probs).reshape(-1), type=pa.float64())
    return pa.table({
        "scenario_id": pa.array(store.scenario_ids.tolist(), type=pa.string()),
        "track_id": pa.array(store.track_ids.tolist(), type=pa.string()),
        "category": pa.array(store.categories, type=pa.int8()),
        "trajs": pa.FixedSizeListArray.from_arrays(flat, k * t * 2),
        "probs": pa.FixedSizeListArray.from_arrays(pflat, k),
    }, schema=schema)


def store_from_table(table: pa.Table, meta: Mapping[str, Any], provenance: Provenance,
                     broken_probs: bool = False) -> PredictionStore:
    """The `PredictionStore` of a store file's rows (`table`) and its parsed metadata."""
    k, t = int(meta["K"]), int(meta["T"])
    r = table.num_rows
    trajs = _fixed_list_values(table.column("trajs"), k * t * 2,
                               str(meta.get("coordinates", "float64"))).reshape(r, k, t, 2)
    probs = _fixed_list_values(table.column("probs"), k, "float64").reshape(r, k)
    bad = ~np.isfinite(probs).all(1) if broken_probs else np.zeros(r, dtype=bool)
    if bad.any():  # copies: the arrays read may be read-only views of the Arrow buffers
        trajs, probs = trajs.copy(), probs.copy()
        trajs[bad], probs[bad] = np.nan, 0.0
        provenance = Provenance(**{**provenance.to_dict(), "extra": {
            **provenance.extra, "non_finite_probs_rows": int(bad.sum())}})
    return PredictionStore(
        _string_values(table.column("scenario_id")),
        _string_values(table.column("track_id")),
        table.column("category").to_numpy().astype(np.int8, copy=False),
        trajs,
        probs,
        provenance,
    )


def _fixed_list_values(column: pa.ChunkedArray, width: int, dtype: str) -> np.ndarray:
    """The values of a fixed-size list column of `dtype` (``float32`` / ``float64``) as one flat
    float64 array (no per-row loop; float64 zero-copy, float32 upcast exactly)."""
    arr = column.combine_chunks() if column.num_chunks != 1 else column.chunk(0)
    if not pa.types.is_fixed_size_list(arr.type) or arr.type.list_size != width:
        raise ValueError(f"column {arr.type} is not a fixed-size list of {width}")
    if arr.null_count or arr.flatten().null_count:
        raise ValueError("null values in a list column")
    values = arr.flatten()
    want = pa.float32() if dtype == "float32" else pa.float64()
    if values.type != want:
        raise ValueError(f"list values are {values.type}, expected {want}")
    return values.to_numpy(zero_copy_only=True).astype(np.float64, copy=False)


def _string_values(column: pa.ChunkedArray) -> np.ndarray:
    if column.null_count:
        raise ValueError(f"null ids in column {column.type}")
    return column.to_numpy().astype(str)


def _same_run(a: Provenance, b: Provenance) -> bool:
    """Same predictor, run, checkpoint and config (creation time and extras may differ)."""
    return (a.predictor, a.run_id, a.checkpoint, a.config_hash) == (
        b.predictor, b.run_id, b.checkpoint, b.config_hash)


def scenario_slots(scenario_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(unique ids [S], scenario index [N], slot [N])`` of rows grouped by scenario."""
    uniq, first, inverse = np.unique(scenario_ids, return_index=True, return_inverse=True)
    return uniq, inverse, np.arange(len(scenario_ids)) - first[inverse]


__all__ = [
    "DEFAULT_COORDINATES",
    "FORMAT",
    "VERSION",
    "PaddedScenes",
    "PredictionStore",
    "Provenance",
    "StoreError",
    "TrackRows",
    "arrow_schema",
    "canonical_order",
    "match_pairs",
    "match_rows",
    "pair_codes",
    "row_keys",
    "scenario_slots",
    "scenario_starts",
    "store_from_table",
    "store_metadata",
    "store_table",
]
