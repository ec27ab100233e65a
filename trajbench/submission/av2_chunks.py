"""An AV2 challenge parquet read in scenario chunks, as store rows (city frame).

`av2_chunks` yields the file's rows as `Av2Rows` of whole scenarios in ascending order. A file
whose rows are grouped by scenario in ascending order (what trajbench's `Av2SubmissionWriter`
writes) is read a record batch at a time, so memory is bounded by a chunk; any other file
(e.g. av2's own ``to_parquet`` of an unsorted mapping) is read whole once and sorted (about
130 MB per 10,000 single-agent scenarios).

Each chunk is checked as `trajbench.submission.av2.read_av2` checks a whole file, vectorised:
the five columns, 60 steps per trajectory, the same probabilities (so the same K) for every track
of a scenario, and probabilities that are finite, >= 0 and sum to 1 (``np.isclose``); a
problem names scenario and track (`SubmissionError`). Worlds keep the file's row order.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from av2.datasets.motion_forecasting.eval.submission import SUBMISSION_COL_NAMES

from trajbench.evaluation.store import pair_codes
from trajbench.evaluation.store_files import TableCursor
from trajbench.submission.av2 import submission_trajectories
from trajbench.submission.problems import Problem, raise_if_any

#: rows (worlds) per record batch pulled from a sorted file, within one row group
READ_ROWS = 1 << 13


@dataclass(frozen=True)
class Av2Rows:
    """One chunk of a submission: ``scenario_ids [G]``, ``track_ids [G]`` (one per track),
    ``trajs [G, K, 60, 2]`` float64 city frame (worlds in file order), ``probs [G, K]``."""

    scenario_ids: np.ndarray
    track_ids: np.ndarray
    trajs: np.ndarray
    probs: np.ndarray


def _open(path: Path) -> pq.ParquetFile:
    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise FileNotFoundError(f"{path}: submission file not found") from None
        raise ValueError(f"{path}: not a readable parquet file ({exc})") from exc
    missing = [c for c in SUBMISSION_COL_NAMES if c not in pf.schema_arrow.names]
    if missing:
        raise ValueError(f"{path}: not an AV2 submission (no column {', '.join(missing)})")
    return pf


def _ids(column: pa.ChunkedArray | pa.Array) -> np.ndarray:
    return np.asarray(column.to_numpy(zero_copy_only=False)).astype(str)


def submission_scenario_ids(path: str | Path) -> np.ndarray:
    """Sorted unique scenario ids of the file (reads that column only)."""
    pf = _open(Path(path))
    parts = [np.unique(_ids(b.column(0))) for b in pf.iter_batches(batch_size=READ_ROWS,
                                                                    columns=["scenario_id"])]
    return np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=str)


def _sorted(pf: pq.ParquetFile) -> bool:
    """Whether the file's rows are grouped by scenario in ascending order."""
    last = None
    for batch in pf.iter_batches(batch_size=READ_ROWS, columns=["scenario_id"]):
        ids = _ids(batch.column(0))
        if not len(ids):
            continue
        if (last is not None and ids[0] < last) or np.any(ids[1:] < ids[:-1]):
            return False
        last = ids[-1]
    return True


def _tables(pf: pq.ParquetFile, path: Path, chunk_scenarios: int) -> Iterator[pa.Table]:
    """Tables of `chunk_scenarios` whole scenarios each, ascending."""
    columns = list(SUBMISSION_COL_NAMES)
    if _sorted(pf):  # one row group at a time, batches within it
        batches: Iterator[pa.Table] = (
            pa.Table.from_batches([b]) for g in range(pf.metadata.num_row_groups)
            for b in pf.iter_batches(batch_size=READ_ROWS, row_groups=[g], columns=columns))
    else:  # read whole, stable sort by scenario (worlds keep their file order)
        whole = pf.read(columns=columns)
        order = np.argsort(_ids(whole.column("scenario_id")), kind="stable")
        batches = iter([whole.take(pa.array(order))])
    cursor = TableCursor(batches, pf.schema_arrow.empty_table(), lambda: ValueError(
        f"{path}: rows changed order while being read"))
    while (table := cursor.next_chunk(chunk_scenarios)) is not None:
        yield table


def _rows(path: Path, table: pa.Table) -> Av2Rows:
    """The tracks of one table of whole scenarios (module docstring's checks)."""
    sids, tids = _ids(table.column("scenario_id")), _ids(table.column("track_id"))
    prob = table.column("probability").to_numpy().astype(np.float64)
    xy = submission_trajectories(path, table, sids.tolist(), tids.tolist())  # [rows, 60, 2]
    problems: list[Problem] = []
    (codes,) = pair_codes((sids, tids))
    order = np.argsort(codes, kind="stable")  # tracks grouped, worlds in file order
    uniq, first, counts = np.unique(codes[order], return_index=True, return_counts=True)
    rows = order[first]  # the first row of each track
    g_sids, g_tids = sids[rows], tids[rows]
    s_uniq, s_inverse = np.unique(g_sids, return_inverse=True)
    k = int(counts[0]) if len(counts) else 0
    if np.any(counts != k):
        g = int(np.flatnonzero(counts != k)[0])
        raise ValueError(f"{path}: tracks with different numbers of worlds "
                         f"({sorted(set(counts.tolist()))}), e.g. scenario {g_sids[g]} track "
                         f"{g_tids[g]} has {int(counts[g])}, scenario {g_sids[0]} track "
                         f"{g_tids[0]} has {k}")
    idx = order.reshape(len(uniq), k)  # [G, K] rows of each track's worlds
    probs = prob[idx]
    trajs = xy[idx]
    # each scenario's reference: its track that comes first in the file (as read_av2 takes it)
    by_scenario = np.lexsort((rows, s_inverse))
    ref_group = by_scenario[np.searchsorted(s_inverse[by_scenario], np.arange(len(s_uniq)))]
    ref = probs[ref_group][s_inverse]
    differ = ~(probs == ref).all(1)
    for g in np.flatnonzero(differ).tolist():
        problems.append(Problem(str(g_sids[g]), str(g_tids[g]),
                                f"probabilities {probs[g].round(6).tolist()} differ from the "
                                f"scenario's {ref[g].round(6)}"))
    world = probs[ref_group]
    ok = (np.isfinite(world).all(1) & (world >= 0).all(1)
          & np.isclose(1.0, np.where(np.isfinite(world), world, 0.0).sum(1)))
    for i in np.flatnonzero(~ok).tolist():
        problems.append(Problem(str(s_uniq[i]), "*", f"probabilities "
                                f"{world[i].round(6).tolist()} are not a distribution (sum "
                                f"{world[i].sum():.6g})"))
    raise_if_any(str(path), problems)
    return Av2Rows(g_sids, g_tids, trajs, probs)


def av2_chunks(path: str | Path, chunk_scenarios: int) -> Iterator[Av2Rows]:
    """The tracks of the AV2 submission at `path`, `chunk_scenarios` whole scenarios at a time
    (ascending; module docstring). Raises `SubmissionError` / `ValueError` naming the file."""
    path = Path(path)
    pf = _open(path)
    for table in _tables(pf, path, chunk_scenarios):
        yield _rows(path, table)


__all__ = ["Av2Rows", "av2_chunks", "submission_scenario_ids"]
