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

from trajbench.evaluation.store import PredictionStore
from trajbench.submission.av1 import dgfnet_prob_edit, read_av1, write_av1
from trajbench.submission.av2 import break_ties, read_av2, write_av2
from trajbench.submission.check import (
    FORMATS,
    HORIZON,
    NUM_MODES,
    SubmissionPlan,
    plan_submission,
)
from trajbench.submission.expected import (
    ExpectedTracks,
    dataset_scenarios,
    expected_tracks,
)
from trajbench.submission.problems import MAX_SHOWN, Problem, SubmissionError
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
    store: PredictionStore,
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
) -> SubmissionReport:
    """Validate `store` and write its submission to `out` (see the module docstring).

    Args:
        expected: the split's scored tracks (`expected_tracks`); without it the store's own
            scenarios and categories define what is submitted.
        tie_break: av2 only, break tied world probabilities (`submission.av2`).
        prob_edit: av1 only, apply `dgfnet_prob_edit` to every focal probability vector.
        renormalize: divide every submitted probability vector by its sum (before `prob_edit`).
    """
    if tie_break and fmt != "av2":
        raise ValueError("tie_break applies to av2 submissions only")
    if prob_edit and fmt != "av1":
        raise ValueError("prob_edit applies to av1 submissions only")
    if fmt in FORMATS and submission_format(out) != fmt:
        raise ValueError(f"{out}: an {fmt} submission must be named "
                         f"{'*.h5' if fmt == 'av1' else '*.parquet'} (the readers go by suffix)")
    plan = plan_submission(store, fmt, multi_world, expected, num_modes=num_modes,
                           source=source, max_shown=max_shown, renormalize=renormalize)
    renorm_notes: list[str] = []
    if renormalize:
        store, changed = _renormalized(store, plan.prob_rows)
        renorm_notes.append(f"--renormalize: probabilities divided by their sum ({changed} "
                            f"vector(s) did not sum to 1)")
    if fmt == "av2":
        notes = write_av2(store, plan, out, tie_break)
    else:
        notes = write_av1(store, plan, out, prob_edit)
    scenarios = len(set(store.scenario_ids[plan.rows].tolist()))
    return SubmissionReport(Path(out), fmt, multi_world, scenarios, len(plan.rows),
                            store.num_modes, renorm_notes + notes)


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
