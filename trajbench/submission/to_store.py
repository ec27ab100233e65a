"""A submission file back into a `PredictionStore` (city frame), for local scoring.

AV2 parquet (`read_av2`, file row order) and AV1 h5 (`read_av1`). With the dataset (``root``)
each track gets its category (FOCAL / SCORED) and a track that is not scored in the split is an
error; AV1 files hold no track ids, so the focal track id comes from the dataset. Without the
dataset, an AV2 scenario with one track gets FOCAL and one with several gets SCORED for all
(the focal track is unknown), and AV1 rows get the track id ``"focal"``. An AV1 file without
a probability column gets uniform probabilities (the server then takes the first K modes, as
the stable top-K of equal probabilities does).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.registry import DATASETS
from trajbench.scene import TrackCategory
from trajbench.submission.av1 import read_av1
from trajbench.submission.av2 import read_av2
from trajbench.submission.expected import ExpectedTracks, expected_tracks
from trajbench.submission.problems import Problem, raise_if_any

AV1_SUFFIXES = (".h5", ".hdf5")


def submission_format(path: str | Path) -> str:
    """``"av1"`` for ``.h5`` / ``.hdf5`` files, else ``"av2"`` (parquet)."""
    return "av1" if Path(path).suffix.lower() in AV1_SUFFIXES else "av2"


def _rows_av2(path: Path, expected: ExpectedTracks | None) -> tuple[list, list[Problem]]:
    rows: list = []
    problems: list[Problem] = []
    for sid, (probs, tracks) in sorted(read_av2(path).items()):
        scored = {} if expected is None else expected.tracks.get(sid, {})
        for tid, trajs in tracks.items():
            if expected is None:
                cat = int(TrackCategory.FOCAL if len(tracks) == 1 else TrackCategory.SCORED)
            elif tid not in scored:
                problems.append(Problem(sid, tid, f"not a scored track of {expected.split}"))
                continue
            else:
                cat = scored[tid]
            rows.append((sid, tid, cat, trajs, probs))
    return rows, problems


def _rows_av1(path: Path, expected: ExpectedTracks | None) -> list:
    rows = []
    for seq, (trajs, probs) in sorted(read_av1(path).items()):
        sid = str(seq)
        tid = "focal" if expected is None else expected.focal[sid]
        if np.isnan(probs).all():
            probs = np.full(len(probs), 1.0 / len(probs))
        rows.append((sid, tid, int(TrackCategory.FOCAL), trajs, probs))
    return rows


def submission_scenarios(path: str | Path) -> list[str]:
    """Sorted scenario ids of a submission file."""
    if submission_format(path) == "av1":
        return sorted(str(s) for s in read_av1(path))
    return sorted(read_av2(path))


def submission_to_store(
    path: str | Path,
    dataset: str,
    split: str,
    root: str | Path | None = None,
    options: dict[str, Any] | None = None,
    progress: bool = True,
) -> PredictionStore:
    """The rows of the submission at `path` as a store (dataset `dataset`, split `split`).

    `root` (the dataset root) names the categories and, for AV1, the focal track ids; the
    submission's scenarios must then all be in the split (`SubmissionError` otherwise).
    """
    path = Path(path)
    fmt = submission_format(path)
    expected = None
    if root is not None:
        adapter = DATASETS.get(dataset).build(**(options or {}))
        expected = expected_tracks(adapter, root, split, submission_scenarios(path), dataset,
                                   progress=progress)
    problems: list[Problem] = []
    if fmt == "av2":
        rows, problems = _rows_av2(path, expected)
    else:
        rows = _rows_av1(path, expected)
    raise_if_any(str(path), problems)
    if not rows:
        raise ValueError(f"{path}: the submission holds no predictions")
    shapes = {r[3].shape for r in rows}
    if len(shapes) != 1:
        raise ValueError(f"{path}: tracks with different [K, T, 2] shapes {sorted(shapes)}")
    provenance = Provenance(dataset, split, "submission",
                            extra={"submission": str(path), "format": fmt})
    return PredictionStore(
        np.array([r[0] for r in rows], dtype=str), np.array([r[1] for r in rows], dtype=str),
        np.array([r[2] for r in rows], dtype=np.int8), np.stack([r[3] for r in rows]),
        np.stack([r[4] for r in rows]).astype(np.float64), provenance)
