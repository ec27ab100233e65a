"""Challenge submissions from prediction stores, and submissions back into stores.

* `write_submission(store, out, fmt, multi_world, expected)`: validate (`plan_submission`: every
  problem the server or the scorer would reject, named by scenario and track, in one
  `SubmissionError`), then write

  - ``"av2"``: the AV2 challenge parquet with av2's own `ChallengeSubmission` (`submission.av2`):
    single-agent (focal track, its own 6 probabilities) or multi-world (every scored track, the
    focal track's probabilities shared as world probabilities);
  - ``"av1"``: the AV1 EvalAI h5 of ``generate_forecasting_h5`` (`submission.av1`), focal
    track, probabilities untouched unless ``prob_edit=True`` (DGFNet's test-time edit).

  With ``renormalize`` every submitted probability vector is divided by its sum first (it must
  be finite, >= 0 and have a positive sum); without it it must sum to 1 (`plan_submission`).

* `expected_tracks(adapter, root, split)`: the split's scenarios and scored tracks, to check a
  store against (missing scenarios / tracks).
* `submission_to_store(path, dataset, split, root)`: a submission file as a `PredictionStore`,
  for `trajbench.evaluation.scoring.score_store` (``trajbench score-submission``).

All coordinates are in the city frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from trajbench.evaluation.store import PredictionStore
from trajbench.evaluation.store_files import CHUNK_SCENARIOS, StoreReader, open_store
from trajbench.submission.av1 import dgfnet_prob_edit, read_av1, write_av1
from trajbench.submission.av2 import Av2SubmissionWriter, break_ties, read_av2, tie_notes, write_av2
from trajbench.submission.check import (
    FORMATS,
    HORIZON,
    NUM_MODES,
    SubmissionPlan,
    collect_plan,
    own_probability_notes,
    plan_submission,
)
from trajbench.submission.expected import (
    ExpectedTracks,
    dataset_scenarios,
    expected_tracks,
)
from trajbench.submission.problems import MAX_SHOWN, Problem, SubmissionError, raise_if_any
from trajbench.submission.to_store import (
    submission_format,
    submission_scenarios,
    submission_to_store,
)


@dataclass(frozen=True)
class SubmissionReport:
    """What `write_submission` wrote."""

    path: Path
    fmt: str
    multi_world: bool
    num_scenarios: int
    num_tracks: int
    num_modes: int
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        kind = "multi-world" if self.multi_world else "single-agent"
        lines = [f"wrote {self.path}: {self.fmt} {kind} submission, {self.num_scenarios} "
                 f"scenarios, {self.num_tracks} tracks, {self.num_modes} modes"]
        return "\n".join(lines + [f"note: {n}" for n in self.notes])


def write_submission(
    store: PredictionStore | StoreReader,
    out: str | Path,
    fmt: str = "av2",
    multi_world: bool = False,
    expected: ExpectedTracks | None = None,
    *,
    tie_break: bool = False,
    prob_edit: bool = False,
    num_modes: int = NUM_MODES,
    max_shown: int = MAX_SHOWN,
    source: str = "prediction store",
    renormalize: bool = False,
    chunk_scenarios: int = CHUNK_SCENARIOS,
    progress: bool = False,
) -> SubmissionReport:
    """Validate `store` (in memory or a `StoreReader`) and write its submission to `out` (see
    the module docstring), `chunk_scenarios` scenarios at a time: each chunk is planned
    (`collect_plan`) and, for av2, appended to the file at once (`Av2SubmissionWriter`), so
    memory does not grow with the split; av1 keeps the submitted focal rows only and writes the
    h5 at the end. Every problem of every chunk is collected; if there is any, nothing is
    written and one `SubmissionError` lists them.

    Args:
        expected: the split's scored tracks (`expected_tracks`); without it the store's own
            scenarios and categories define what is submitted.
        tie_break: av2 only, break tied world probabilities (`submission.av2`).
        prob_edit: av1 only, apply `dgfnet_prob_edit` to every focal probability vector.
        renormalize: divide every submitted probability vector by its sum (before `prob_edit`).
        progress: a progress bar over the scenarios.
    """
    if tie_break and fmt != "av2":
        raise ValueError("tie_break applies to av2 submissions only")
    if prob_edit and fmt != "av1":
        raise ValueError("prob_edit applies to av1 submissions only")
    if fmt in FORMATS and submission_format(out) != fmt:
        raise ValueError(f"{out}: an {fmt} submission must be named "
                         f"{'*.h5' if fmt == 'av1' else '*.parquet'} (the readers go by suffix)")
    if multi_world and fmt != "av2":
        raise ValueError("multi-world submissions exist for av2 only")
    src = open_store(store)
    have = src.scenarios()
    problems: list[Problem] = []
    if expected is not None:
        problems += [Problem(sid, expected.focal[sid], "scenario has no prediction")
                     for sid in sorted(set(expected.tracks) - set(have.tolist()))]
    writer = Av2SubmissionWriter(out, tie_break) if fmt == "av2" else None
    kept: list[PredictionStore] = []  # av1: the submitted focal rows
    rows = scenarios = replaced = changed = 0
    cursor = src.cursor()
    try:
        with tqdm(total=len(have), desc="submit", unit="scene", disable=not progress) as bar:
            while (chunk := cursor.next_chunk(chunk_scenarios)) is not None:
                ids = chunk.scenarios().tolist()
                bar.update(len(ids))
                plan = collect_plan(chunk, fmt, multi_world, _restricted(expected, ids),
                                    problems, num_modes, renormalize=renormalize)
                if problems:
                    continue  # refused below; the rest is still checked
                if renormalize:
                    chunk, n = _renormalized(chunk, plan.prob_rows)
                    changed += n
                rows += len(plan.rows)
                scenarios += len(np.unique(chunk.scenario_ids[plan.rows]))
                replaced += plan.own_probs_replaced
                if writer is not None:
                    writer.append(chunk, plan)
                else:
                    kept.append(_submitted(chunk, plan))
        if not rows and not problems:
            problems.append(Problem("*", "*", "nothing to submit (no FOCAL rows)"))
        raise_if_any(source, problems, max_shown)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    notes = [f"--renormalize: probabilities divided by their sum ({changed} vector(s) did not "
             f"sum to 1)"] if renormalize else []
    notes += own_probability_notes(replaced, rows)
    if writer is not None:
        writer.close()
        notes += tie_notes(writer.ties, multi_world, tie_break)
    else:
        focal = PredictionStore.concat(kept)
        plan = SubmissionPlan(fmt, False, np.arange(len(focal)), np.arange(len(focal)))
        notes += write_av1(focal, plan, out, prob_edit)
    return SubmissionReport(Path(out), fmt, multi_world, scenarios, rows, src.num_modes, notes)


def _restricted(expected: ExpectedTracks | None, scenario_ids: list[str]) -> (
        ExpectedTracks | None):
    """`expected` cut to the given scenarios (those of the split among them)."""
    if expected is None:
        return None
    return ExpectedTracks(expected.dataset, expected.split,
                          {s: expected.tracks[s] for s in scenario_ids if s in expected.tracks},
                          {s: expected.focal[s] for s in scenario_ids if s in expected.focal})


def _submitted(store: PredictionStore, plan: SubmissionPlan) -> PredictionStore:
    """The single-agent rows of `plan` (each carries its own probabilities)."""
    return store.take(plan.rows)


def _renormalized(store: PredictionStore, rows: np.ndarray) -> tuple[PredictionStore, int]:
    """`store` with the probabilities of `rows` divided by their sum, and how many of those
    rows did not sum to 1 (`np.isclose`)."""
    rows = np.unique(rows)
    probs = store.probs.copy()
    sums = probs[rows].sum(1, keepdims=True)
    probs[rows] = probs[rows] / sums
    changed = int((~np.isclose(sums[:, 0], 1.0)).sum())
    return PredictionStore(store.scenario_ids, store.track_ids, store.categories, store.trajs,
                           probs, store.provenance), changed


__all__ = [
    "FORMATS",
    "HORIZON",
    "MAX_SHOWN",
    "NUM_MODES",
    "ExpectedTracks",
    "Problem",
    "SubmissionError",
    "SubmissionPlan",
    "SubmissionReport",
    "break_ties",
    "dataset_scenarios",
    "dgfnet_prob_edit",
    "expected_tracks",
    "plan_submission",
    "read_av1",
    "read_av2",
    "submission_format",
    "submission_scenarios",
    "submission_to_store",
    "write_av1",
    "write_av2",
    "write_submission",
]
