"""Local scoring of a submission file against a split's ground truth (official metrics).

The protocol follows the file: ``av1`` for an AV1 h5 (focal, top-K renormalised), ``av2_multi``
for an AV2 parquet with several tracks in some scenario, else ``av2`` (single-agent); see
`trajbench.evaluation.scoring`. Like the server, it refuses a submission that misses scenarios
of the split unless ``partial=True``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from trajbench.evaluation.ground_truth import load_ground_truth
from trajbench.evaluation.scoring import PROTOCOLS, score_store
from trajbench.registry import DATASETS
from trajbench.submission.expected import dataset_scenarios
from trajbench.submission.problems import Problem, raise_if_any
from trajbench.submission.to_store import submission_format, submission_to_store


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
    partial: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """`trajbench.evaluation.scoring.score_store` of the submission at `path`, plus
    ``submission`` info.

    Raises `SubmissionError` when scenarios of the split are missing (unless `partial`) or the
    file names tracks / scenarios the split does not have.
    """
    adapter = DATASETS.get(dataset).build(**(options or {}))
    store = submission_to_store(path, dataset, split, root, options, progress=progress)
    have = set(store.scenarios().tolist())
    missing = sorted(set(dataset_scenarios(adapter, root, split)) - have)
    if not partial:
        raise_if_any(str(path), [Problem(s, "*", "scenario has no prediction") for s in missing])
    protocol = protocol or default_protocol(path, store.scenario_ids)
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    truth, failures = load_ground_truth(adapter, Path(root), split,
                                        scenario_ids=sorted(have), progress=progress)
    result = score_store(store, truth, protocol=protocol)
    result["ground_truth_failures"] = failures
    result["submission"] = {"path": str(path), "format": submission_format(path),
                            "scenarios": len(have), "tracks": len(store),
                            "missing_scenarios": missing}
    return result
