"""Local scoring of a submission file against a split's ground truth (official metrics).

The protocol follows the file: ``av1`` for an AV1 h5 (focal, top-K renormalised), ``av2_multi``
for an AV2 parquet with several tracks in some scenario, else ``av2`` (single-agent); see
`trajbench.evaluation.scoring`. The file is converted into a temporary store file (an AV2 file
chunk by chunk, `trajbench.submission.av2_chunks`) and scored by
`trajbench.evaluation.scoring.score_split`, exactly as ``trajbench score --predictions`` scores
a store, in memory that does not grow with the split: a split scenario without predictions, a
file scenario that is not in the split or a scored track without a prediction is a
`CoverageError`, unless ``allow_partial=True``.
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from trajbench.evaluation.scoring import score_split
from trajbench.evaluation.store_files import StoreReader
from trajbench.registry import DATASETS
from trajbench.submission.expected import dataset_scenarios
from trajbench.submission.to_store import submission_format, submission_store_file


def default_protocol(path: str | Path, scenario_ids: np.ndarray) -> str:
    """``av1`` (h5), ``av2_multi`` (some scenario has several tracks) or ``av2``."""
    if submission_format(path) == "av1":
        return "av1"
    return "av2_multi" if len(np.unique(scenario_ids)) < len(scenario_ids) else "av2"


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
    with tempfile.TemporaryDirectory(prefix="trajbench-submission-") as tmp:
        # the file as a store (chunk by chunk for AV2), then scored as a store is, streamed
        store_file, tracks, several = submission_store_file(
            path, dataset, split, Path(tmp) / "submission.parquet", adapter, root, known,
            progress=progress)
        fmt = submission_format(path)
        protocol = protocol or ("av1" if fmt == "av1" else "av2_multi" if several else "av2")
        result = score_split(StoreReader(store_file), adapter, root, split, protocol,
                             allow_partial=allow_partial, source=str(path), progress=progress,
                             renormalize=renormalize)
    cov = result["coverage"]
    result["submission"] = {"path": str(path), "format": fmt,
                            "scenarios": cov["store_scenarios"], "tracks": tracks,
                            "missing_scenarios": cov["missing_scenarios"],
                            "extra_scenarios": cov["extra_scenarios"]}
    return result
