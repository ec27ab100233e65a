"""Which store rows make a submission, and everything the server or scorer would reject.

`plan_submission` picks the rows and collects **all** problems before raising one
`SubmissionError` (first `MAX_SHOWN` listed, plus the count):

* single-agent (``av2`` and ``av1``): the FOCAL row of every scenario, with its own
  probabilities;
* multi-world (``av2`` only): every scored track (FOCAL + SCORED), all carrying the **focal
  track's probabilities** as the scenario's world probabilities (as
  `trajbench.evaluation.scoring` scores them); rows whose own probabilities differ are counted
  in the notes.

The tracks come from the dataset when `expected` is given (`expected_tracks`: missing and extra
scenarios, missing scored tracks, a store focal that is not the dataset's), else from the store's
categories. Every submitted row must have ``num_modes`` (6) modes of ``horizon`` steps (AV2 60,
AV1 30) with finite coordinates; the probabilities must be finite, >= 0 and sum to 1 within
av2's own test, ``np.isclose(1, sum)`` (``|sum - 1| <= 1e-8 + 1e-5 * sum``), or, with
``renormalize`` (the writer then divides them by their sum), have a positive sum. AV1 scenario
ids must be integers (the h5 stores them as numbers).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from trajbench.evaluation.store import PredictionStore
from trajbench.scene import TrackCategory
from trajbench.submission.expected import ExpectedTracks
from trajbench.submission.problems import MAX_SHOWN, Problem, raise_if_any

FORMATS = ("av2", "av1")
#: future steps the challenges score (AV2: 60 at 10 Hz; AV1: 30 at 10 Hz)
HORIZON = {"av2": 60, "av1": 30}
#: modes (worlds) the challenges score
NUM_MODES = 6


@dataclass(frozen=True)
class SubmissionPlan:
    """Store rows of a submission: ``rows [N]`` (grouped by scenario, store order) and
    ``prob_rows [N]``, the row whose probabilities each carries (itself, or its scenario's focal
    row for multi-world); ``notes`` are warnings that do not block the submission;
    ``own_probs_replaced``: multi-world rows whose own probabilities differed from the focal's."""

    fmt: str
    multi_world: bool
    rows: np.ndarray
    prob_rows: np.ndarray
    notes: list[str] = field(default_factory=list)
    own_probs_replaced: int = 0


def _first_bad(traj: np.ndarray) -> str:
    mode, step, _ = np.argwhere(~np.isfinite(traj))[0]
    return f"non-finite coordinates (first at mode {mode}, step {step})"


def _select(store: PredictionStore, multi_world: bool, expected: ExpectedTracks | None,
            problems: list[Problem]) -> tuple[list[int], list[int]]:
    sids, tids, cats = store.scenario_ids, store.track_ids, store.categories
    index = {(s, t): i for i, (s, t) in enumerate(zip(sids.tolist(), tids.tolist(),
                                                      strict=True))}
    focal_row: dict[str, int] = {}
    for r in np.flatnonzero(cats == TrackCategory.FOCAL).tolist():
        if sids[r] in focal_row:
            problems.append(Problem(sids[r], tids[r], "a second FOCAL row in the store (also "
                                                     f"track {tids[focal_row[sids[r]]]})"))
        focal_row.setdefault(str(sids[r]), r)
    have = set(np.unique(sids).tolist())
    rows: list[int] = []
    prob_rows: list[int] = []
    if expected is None:
        scored = cats >= TrackCategory.SCORED
        by_scenario: dict[str, list[int]] = {}
        for r in np.flatnonzero(scored).tolist():
            by_scenario.setdefault(str(sids[r]), []).append(r)
        for sid in sorted(have):
            f = focal_row.get(sid)
            if f is None:
                problems.append(Problem(sid, "*", "no FOCAL row in the store"))
                continue
            chosen = by_scenario[sid] if multi_world else [f]
            rows += chosen
            prob_rows += [f if multi_world else r for r in chosen]
        return rows, prob_rows
    wanted = set(expected.tracks)
    for sid in sorted(wanted - have):
        problems.append(Problem(sid, expected.focal[sid], "scenario has no prediction"))
    for sid in sorted(have - wanted):
        problems.append(Problem(sid, "*", f"not a scenario of the {expected.split} split"))
    for sid in sorted(wanted & have):
        focal = expected.focal[sid]
        f = focal_row.get(sid)
        if f is not None and tids[f] != focal:
            problems.append(Problem(sid, tids[f], f"FOCAL in the store, but the dataset's focal "
                                                  f"track is {focal}"))
        tracks = list(expected.tracks[sid]) if multi_world else [focal]
        chosen = []
        for tid in tracks:
            row = index.get((sid, tid))
            if row is None:
                what = "focal" if tid == focal else "scored"
                problems.append(Problem(sid, tid, f"{what} track has no prediction"))
            else:
                chosen.append(row)
        if len(chosen) == len(tracks):  # the focal row is among them
            rows += chosen
            prob_rows += [index[(sid, focal)]] * len(chosen)
    return rows, prob_rows


def _check_rows(store: PredictionStore, fmt: str, rows: np.ndarray, num_modes: int,
                horizon: int, problems: list[Problem]) -> None:
    sids, tids = store.scenario_ids, store.track_ids
    k, t = store.num_modes, store.num_steps
    for r in rows.tolist():
        if k != num_modes:
            problems.append(Problem(sids[r], tids[r], f"{k} modes, the {fmt} challenge takes "
                                                      f"{num_modes}"))
        if t != horizon:
            problems.append(Problem(sids[r], tids[r], f"{t} future steps, the {fmt} challenge "
                                                      f"scores {horizon}"))
    finite = (np.isfinite(store.trajs[rows]).reshape(len(rows), -1).all(1) if len(rows)
              else np.ones(0, dtype=bool))
    for r in rows[~finite].tolist():
        problems.append(Problem(sids[r], tids[r], _first_bad(store.trajs[r])))
    if fmt == "av1":
        for sid in np.unique(sids[rows]).tolist():
            if not sid.isdigit():
                problems.append(Problem(sid, "*", "AV1 sequence ids must be integers"))


def _check_probs(store: PredictionStore, prob_rows: np.ndarray, multi_world: bool,
                 problems: list[Problem], renormalize: bool = False) -> None:
    what = "world probabilities (the focal track's)" if multi_world else "probabilities"
    for r in np.unique(prob_rows).tolist():
        p = store.probs[r]
        sid, tid = store.scenario_ids[r], store.track_ids[r]
        if not np.all(np.isfinite(p)):
            problems.append(Problem(sid, tid, f"non-finite {what}"))
        elif np.any(p < 0):
            problems.append(Problem(sid, tid, f"negative {what} {p.min():.6g}"))
        elif renormalize and not p.sum() > 0:
            problems.append(Problem(sid, tid, f"{what} are all zero (--renormalize needs a "
                                              f"positive sum)"))
        elif not renormalize and not np.isclose(1.0, p.sum()):
            problems.append(Problem(sid, tid, f"{what} sum to {p.sum():.6g}, not 1 "
                                              f"(--renormalize divides them by their sum)"))


def plan_submission(
    store: PredictionStore,
    fmt: str = "av2",
    multi_world: bool = False,
    expected: ExpectedTracks | None = None,
    num_modes: int = NUM_MODES,
    horizon: int | None = None,
    source: str = "prediction store",
    max_shown: int = MAX_SHOWN,
    renormalize: bool = False,
) -> SubmissionPlan:
    """The rows of `store` to submit; `SubmissionError` listing every problem (module docs).

    `renormalize`: accept probabilities of any positive sum (the writer normalises them)."""
    problems: list[Problem] = []
    plan = collect_plan(store, fmt, multi_world, expected, problems, num_modes, horizon,
                        renormalize)
    if not len(plan.rows) and not problems:
        problems.append(Problem("*", "*", "nothing to submit (no FOCAL rows)"))
    raise_if_any(source, problems, max_shown)
    return plan


def collect_plan(
    store: PredictionStore,
    fmt: str,
    multi_world: bool,
    expected: ExpectedTracks | None,
    problems: list[Problem],
    num_modes: int = NUM_MODES,
    horizon: int | None = None,
    renormalize: bool = False,
) -> SubmissionPlan:
    """`plan_submission` that appends its problems to `problems` instead of raising (one chunk
    of a store at a time: `trajbench.submission.write_submission`)."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    if multi_world and fmt != "av2":
        raise ValueError("multi-world submissions exist for av2 only")
    rows_l, prob_l = _select(store, multi_world, expected, problems)
    rows, prob_rows = np.asarray(rows_l, np.int64), np.asarray(prob_l, np.int64)
    _check_rows(store, fmt, rows, num_modes, horizon or HORIZON[fmt], problems)
    _check_probs(store, prob_rows, multi_world, problems, renormalize)
    differ = 0
    if multi_world and len(rows) and not problems:
        own = store.probs[rows]
        differ = int((~np.isclose(own, store.probs[prob_rows]).all(1)).sum())
    return SubmissionPlan(fmt, multi_world, rows, prob_rows, own_probability_notes(differ,
                                                                                   len(rows)),
                          differ)


def own_probability_notes(differ: int, rows: int) -> list[str]:
    """The multi-world note on scored tracks whose own probabilities were replaced."""
    if not differ:
        return []
    return [f"{differ} of {rows} scored tracks had their own probabilities; they carry their "
            f"scenario's focal-track probabilities"]
