"""Local scoring of a submission file against a split's ground truth (official metrics).

The protocol follows the file: ``av1`` for an AV1 h5 (focal, top-K renormalised), ``av2_multi``
for an AV2 parquet with several tracks in some scenario, else ``av2`` (single-agent); see
`trajbench.evaluation.scoring`. The file is read into a store and scored by
`trajbench.evaluation.scoring.score_split`, exactly as ``trajbench score --predictions`` scores
a store: a split scenario without predictions, a file scenario that is not in the split or a
scored track without a prediction is a `CoverageError`, unless ``allow_partial=True``.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from trajbench.adapter import DatasetAdapter
from trajbench.evaluation.scoring import score_split
from trajbench.evaluation.store import PredictionStore
from trajbench.registry import DATASETS
from trajbench.scene import TrackCategory
from trajbench.submission.expected import dataset_scenarios, expected_tracks
from trajbench.submission.problems import Problem, raise_if_any
from trajbench.submission.to_store import (
    submission_format,
    submission_scenarios,
    submission_to_store,
)


def default_protocol(path: str | Path, scenario_ids: np.ndarray) -> str:
    """``av1`` (h5), ``av2_multi`` (some scenario has several tracks) or ``av2``."""
    if submission_format(path) == "av1":
        return "av1"
    return "av2_multi" if len(np.unique(scenario_ids)) < len(scenario_ids) else "av2"


def _relabel(path: str | Path, store: PredictionStore, adapter: DatasetAdapter,
             root: str | Path, split: str, dataset: str, known: set[str],
             progress: bool) -> PredictionStore:
    """A store read without the dataset, with the split's categories (and AV1 focal ids) on the
    rows of its scenarios; rows of other scenarios keep their guessed labels."""
    inside = sorted(set(store.scenarios().tolist()) & known)
    if not inside:
        return store
    expected = expected_tracks(adapter, root, split, inside, dataset, progress=progress)
    tids, cats = store.track_ids.astype(object), store.categories.copy()
    problems: list[Problem] = []
    av1 = submission_format(path) == "av1"
    for r in np.flatnonzero(np.isin(store.scenario_ids, inside)).tolist():
        sid, tid = str(store.scenario_ids[r]), str(tids[r])
        if av1:
            tids[r], cats[r] = expected.focal[sid], TrackCategory.FOCAL
        elif tid in expected.tracks[sid]:
            cats[r] = expected.tracks[sid][tid]
        else:
            problems.append(Problem(sid, tid, f"not a scored track of {split}"))
    raise_if_any(str(path), problems)
    return PredictionStore(store.scenario_ids, tids.astype(str), cats, store.trajs, store.probs,
                           store.provenance)


def score_submission(
    path: str | Path,
    dataset: str,
    root: str | Path,
    split: str,
    options: dict[str, Any] | None = None,
    protocol: str | None = None,
    allow_partial: bool = False,
    progress: bool = True,
    *,
    partial: bool | None = None,
    renormalize: bool = False,
) -> dict[str, Any]:
    """`trajbench.evaluation.scoring.score_split` of the submission at `path`, plus
    ``submission`` info (path, format, scenarios, tracks, missing / extra scenarios).

    Raises `CoverageError` when the file and the split differ (missing or extra scenarios,
    scored tracks without a prediction) unless `allow_partial`, `SubmissionError` for a track
    that is not scored in the split. `partial` is the deprecated name of `allow_partial`;
    `renormalize` goes to `trajbench.evaluation.scoring.score_store`.
    """
    if partial is not None:
        warnings.warn("score_submission(partial=...) is deprecated; use allow_partial=",
                      DeprecationWarning, stacklevel=2)
        allow_partial = allow_partial or partial
    adapter = DATASETS.get(dataset).build(**(options or {}))
    known = set(dataset_scenarios(adapter, root, split))
    if set(submission_scenarios(path)) <= known:
        store = submission_to_store(path, dataset, split, root, options, progress=progress)
    else:  # scenarios of another split: read the file alone, label the split's own scenarios
        store = submission_to_store(path, dataset, split, None, options, progress=progress)
        store = _relabel(path, store, adapter, root, split, dataset, known, progress)
    protocol = protocol or default_protocol(path, store.scenario_ids)
    result = score_split(store, adapter, root, split, protocol, allow_partial=allow_partial,
                         source=str(path), progress=progress, renormalize=renormalize)
    cov = result["coverage"]
    result["submission"] = {"path": str(path), "format": submission_format(path),
                            "scenarios": cov["store_scenarios"], "tracks": len(store),
                            "missing_scenarios": cov["missing_scenarios"],
                            "extra_scenarios": cov["extra_scenarios"]}
    return result
