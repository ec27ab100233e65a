"""Prediction-store files written and read in scenario chunks, in memory bounded by the chunk.

A store file (format ``trajbench-predictions``) is one Parquet file; see
`trajbench.evaluation.store` for its columns. **Version 2** (written since the streaming
stores) adds three rules that make it streamable:

* **rows sorted by scenario id** (ascending string order, the canonical order of
  `PredictionStore`), each scenario's rows contiguous;
* **row groups of whole scenarios** (`ROW_GROUP_SCENARIOS` each), written one by one as the
  predictions arrive (`StoreWriter`), so no stage ever holds a whole split;
* **coordinates in a declared precision** (``"coordinates": "float32" | "float64"`` in the
  metadata). float32 is the default (`DEFAULT_COORDINATES`): it halves the file and every
  chunk, and the model's own outputs are float32 already. It rounds a city-frame coordinate by
  at most half a float32 ulp: 2.4e-4 m for ``|x| < 4,096 m``, 4.9e-4 m below 16,384 m.
  Scoring a store reads the stored values (upcast to float64 exactly) and computes in float64,
  so a float32 store scores within 1e-12 m of the official evaluator run on the same values,
  and a challenge file written from it holds exactly those values: the local score of the
  store is the leaderboard's score of its submission. float64 keeps the predictor's
  city-frame output bit for bit (twice the bytes). Probabilities are always float64.

The ``trajbench`` metadata (``{"format", "version", "K", "T", "coordinates", "provenance"}``)
is the file's key-value metadata, written when the writer closes (so that the provenance may
record what only the end of a run knows). Version 1 files (float64, one write) still read;
they are sorted too, but their row groups may hold the whole split, so reading them is bounded
by the row group, not by the chunk.

`StoreReader` opens a file and reads its metadata; `StoreReader.cursor` walks it in scenario
order (`ScenarioCursor.through`: every row up to a scenario id; `ScenarioCursor.next_chunk`:
the next N scenarios), which is how `score`, `ensemble` and `submit` read members in step.
`PredictionStore.cursor` gives the same walk over a store in memory.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from trajbench.evaluation.store import (
    DEFAULT_COORDINATES,
    FORMAT,
    METADATA_KEY,
    VERSION,
    PredictionStore,
    Provenance,
    StoreError,
    arrow_schema,
    scenario_starts,
    store_from_table,
    store_metadata,
    store_table,
)
from trajbench.io import AtomicParquetWriter

#: precisions a store's coordinates may be written in
COORDINATES = ("float32", "float64")
#: scenarios per Parquet row group of a version-2 file (the reading granularity)
ROW_GROUP_SCENARIOS = 256
#: scenarios per chunk that score / ensemble / submit hold at a time (per member)
CHUNK_SCENARIOS = 512
#: rows per record batch pulled from a file (the cursor's read step, within one row group)
READ_BATCH_ROWS = 4096


class ScenarioSource(Protocol):
    """What streaming consumers need of a store: its metadata and a scenario-ordered cursor.

    Implemented by `StoreReader` (a file) and `PredictionStore` (in memory)."""

    @property
    def provenance(self) -> Provenance: ...

    @property
    def num_modes(self) -> int: ...

    @property
    def num_steps(self) -> int: ...

    def scenarios(self) -> np.ndarray: ...

    def cursor(self) -> Cursor: ...


class Cursor(Protocol):
    """A forward walk over a store's rows in scenario order."""

    def through(self, last_scenario: str) -> PredictionStore: ...

    def next_chunk(self, scenarios: int) -> PredictionStore | None: ...

    def rest(self) -> PredictionStore: ...


def check_coordinates(coordinates: str) -> str:
    if coordinates not in COORDINATES:
        raise ValueError(f"coordinates must be one of {COORDINATES}, got {coordinates!r}")
    return coordinates


# --- writing -----------------------------------------------------------------------------------


class StoreWriter:
    """Writes a store file row group by row group (module docstring), atomically.

    ``append`` takes `PredictionStore` parts whose scenarios all come after those already
    appended (ascending ids; a scenario never spans two parts); every `ROW_GROUP_SCENARIOS`
    buffered scenarios become one row group. ``close`` (optionally with the final provenance)
    writes the metadata and moves the temporary file into place; ``abort`` (or leaving a
    ``with`` block by an exception) removes it and leaves any older file untouched.
    """

    def __init__(self, path: str | Path, provenance: Provenance, num_modes: int, num_steps: int,
                 coordinates: str = DEFAULT_COORDINATES,
                 row_group_scenarios: int = ROW_GROUP_SCENARIOS) -> None:
        if row_group_scenarios < 1:
            raise ValueError(f"row_group_scenarios must be >= 1, got {row_group_scenarios}")
        self.path = Path(path)
        self.provenance = provenance
        self.num_modes, self.num_steps = int(num_modes), int(num_steps)
        self.coordinates = check_coordinates(coordinates)
        self.row_group_scenarios = row_group_scenarios
        self.rows_written = 0
        self.scenarios_written = 0
        self._last: str | None = None
        self._buffer: list[pa.Table] = []
        self._buffer_ids: list[np.ndarray] = []
        self._file = AtomicParquetWriter(
            self.path, arrow_schema(self.num_modes, self.num_steps, self.coordinates),
            compression="zstd")

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._file.closed:
            self.close()

    def append(self, part: PredictionStore) -> None:
        """Buffer `part` (its scenarios after every one appended so far); flush full groups."""
        if self._file.closed:
            raise ValueError(f"{self.path}: the store writer is closed")
        if part.trajs.shape[1:3] != (self.num_modes, self.num_steps):
            raise ValueError(f"{self.path}: a part with [K, T] = {list(part.trajs.shape[1:3])} "
                             f"for a store of [K, T] = [{self.num_modes}, {self.num_steps}]")
        if not len(part):
            return
        first = str(part.scenario_ids[0])
        if self._last is not None and first <= self._last:
            raise ValueError(f"{self.path}: scenario {first} appended after {self._last}; a "
                             f"store file is written in ascending scenario order, each "
                             f"scenario once")
        self._last = str(part.scenario_ids[-1])
        self._buffer.append(store_table(part, self.coordinates))
        self._buffer_ids.append(part.scenario_ids)
        self._flush(final=False)

    def _flush(self, final: bool) -> None:
        if not self._buffer:
            return
        ids = np.concatenate(self._buffer_ids)
        starts = scenario_starts(ids)
        if not final and len(starts) < self.row_group_scenarios:
            return
        table = pa.concat_tables(self._buffer)
        cut = 0
        for g in range(0, len(starts), self.row_group_scenarios):
            if not final and g + self.row_group_scenarios > len(starts):
                break
            end = (int(starts[g + self.row_group_scenarios])
                   if g + self.row_group_scenarios < len(starts) else len(ids))
            group = table.slice(cut, end - cut)
            self._file.write_table(group)
            self.rows_written += len(group)
            self.scenarios_written += min(self.row_group_scenarios, len(starts) - g)
            cut = end
        rest = table.slice(cut)
        self._buffer = [rest] if len(rest) else []
        self._buffer_ids = [ids[cut:]] if len(rest) else []

    def close(self, provenance: Provenance | None = None) -> Path:
        """Flush, write the metadata (`provenance`, default the one given at the start) and move
        the file into place; returns its path."""
        try:
            self._flush(final=True)
        except BaseException:
            self.abort()
            raise
        meta = store_metadata(self.num_modes, self.num_steps, self.coordinates,
                              provenance or self.provenance)
        return self._file.close({METADATA_KEY.decode(): json.dumps(meta)})

    def abort(self) -> None:
        """Stop writing and remove the temporary file (an older file at `path` is kept)."""
        self._file.abort()


# --- reading -----------------------------------------------------------------------------------


def _parse_metadata(path: Path, raw: bytes | None) -> dict[str, Any]:
    if raw is None:
        raise StoreError(f"{path}: not a trajbench prediction store (no 'trajbench' schema "
                         f"metadata)")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise StoreError(f"{path}: corrupt 'trajbench' schema metadata ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise StoreError(f"{path}: not a trajbench prediction store (format "
                         f"{meta.get('format') if isinstance(meta, dict) else meta!r})")
    if meta.get("version") not in (1, VERSION):
        raise StoreError(f"{path}: prediction-store format version {meta.get('version')!r}; "
                         f"this trajbench reads versions 1 and {VERSION}")
    meta.setdefault("coordinates", "float64")  # version 1
    if meta["coordinates"] not in COORDINATES:
        raise StoreError(f"{path}: corrupt 'trajbench' metadata (coordinates "
                         f"{meta['coordinates']!r})")
    return meta


class StoreReader:
    """An open store file: its metadata at once, its rows on demand (module docstring).

    `non_finite_probs`: ``"raise"`` (a row with non-finite probabilities is an error naming its
    scenario and track) or ``"broken"`` (read as NaN trajectories with zero probabilities).
    Raises `FileNotFoundError` / `StoreError`, each naming the file.
    """

    def __init__(self, path: str | Path, non_finite_probs: str = "raise") -> None:
        if non_finite_probs not in ("raise", "broken"):
            raise ValueError(f"non_finite_probs must be 'raise' or 'broken', got "
                             f"{non_finite_probs!r}")
        self.path = Path(path)
        self.broken_probs = non_finite_probs == "broken"
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: prediction store not found (give a store "
                                    "file or the --out folder of an eval)")
        try:
            self._file = pq.ParquetFile(self.path)
        except (pa.ArrowException, OSError) as exc:
            if isinstance(exc, FileNotFoundError):
                raise FileNotFoundError(f"{self.path}: prediction store not found") from None
            raise StoreError(f"{self.path}: not a readable Parquet file ({exc})") from exc
        kv = self._file.metadata.metadata or {}
        self.meta = _parse_metadata(self.path, kv.get(METADATA_KEY))
        try:
            self._provenance = Provenance.from_dict(self.meta["provenance"])
            self._k, self._t = int(self.meta["K"]), int(self.meta["T"])
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"{self.path}: corrupt prediction store ({exc})") from exc
        missing = {"scenario_id", "track_id", "category", "trajs", "probs"} - set(
            self._file.schema_arrow.names)
        if missing:
            raise StoreError(f"{self.path}: corrupt prediction store (no column "
                             f"{', '.join(sorted(missing))})")

    @property
    def provenance(self) -> Provenance:
        return self._provenance

    @property
    def num_modes(self) -> int:
        return self._k

    @property
    def num_steps(self) -> int:
        return self._t

    @property
    def coordinates(self) -> str:
        return str(self.meta["coordinates"])

    @property
    def schema(self) -> pa.Schema:
        return self._file.schema_arrow

    @property
    def num_rows(self) -> int:
        return int(self._file.metadata.num_rows)

    def scenarios(self) -> np.ndarray:
        """Sorted unique scenario ids (reads the id column only, group by group)."""
        parts = [np.unique(b.column(0).to_numpy(zero_copy_only=False).astype(str))
                 for b in self._file.iter_batches(batch_size=READ_BATCH_ROWS,
                                                  columns=["scenario_id"])]
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=str)

    def tables(self) -> Iterator[pa.Table]:
        """The file's rows as tables of at most `READ_BATCH_ROWS` rows, in file order, read one
        row group at a time (a batch never spans two row groups, so a version-2 file is held
        at most one row group of 256 scenarios at a time)."""
        for group in range(self._file.metadata.num_row_groups):
            for batch in self._file.iter_batches(batch_size=READ_BATCH_ROWS, row_groups=[group]):
                yield pa.Table.from_batches([batch])

    def to_store(self, table: pa.Table) -> PredictionStore:
        """Rows of this file (an Arrow table of its columns) as a `PredictionStore`."""
        try:
            return store_from_table(table, self.meta, self._provenance, self.broken_probs)
        except (KeyError, ValueError, TypeError, pa.ArrowException) as exc:
            raise StoreError(f"{self.path}: corrupt prediction store ({exc})") from exc

    def read_all(self) -> PredictionStore:
        """The whole store in memory (what `PredictionStore.read` returns)."""
        try:
            table = self._file.read()
        except (pa.ArrowException, OSError) as exc:
            raise StoreError(f"{self.path}: not a readable Parquet file ({exc})") from exc
        return self.to_store(table)

    def cursor(self) -> FileCursor:
        """A fresh forward walk over the rows (`FileCursor`)."""
        return FileCursor(self)

    def chunks(self, scenarios: int = CHUNK_SCENARIOS) -> Iterator[PredictionStore]:
        """The store as consecutive stores of `scenarios` whole scenarios (the last smaller)."""
        cursor = self.cursor()
        while (part := cursor.next_chunk(scenarios)) is not None:
            yield part


class TableCursor:
    """A forward walk over Arrow tables whose ``scenario_id`` column ascends (each scenario's
    rows contiguous), holding one read step ahead; the shared core of `FileCursor` and the AV2
    submission reader (`trajbench.submission.av2_chunks`).

    `tables`: the read steps, in order; `empty`: the table returned when nothing was read;
    `unsorted`: the exception to raise when the ids descend somewhere."""

    def __init__(self, tables: Iterator[pa.Table], empty: pa.Table,
                 unsorted: Callable[[], Exception]) -> None:
        self._tables = tables
        self._empty = empty
        self._unsorted = unsorted
        self._buffer: pa.Table | None = None
        self._ids = np.zeros(0, dtype=str)
        self._done = False
        self._last: str | None = None

    def _pull(self) -> bool:
        """Read one more step into the buffer; False at the end."""
        if self._done:
            return False
        table = next(self._tables, None)
        if table is None:
            self._done = True
            return False
        ids = table.column("scenario_id").to_numpy(zero_copy_only=False).astype(str)
        if len(ids) and ((self._last is not None and ids[0] < self._last)
                         or np.any(ids[1:] < ids[:-1])):
            raise self._unsorted()
        if len(ids):
            self._last = str(ids[-1])
        self._buffer = table if self._buffer is None else pa.concat_tables([self._buffer, table])
        self._ids = np.concatenate([self._ids, ids])
        return True

    def _take(self, rows: int) -> pa.Table:
        if self._buffer is None:
            return self._empty
        table, self._buffer = self._buffer.slice(0, rows), self._buffer.slice(rows)
        self._ids = self._ids[rows:]
        return table

    def through(self, last_scenario: str) -> pa.Table:
        """Every remaining row whose scenario id is <= `last_scenario`."""
        while (not len(self._ids) or self._ids[-1] <= last_scenario) and self._pull():
            pass
        return self._take(int(np.searchsorted(self._ids, last_scenario, side="right")))

    def next_chunk(self, scenarios: int) -> pa.Table | None:
        """The next `scenarios` whole scenarios (fewer at the end); None when nothing is left."""
        if scenarios < 1:
            raise ValueError(f"scenarios per chunk must be >= 1, got {scenarios}")
        while self._distinct_beyond(scenarios) is None and self._pull():
            pass
        if not len(self._ids):
            return None
        cut = self._distinct_beyond(scenarios)
        return self._take(len(self._ids) if cut is None else cut)

    def _distinct_beyond(self, scenarios: int) -> int | None:
        """Row where scenario number `scenarios` + 1 of the buffer starts (None: not there)."""
        starts = scenario_starts(self._ids)
        return int(starts[scenarios]) if len(starts) > scenarios else None

    def rest(self) -> pa.Table:
        """Every remaining row."""
        while self._pull():
            pass
        return self._take(len(self._ids))


class FileCursor:
    """A forward walk over a store file in scenario order (`TableCursor` over
    `StoreReader.tables`, each step read as a `PredictionStore`).

    Checks that the file is sorted by scenario (a `StoreError` naming it otherwise)."""

    def __init__(self, reader: StoreReader) -> None:
        self.reader = reader
        self._tables = TableCursor(reader.tables(), reader.schema.empty_table(), lambda: StoreError(
            f"{reader.path}: rows are not sorted by scenario id (not written by trajbench?); "
            f"read it whole with PredictionStore.read and write it again"))

    def through(self, last_scenario: str) -> PredictionStore:
        """Every remaining row whose scenario id is <= `last_scenario`."""
        return self.reader.to_store(self._tables.through(last_scenario))

    def next_chunk(self, scenarios: int) -> PredictionStore | None:
        """The next `scenarios` whole scenarios (fewer at the end); None when nothing is left."""
        table = self._tables.next_chunk(scenarios)
        return None if table is None else self.reader.to_store(table)

    def rest(self) -> PredictionStore:
        """Every remaining row."""
        return self.reader.to_store(self._tables.rest())


class MemoryCursor:
    """The same walk (`FileCursor`) over a `PredictionStore` in memory (canonical order)."""

    def __init__(self, store: PredictionStore) -> None:
        self.store = store
        self._pos = 0

    def _take(self, end: int) -> PredictionStore:
        part = self.store.take(np.arange(self._pos, end))
        self._pos = end
        return part

    def through(self, last_scenario: str) -> PredictionStore:
        end = int(np.searchsorted(self.store.scenario_ids, last_scenario, side="right"))
        return self._take(max(end, self._pos))

    def next_chunk(self, scenarios: int) -> PredictionStore | None:
        if scenarios < 1:
            raise ValueError(f"scenarios per chunk must be >= 1, got {scenarios}")
        ids = self.store.scenario_ids[self._pos:]
        if not len(ids):
            return None
        starts = scenario_starts(ids)
        end = self._pos + int(starts[scenarios]) if len(starts) > scenarios else len(self.store)
        return self._take(end)

    def rest(self) -> PredictionStore:
        return self._take(len(self.store))


def open_store(source: str | Path | StoreReader | PredictionStore,
               non_finite_probs: str = "raise") -> StoreReader | PredictionStore:
    """A `ScenarioSource`: a path is opened as a `StoreReader`, the others pass through."""
    if isinstance(source, (StoreReader, PredictionStore)):
        return source
    return StoreReader(source, non_finite_probs=non_finite_probs)


__all__ = [
    "CHUNK_SCENARIOS",
    "COORDINATES",
    "DEFAULT_COORDINATES",
    "ROW_GROUP_SCENARIOS",
    "Cursor",
    "FileCursor",
    "MemoryCursor",
    "ScenarioSource",
    "StoreReader",
    "StoreWriter",
    "TableCursor",
    "check_coordinates",
    "open_store",
]
