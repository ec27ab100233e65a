"""Ground truth of a split, read by its dataset adapter, in the **city frame**.

`load_ground_truth` reads the future (the steps after the observed window) and the observed
history of the focal / scored / all tracks of a split as a `GroundTruth`: rows in the prediction
store's canonical order (scenarios ascending, tracks in the scene's order). Scenarios that fail
to load are listed (file + reason) and skipped; a broken set-up (`DatasetConfigError`) raises.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from trajbench.adapter import DatasetAdapter, DatasetConfigError
from trajbench.evaluation.store import TrackRows, canonical_order, pair_codes
from trajbench.metrics.errors import last_valid_index
from trajbench.scene import Scene, SceneError, TrackCategory

TRACKS = ("focal", "scored", "all")


@dataclass(eq=False)
class GroundTruth(TrackRows):
    """Observed history and future of the evaluated tracks, city frame, one row per track.

    ``scenario_ids [R]``, ``track_ids [R]`` (str), ``categories [R]`` int8 `TrackCategory`,
    ``object_types [R]`` (str), ``future [R, T, 2]`` float64 and ``valid [R, T]`` bool (the steps
    after the observed window), ``history [R, H, 2]`` float64 and ``history_valid [R, H]`` (the
    observed window), ``cities`` scenario id -> city. Rows: scenarios ascending, tracks in the
    scene's order (the prediction store's canonical order).
    """

    scenario_ids: np.ndarray
    track_ids: np.ndarray
    categories: np.ndarray
    object_types: np.ndarray
    future: np.ndarray
    valid: np.ndarray
    history: np.ndarray
    history_valid: np.ndarray
    cities: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        r = len(self.scenario_ids)
        if self.future.ndim != 3 or self.future.shape[0] != r or self.future.shape[-1] != 2:
            raise ValueError(f"future must be [R={r}, T, 2], got {self.future.shape}")
        if self.valid.shape != self.future.shape[:2] or self.valid.dtype != bool:
            raise ValueError(f"valid must be bool [R, T] = {self.future.shape[:2]}")
        if self.history.shape[0] != r or self.history_valid.shape != self.history.shape[:2]:
            raise ValueError("history / history_valid must be [R, H, 2] / [R, H]")
        for name in ("track_ids", "categories", "object_types"):
            if getattr(self, name).shape != (r,):
                raise ValueError(f"{name} must be [R] = ({r},)")
        if len(np.unique(pair_codes(self.pairs())[0])) != r:
            raise ValueError("duplicate (scenario, track) pairs in the ground truth")
        missing = set(np.unique(self.scenario_ids).tolist()) - set(self.cities)
        if missing:
            raise ValueError(f"no city for scenario(s) {sorted(missing)[:3]}")

    @property
    def num_steps(self) -> int:
        return self.future.shape[1]

    @property
    def observed_last(self) -> np.ndarray:
        """``[R, 2]`` last valid observed position (city frame); NaN without one."""
        idx, has = last_valid_index(torch.from_numpy(self.history_valid))
        last = self.history[np.arange(len(self)), idx.numpy()]
        return np.where(has.numpy()[:, None], last, np.nan)

    def take(self, rows: np.ndarray) -> GroundTruth:
        sids = self.scenario_ids[rows]
        cities = {s: self.cities[s] for s in np.unique(sids).tolist()}
        return GroundTruth(sids, self.track_ids[rows], self.categories[rows],
                           self.object_types[rows], self.future[rows], self.valid[rows],
                           self.history[rows], self.history_valid[rows], cities)

    def select(self, tracks: str = "scored") -> GroundTruth:
        """The ``"focal"``, ``"scored"`` (FOCAL and SCORED) or ``"all"`` rows."""
        return self.take(category_mask(self.categories, tracks))

    @staticmethod
    def concat(parts: Sequence[GroundTruth]) -> GroundTruth:
        """Rows of several ground truths, in canonical order."""
        if not parts:
            raise ValueError("concat needs at least one GroundTruth")
        cat = {name: np.concatenate([getattr(p, name) for p in parts])
               for name in ("scenario_ids", "track_ids", "categories", "object_types", "future",
                            "valid", "history", "history_valid")}
        order = canonical_order(cat["scenario_ids"])
        cities: dict[str, str] = {}
        for p in parts:
            cities.update(p.cities)
        return GroundTruth(**{k: v[order] for k, v in cat.items()}, cities=cities)


def category_mask(categories: np.ndarray, tracks: str) -> np.ndarray:
    """``[R]`` bool: the rows of `tracks` ("focal", "scored" = FOCAL and SCORED, or "all")."""
    if tracks not in TRACKS:
        raise ValueError(f"tracks must be one of {TRACKS}, got {tracks!r}")
    if tracks == "focal":
        return categories == TrackCategory.FOCAL
    if tracks == "scored":
        return categories >= TrackCategory.SCORED
    return np.ones(len(categories), dtype=bool)


def scene_ground_truth(scene: Scene, tracks: str = "scored") -> GroundTruth:
    """The `GroundTruth` rows of one scene (city frame). Raises if it has no future steps."""
    meta = scene.meta
    if meta.future_steps == 0:
        raise ValueError(f"{meta.source or meta.scenario_id}: scenario {meta.scenario_id} of "
                         f"split {meta.split!r} has no future steps (a test split?); ground truth "
                         f"needs a split with futures (train / val)")
    t = scene.tracks
    sel = np.flatnonzero(category_mask(t.categories, tracks))
    obs = meta.observed_steps
    n = len(sel)
    return GroundTruth(
        scenario_ids=np.full(n, meta.scenario_id).astype(str),
        track_ids=np.array([t.ids[i] for i in sel], dtype=str).reshape(n),
        categories=t.categories[sel].astype(np.int8),
        object_types=np.array([str(t.object_types[i]) for i in sel], dtype=str).reshape(n),
        future=t.positions[sel, obs:].astype(np.float64),
        valid=t.valid[sel, obs:].astype(bool),
        history=t.positions[sel, :obs].astype(np.float64),
        history_valid=t.valid[sel, :obs].astype(bool),
        cities={meta.scenario_id: meta.city},
    )


def _empty_ground_truth(future_steps: int, observed_steps: int) -> GroundTruth:
    return GroundTruth(np.zeros(0, str), np.zeros(0, str), np.zeros(0, np.int8),
                       np.zeros(0, str), np.zeros((0, future_steps, 2)),
                       np.zeros((0, future_steps), bool), np.zeros((0, observed_steps, 2)),
                       np.zeros((0, observed_steps), bool))


def _load_scenes(adapter: DatasetAdapter, files: Sequence[Path], split: str, tracks: str,
                 wanted: set[str] | None, progress: bool, parts: list[GroundTruth],
                 failures: list[dict[str, str]], bar: tqdm | None = None) -> None:
    """Load `files`, appending their ground truth to `parts` and their failures to `failures`
    (`bar`: an open progress bar to advance instead of a new one)."""
    own = bar is None
    if bar is None:
        bar = tqdm(total=len(files), disable=not progress, unit="scene",
                   desc=f"ground truth {split}")
    for path in files:
        bar.update(1)
        try:
            scene = adapter.load(Path(path), split)
        except DatasetConfigError:
            raise  # the set-up (e.g. a map folder), not one scenario, is broken
        except SceneError as exc:
            failures.append({"source": exc.source, "reason": exc.reason})
            continue
        except Exception as exc:  # one bad scenario never kills the run
            failures.append({"source": str(path),
                             "reason": f"unexpected {type(exc).__name__}: {exc}"})
            continue
        sid = scene.meta.scenario_id
        if wanted is not None and sid not in wanted:
            continue
        parts.append(scene_ground_truth(scene, tracks))
    if own:
        bar.close()


def _joined(parts: Sequence[GroundTruth], adapter: DatasetAdapter, root: str | Path,
            split: str) -> GroundTruth:
    """The scenes' ground truths as one (empty without scenes); their horizons must agree."""
    if not parts:
        return _empty_ground_truth(adapter.future_steps, adapter.observed_steps)
    steps = {p.num_steps for p in parts}
    if len(steps) > 1:
        raise ValueError(f"{root}/{split}: scenarios have different future lengths {steps}")
    return GroundTruth.concat(parts)


def scenario_file_map(adapter: DatasetAdapter, root: str | Path, split: str) -> dict[str, Path]:
    """``{scenario id: file}`` of every file of `split` (``adapter.scenario_id``: no load for
    adapters whose file names carry the id, one load per file for the others)."""
    return {adapter.scenario_id(Path(f), split): Path(f)
            for f in adapter.scenario_files(Path(root), split)}


def ground_truth_chunks(
    adapter: DatasetAdapter,
    root: str | Path,
    split: str,
    chunks: Iterable[Sequence[str] | np.ndarray],
    tracks: str = "scored",
    progress: bool = True,
    files: Mapping[str, Path] | None = None,
    total: int | None = None,
    desc: str | None = None,
) -> Iterator[tuple[GroundTruth, list[dict[str, str]]]]:
    """The ground truth of `split` chunk by chunk: for each list of scenario ids in `chunks`
    (ascending), ``(GroundTruth of those scenarios, failures)``, as `load_ground_truth` gives
    for them; memory is bounded by one chunk. `files`: `scenario_file_map` when the caller has
    it; an id no file holds is left out. One progress bar over `total` scenarios (`desc`)."""
    if tracks not in TRACKS:
        raise ValueError(f"tracks must be one of {TRACKS}, got {tracks!r}")
    by_id = scenario_file_map(adapter, root, split) if files is None else files
    with tqdm(total=total, disable=not progress, unit="scene",
              desc=desc or f"ground truth {split}") as bar:
        for chunk in chunks:
            wanted = [str(s) for s in chunk]
            paths = [by_id[s] for s in wanted if s in by_id]
            parts: list[GroundTruth] = []
            failures: list[dict[str, str]] = []
            _load_scenes(adapter, paths, split, tracks, set(wanted), progress, parts, failures,
                         bar)
            yield _joined(parts, adapter, root, split), failures


def load_ground_truth(
    adapter: DatasetAdapter,
    root: str | Path,
    split: str,
    scenario_ids: Iterable[str] | None = None,
    tracks: str = "scored",
    progress: bool = True,
) -> tuple[GroundTruth, list[dict[str, str]]]:
    """The ground truth (city frame) of `split` under `root`, and the scenarios that failed.

    Args:
        adapter: the dataset adapter that reads `root`.
        scenario_ids: only these scenarios (default: all): only the files whose
            ``adapter.scenario_id`` is one of them are read (every file when the adapter keeps
            the default `scenario_id`, which loads the scene). An id no file holds is left out
            of the result.
        tracks: ``"focal"``, ``"scored"`` (FOCAL and SCORED) or ``"all"``.

    Returns:
        ``(GroundTruth, failures)`` with failures ``[{"source": file, "reason": ...}]``.
        Raises ``ValueError`` on a scenario without future steps (a test split).
    """
    if tracks not in TRACKS:
        raise ValueError(f"tracks must be one of {TRACKS}, got {tracks!r}")
    files = list(adapter.scenario_files(Path(root), split))
    wanted = None if scenario_ids is None else {str(s) for s in scenario_ids}
    parts: list[GroundTruth] = []
    failures: list[dict[str, str]] = []
    if wanted is not None and type(adapter).scenario_id is not DatasetAdapter.scenario_id:
        # the adapter names a file's scenario without loading it: read only the wanted files
        files = [f for f in files if adapter.scenario_id(Path(f), split) in wanted]
    _load_scenes(adapter, files, split, tracks, wanted, progress, parts, failures)
    return _joined(parts, adapter, root, split), failures


__all__ = ["TRACKS", "GroundTruth", "category_mask", "ground_truth_chunks", "load_ground_truth",
           "scenario_file_map", "scene_ground_truth"]
