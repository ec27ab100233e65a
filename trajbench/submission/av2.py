"""AV2 challenge parquet, checked by av2's own `ChallengeSubmission` and written in its layout.

The file (av2 0.3.6, ``av2.datasets.motion_forecasting.eval.submission``) has one row per
(scenario, track, world) with ``scenario_id``, ``track_id``, ``probability`` and the 60 city-frame
``predicted_trajectory_x`` / ``_y``; the probability vector is per scenario, shared by its tracks.

`Av2SubmissionWriter` writes it chunk by chunk (memory bounded by a chunk, whatever the split):
each chunk's predictions go through ``ChallengeSubmission(predictions=...)`` (av2's checks) and
are appended as a Parquet row group with the columns, types and row order that av2's own
``to_parquet`` writes (strings, float64 probability, float64 lists; scenario, then track, then
world, in the order given); av2's ``from_parquet`` reads the result (tested against av2's writer).

* Single-agent: the focal track only, with its own 6 probabilities. With one track per scenario
  the file is also what the pre-0.3 (per-track probability) writer produces.
* Multi-world: every scored track, each carrying the focal track's probabilities.

**Tied probabilities.** ``ChallengeSubmission.from_parquet`` sorts all rows by probability with
pandas' default (unstable) sort and regroups them per track, so worlds of *equal* probability
can come back in a different order for different tracks: a multi-world submission with ties is
then scored with mismatched worlds (reproduced with av2 0.3.6). `write_av2` notes such scenarios;
``break_ties=True`` adds ``TIE_EPS * (K - 1 - rank)`` to each tied vector (rank = stable
descending order) and renormalises, which keeps the order and changes scores by ~1e-9.
`read_av2` reads the rows in file order instead, and so never mismatches worlds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from av2.datasets.motion_forecasting.eval.submission import (
    SUBMISSION_COL_NAMES,
    ChallengeSubmission,
)

from trajbench.evaluation.store import PredictionStore
from trajbench.io import AtomicParquetWriter
from trajbench.submission.check import HORIZON, SubmissionPlan
from trajbench.submission.problems import Problem, raise_if_any

#: size of the tie-breaking offsets (see the module docstring)
TIE_EPS = 1e-9

#: scenario id -> (world probabilities [K], {track id: [K, 60, 2] city frame})
Predictions = dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]


def has_ties(probs: np.ndarray) -> bool:
    """True when some of the ``[K]`` probabilities are equal."""
    return len(np.unique(probs)) < len(probs)


def break_ties(probs: np.ndarray, eps: float = TIE_EPS) -> np.ndarray:
    """``[K]`` probabilities with ties broken by order of appearance, summing to 1."""
    if not has_ties(probs):
        return probs
    rank = np.empty(len(probs), dtype=np.int64)
    rank[np.argsort(-probs, kind="stable")] = np.arange(len(probs))
    out = probs + eps * (len(probs) - 1 - rank)
    return out / out.sum()


def challenge_predictions(store: PredictionStore, plan: SubmissionPlan,
                          tie_break: bool = False) -> tuple[Predictions, int]:
    """The `ChallengeSubmission` mapping of a plan's rows, and the number of tied scenarios."""
    preds: Predictions = {}
    ties = 0
    for r, pr in zip(plan.rows.tolist(), plan.prob_rows.tolist(), strict=True):
        sid = str(store.scenario_ids[r])
        if sid not in preds:
            p = np.array(store.probs[pr], dtype=np.float64)
            ties += has_ties(p)
            preds[sid] = (break_ties(p) if tie_break else p, {})
        preds[sid][1][str(store.track_ids[r])] = np.array(store.trajs[r], dtype=np.float64)
    return preds, ties


#: the columns of av2's ``ChallengeSubmission.to_parquet`` (pandas via pyarrow), in its types
AV2_SCHEMA = pa.schema([("scenario_id", pa.large_string()), ("track_id", pa.large_string()),
                        ("probability", pa.float64()),
                        ("predicted_trajectory_x", pa.list_(pa.float64())),
                        ("predicted_trajectory_y", pa.list_(pa.float64()))])


def _submission_table(preds: Predictions) -> pa.Table:
    """The rows of `preds` in av2's ``to_parquet`` order (scenario, track, world)."""
    sids: list[str] = []
    tids: list[str] = []
    probs: list[np.ndarray] = []
    xy: list[np.ndarray] = []
    for sid, (p, tracks) in preds.items():
        for tid, trajs in tracks.items():
            sids += [sid] * len(trajs)
            tids += [tid] * len(trajs)
            probs.append(np.asarray(p, dtype=np.float64))
            xy.append(np.asarray(trajs, dtype=np.float64))
    if not xy:
        return AV2_SCHEMA.empty_table()
    coords = np.concatenate(xy)  # [rows, 60, 2]
    steps = coords.shape[1]
    offsets = pa.array(np.arange(0, len(coords) * steps + 1, steps, dtype=np.int32))

    def lists(values: np.ndarray) -> pa.ListArray:
        return pa.ListArray.from_arrays(offsets, pa.array(np.ascontiguousarray(values).reshape(-1)))

    return pa.table([pa.array(sids, pa.large_string()), pa.array(tids, pa.large_string()),
                     pa.array(np.concatenate(probs)), lists(coords[..., 0]),
                     lists(coords[..., 1])], schema=AV2_SCHEMA)


class Av2SubmissionWriter:
    """Writes an AV2 challenge parquet chunk by chunk (module docstring), atomically: `append`
    each chunk's store and plan, then `close` (or `abort`, which leaves any old file alone)."""

    def __init__(self, out: str | Path, tie_break: bool = False) -> None:
        self.path = Path(out)
        self.tie_break = tie_break
        self.ties = 0
        self._file = AtomicParquetWriter(self.path, AV2_SCHEMA)

    def append(self, store: PredictionStore, plan: SubmissionPlan) -> None:
        preds, ties = challenge_predictions(store, plan, self.tie_break)
        ChallengeSubmission(predictions=preds)  # av2's own checks, once more
        self.ties += ties
        table = _submission_table(preds)
        if len(table):
            self._file.write_table(table)

    def close(self) -> Path:
        return self._file.close()

    def abort(self) -> None:
        self._file.abort()


def tie_notes(ties: int, multi_world: bool, tie_break: bool) -> list[str]:
    """The note on tied world probabilities (multi-world only: single-agent rows are alone)."""
    if not ties or not multi_world:
        return []
    how = ("broken by +1e-9 offsets" if tie_break else
           "av2's from_parquet may pair such worlds differently across tracks; pass "
           "--break-ties to avoid it")
    return [f"{ties} scenario(s) have tied world probabilities ({how})"]


def write_av2(store: PredictionStore, plan: SubmissionPlan, out: str | Path,
              tie_break: bool = False) -> list[str]:
    """Write the plan's rows as an AV2 challenge parquet at `out` (atomic); returns notes."""
    writer = Av2SubmissionWriter(out, tie_break)
    try:
        writer.append(store, plan)
    except BaseException:
        writer.abort()
        raise
    writer.close()
    return list(plan.notes) + tie_notes(writer.ties, plan.multi_world, tie_break)


def submission_trajectories(path: Path, table: pa.Table, sids: list, tids: list) -> np.ndarray:
    """``[rows, 60, 2]`` float64 city-frame trajectories of an AV2 submission table; a row
    whose x or y list is not 60 steps long is a `SubmissionError` naming scenario and track
    (`sids` / `tids`: the table's ids, for the message)."""
    steps = HORIZON["av2"]
    coords = []
    bad = np.zeros(len(sids), dtype=bool)
    for name in ("predicted_trajectory_x", "predicted_trajectory_y"):
        col = table.column(name).combine_chunks()
        lens = pc.fill_null(pc.list_value_length(col), 0).to_numpy(zero_copy_only=False)
        bad |= lens != steps
        coords.append(col)
    problems = [Problem(str(s), str(t), f"trajectories must have {steps} steps")
                for s, t in dict.fromkeys((sids[i], tids[i]) for i in np.flatnonzero(bad).tolist())]
    raise_if_any(str(path), problems)
    return np.stack([c.flatten().to_numpy(zero_copy_only=False).astype(np.float64).reshape(
        len(sids), steps) for c in coords], axis=-1)


def read_av2(path: str | Path) -> Predictions:
    """Read an AV2 challenge parquet **in file row order** (worlds as written).

    Checks what `ChallengeSubmission` checks (trajectories ``[K, 60, 2]``, probabilities summing
    to 1) plus the columns and the same probabilities (so the same K) for every track of a
    scenario. Raises `SubmissionError` naming scenario and track.
    """
    path = Path(path)
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise ValueError(f"{path}: not a readable parquet file ({exc})") from exc
    missing = [c for c in SUBMISSION_COL_NAMES if c not in table.column_names]
    if missing:
        raise ValueError(f"{path}: not an AV2 submission (no column {', '.join(missing)})")
    sids = table.column("scenario_id").to_pylist()
    tids = table.column("track_id").to_pylist()
    probs = table.column("probability").to_numpy().astype(np.float64)
    xy = submission_trajectories(path, table, sids, tids)  # [rows, 60, 2]
    problems: list[Problem] = []
    groups: dict[str, dict[str, list[int]]] = {}
    for i, (s, t) in enumerate(zip(sids, tids, strict=True)):
        groups.setdefault(str(s), {}).setdefault(str(t), []).append(i)
    out: Predictions = {}
    for sid, tracks in groups.items():
        world_p: np.ndarray | None = None
        trajs: dict[str, np.ndarray] = {}
        for tid, idx in tracks.items():
            p = probs[idx]
            if world_p is None:
                world_p = p
            elif len(p) != len(world_p) or not np.array_equal(p, world_p):
                problems.append(Problem(sid, tid, f"probabilities {p.round(6).tolist()} differ "
                                                  f"from the scenario's {world_p.round(6)}"))
                continue
            trajs[tid] = xy[idx]
        assert world_p is not None
        if not np.all(np.isfinite(world_p)) or np.any(world_p < 0) or not np.isclose(
                1.0, world_p.sum()):
            problems.append(Problem(sid, "*", f"probabilities {world_p.round(6).tolist()} are "
                                              f"not a distribution (sum {world_p.sum():.6g})"))
        out[sid] = (world_p, trajs)
    raise_if_any(str(path), problems)
    return out
