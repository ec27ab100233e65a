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
from trajbench.evaluation.store_files import CHUNK_SCENARIOS, StoreWriter
from trajbench.registry import DATASETS
from trajbench.scene import TrackCategory
from trajbench.submission.av1 import read_av1
from trajbench.submission.av2 import read_av2
from trajbench.submission.av2_chunks import Av2Rows, av2_chunks, submission_scenario_ids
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


def submission_store_file(
    path: str | Path,
    dataset: str,
    split: str,
    out: str | Path,
    adapter: Any,
    root: str | Path,
    known: set[str],
    progress: bool = True,
    chunk_scenarios: int = CHUNK_SCENARIOS,
) -> tuple[Path, int, bool]:
    """The submission at `path` written as a store file at `out` (float64, exact), with the
    categories of the split's scored tracks for its scenarios that are in `known` (the split's
    scenario ids; a track that is not scored there is a `SubmissionError`) and guessed ones for
    the others (module docstring). AV2 files are converted chunk by chunk (`av2_chunks`), so
    memory does not grow with the file; AV1 files are read whole. Returns ``(out, tracks,
    several tracks in some scenario)``."""
    path, out = Path(path), Path(out)
    fmt = submission_format(path)
    provenance = Provenance(dataset, split, "submission",
                            extra={"submission": str(path), "format": fmt})
    if fmt == "av1":
        inside = set(submission_scenarios(path)) <= known
        store = submission_to_store(path, dataset, split, root if inside else None,
                                    progress=progress)
        if not inside:
            store = relabel(path, store, adapter, root, split, dataset, known, progress)
        store.write(out, "float64")
        return out, len(store), False
    ids = submission_scenario_ids(path)
    inside_ids = sorted(set(ids.tolist()) & known)
    expected = (expected_tracks(adapter, root, split, inside_ids, dataset, progress=progress)
                if inside_ids else None)
    problems: list[Problem] = []
    tracks, several = 0, False
    writer: StoreWriter | None = None
    try:
        for rows in av2_chunks(path, chunk_scenarios):
            cats, keep = _av2_categories(rows, expected, split, problems)
            several |= len(np.unique(rows.scenario_ids)) < len(rows.scenario_ids)
            if problems:
                continue  # refused below, after every chunk was checked
            part = PredictionStore(rows.scenario_ids[keep], rows.track_ids[keep], cats[keep],
                                   rows.trajs[keep], rows.probs[keep], provenance)
            if writer is None:
                writer = StoreWriter(out, provenance, part.num_modes, part.num_steps, "float64")
            writer.append(part)
            tracks += len(part)
        raise_if_any(str(path), problems)
        if writer is None:
            raise ValueError(f"{path}: the submission holds no predictions")
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    writer.close()
    return out, tracks, several


def _av2_categories(rows: Av2Rows, expected: ExpectedTracks | None, split: str,
                    problems: list[Problem]) -> tuple[np.ndarray, np.ndarray]:
    """``(categories [G] int8, keep [G] bool)`` of one chunk's tracks: the split's for its
    scenarios (a track it does not score is a problem), else FOCAL for a scenario's only track
    and SCORED for several."""
    _, inverse, counts = np.unique(rows.scenario_ids, return_inverse=True, return_counts=True)
    guessed = np.where(counts[inverse] == 1, int(TrackCategory.FOCAL),
                       int(TrackCategory.SCORED)).astype(np.int8)
    cats = guessed.copy()
    keep = np.ones(len(cats), dtype=bool)
    if expected is None:
        return cats, keep
    for g, (sid, tid) in enumerate(zip(rows.scenario_ids.tolist(), rows.track_ids.tolist(),
                                       strict=True)):
        scored = expected.tracks.get(sid)
        if scored is None:
            continue  # not a scenario of the split: guessed
        if tid in scored:
            cats[g] = scored[tid]
        else:
            problems.append(Problem(sid, tid, f"not a scored track of {split}"))
            keep[g] = False
    return cats, keep


def relabel(path: str | Path, store: PredictionStore, adapter: Any, root: str | Path,
            split: str, dataset: str, known: set[str], progress: bool) -> PredictionStore:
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
