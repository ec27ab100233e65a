"""Argoverse 2 motion-forecasting adapter: a columnar reader by default, av2's loaders on request.

Two readers give the same `Scene` (tested on every real AV2 sample: equal arrays, equal features
and cache items): ``reader="fast"`` (default, `trajbench.datasets.av2_columnar`: pyarrow and
orjson straight into arrays, vectorised centerlines) and ``reader="av2"`` (``--option
reader=av2``: av2's ``load_argoverse_scenario_parquet`` and ``ArgoverseStaticMap.from_json``,
the reference the fast path is tested against).

Layout: ``ROOT/<split>/<scenario_id>/scenario_<scenario_id>.parquet`` with
``log_map_archive_<scenario_id>.json`` beside it. Train/val scenarios have 110 steps (50 observed
+ 60 future); test scenarios have the 50 observed steps only (their files still say
``num_timestamps = 110``; the adapter keeps the first 50 timestamps).

Lane centerlines are ``ArgoverseStaticMap.get_lane_segment_centerline`` (av2's 10-point midpoint
line of the two boundaries), as the reference pipeline uses; the JSON's own "centerline" field is
ignored, as av2 does. Lanes keep the map file's order.
"""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from av2.datasets.motion_forecasting.data_schema import ArgoverseScenario
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.map.map_api import ArgoverseStaticMap

from trajbench.adapter import DatasetAdapter
from trajbench.datasets import av2_columnar
from trajbench.datasets.av2_columnar import check_object_types, open_parquet
from trajbench.registry import DATASETS
from trajbench.scene import (
    DrivableArea,
    LaneMarkType,
    LaneSegment,
    LaneType,
    ObjectType,
    PedestrianCrossing,
    Scene,
    SceneError,
    SceneMap,
    SceneMetadata,
    TrackCategory,
    Tracks,
)

OBSERVED_STEPS = 50
FUTURE_STEPS = 60
TEST_SPLITS = ("test",)


Reader = Literal["fast", "av2"]
READERS = ("fast", "av2")


@dataclass(frozen=True)
class Av2Config:
    """Argoverse 2 adapter options.

    ``reader``: ``"fast"`` (the columnar reader, default) or ``"av2"`` (av2's own loaders, the
    reference; slower). Both give the same scenes; the cache keeps them apart all the same.
    """

    reader: Reader = "fast"


class Av2Adapter(DatasetAdapter):
    """Argoverse 2 scenario parquet + map JSON → `Scene` (city frame)."""

    name = "av2"
    observed_steps = OBSERVED_STEPS
    future_steps = FUTURE_STEPS

    def __init__(self, reader: Reader = "fast") -> None:
        if reader not in READERS:
            raise ValueError(f"reader must be one of {', '.join(READERS)}, got {reader!r}")
        self.reader = reader

    def fingerprint_modules(self) -> tuple:
        return (av2_columnar,)

    def fingerprint(self) -> str:
        return (f"{super().fingerprint()}:av2={importlib.metadata.version('av2')}"
                f":reader={self.reader}")

    def scenario_files(self, root: Path, split: str) -> list[Path]:
        folder = Path(root) / split
        files = sorted(folder.glob("*/scenario_*.parquet"))
        if not files:
            raise FileNotFoundError(f"{folder}: no */scenario_*.parquet files (Argoverse 2 layout)")
        return files

    def input_files(self, path: Path) -> list[Path]:
        """The scenario parquet and the map JSON beside it."""
        return av2_input_files(path)

    def handles(self, path: Path) -> bool:
        """An AV2 scenario file: ``scenario_<id>.parquet``."""
        path = Path(path)
        return path.suffix == ".parquet" and path.name.startswith("scenario_")

    def scenario_id(self, path: Path, split: str | None = None) -> str:
        """``<id>`` of ``.../<id>/scenario_<id>.parquet``, as the layout names every file.

        `load` takes the id from the file's ``scenario_id`` column; the two differ only for a
        misnamed file (callers that look a scenario up compare them).
        """
        return Path(path).stem.removeprefix("scenario_")

    def load(self, path: Path, split: str) -> Scene:
        path = Path(path)
        scenario_id = self.scenario_id(path)
        map_path = path.with_name(f"log_map_archive_{scenario_id}.json")
        if not path.is_file():
            raise SceneError(path, "scenario parquet file does not exist")
        if not map_path.is_file():
            raise SceneError(path, f"missing map archive {map_path.name} beside the scenario")
        if self.reader == "fast":
            try:
                return load_columnar(path, map_path, split)
            except av2_columnar.OutsideFastPath:
                pass  # a file outside the official schema: av2's loaders read it, as below
        return load_with_av2(path, map_path, split)


def check_parquet(path: Path) -> None:
    """Fail early, naming the problem, on files av2's loader would reject obscurely.

    Reads only the footer and the ``object_type`` column: unreadable file, missing columns, no
    rows, unknown object types (the same checks and words as the fast reader's).
    """
    parquet = open_parquet(path)
    check_object_types(path, parquet.read(columns=["object_type"]).column(0).unique().to_pylist())


def grid_steps(num_timestamps: int, split: str, source: Path | str) -> int:
    """Steps a scene keeps: 50 on test splits, else all 110 (`SceneError` for another count)."""
    if split in TEST_SPLITS:
        return OBSERVED_STEPS
    if num_timestamps != OBSERVED_STEPS + FUTURE_STEPS:
        raise SceneError(source, f"{num_timestamps} timestamps, expected 110 for split {split!r}")
    return num_timestamps


def build_scene(
    scenario_id: str,
    city: str,
    timestamps_ns: np.ndarray,
    tracks: Tracks,
    scene_map: SceneMap,
    split: str,
    source: Path | str,
) -> Scene:
    """The validated `Scene` from either reader's parts (``timestamps_ns`` already cut)."""
    if not scene_map.lanes:
        raise SceneError(source, "map archive has no lane segments")
    meta = SceneMetadata(
        dataset="av2",
        split=split,
        scenario_id=scenario_id,
        city=city,
        observed_steps=OBSERVED_STEPS,
        future_steps=len(timestamps_ns) - OBSERVED_STEPS,
        map_available=True,
        source=str(source),
    )
    timestamps = timestamps_ns.astype(np.float64) * 1e-9
    return Scene(meta=meta, tracks=tracks, map=scene_map, timestamps=timestamps)


def av2_input_files(path: Path) -> list[Path]:
    """``scenario_<id>.parquet`` and its ``log_map_archive_<id>.json`` (what `load` reads)."""
    path = Path(path)
    scenario_id = path.stem.removeprefix("scenario_")
    return [path, path.with_name(f"log_map_archive_{scenario_id}.json")]


def load_with_av2(path: Path, map_path: Path, split: str) -> Scene:
    """The reference reader: av2's loaders, then `scenario_to_scene`.

    Every failure is a `SceneError` naming the file: av2's errors wrapped, and so are errors of
    the conversion on content av2 loads but cannot use (e.g. a null timestep, an empty lane
    boundary).
    """
    check_parquet(path)
    try:
        scenario = load_argoverse_scenario_parquet(path)
    except Exception as exc:  # anything left is malformed content
        reason = f"invalid scenario content ({type(exc).__name__}: {exc})"
        raise SceneError(path, reason) from exc
    try:
        static_map = ArgoverseStaticMap.from_json(map_path)
    except Exception as exc:
        reason = f"unreadable map archive ({type(exc).__name__}: {exc})"
        raise SceneError(map_path, reason) from exc
    try:
        return scenario_to_scene(scenario, static_map, split, source=path)
    except SceneError:
        raise
    except Exception as exc:
        reason = f"invalid scenario content ({type(exc).__name__}: {exc})"
        raise SceneError(path, reason) from exc


def load_columnar(path: Path, map_path: Path, split: str) -> Scene:
    """The fast reader: `trajbench.datasets.av2_columnar` for the parquet and the map.

    Raises `av2_columnar.OutsideFastPath` for a file it does not take (the adapter then uses
    `load_with_av2`), and otherwise the av2 path's errors in the av2 path's order: the
    parquet's, the map's, then the tracks'.
    """
    columns = av2_columnar.read_scenario(path)
    scene_map = av2_columnar.read_map(map_path)
    num_steps = grid_steps(len(columns.timestamps_ns), split, path)
    tracks = av2_columnar.scenario_tracks(columns, num_steps, path)
    return build_scene(columns.scenario_id, columns.city, columns.timestamps_ns[:num_steps],
                       tracks, scene_map, split, path)


def scenario_to_scene(
    scenario: ArgoverseScenario,
    static_map: ArgoverseStaticMap,
    split: str,
    source: Path | str = "",
) -> Scene:
    """Convert av2's objects to a validated `Scene`; test splits keep the 50 observed steps."""
    num_steps = grid_steps(len(scenario.timestamps_ns), split, source)
    tracks = _tracks(scenario, num_steps, source)
    scene_map = SceneMap(
        lanes=_lanes(static_map, source),
        drivable_areas=tuple(
            DrivableArea(int(da.id), da.xyz[:, :2].astype(np.float64))
            for da in static_map.vector_drivable_areas.values()
        ),
        crossings=tuple(
            PedestrianCrossing(int(pc.id), pc.edge1.xyz[:, :2], pc.edge2.xyz[:, :2])
            for pc in static_map.vector_pedestrian_crossings.values()
        ),
    )
    return build_scene(scenario.scenario_id, scenario.city_name,
                       scenario.timestamps_ns[:num_steps], tracks, scene_map, split, source)


def _tracks(scenario: ArgoverseScenario, num_steps: int, source: Path | str) -> Tracks:
    """Scatter av2's per-state objects onto the ``[N, T]`` grid (city frame)."""
    n = len(scenario.tracks)
    positions = np.zeros((n, num_steps, 2))
    headings = np.zeros((n, num_steps))
    velocities = np.zeros((n, num_steps, 2))
    valid = np.zeros((n, num_steps), dtype=bool)
    categories = np.empty(n, dtype=np.int8)
    for i, track in enumerate(scenario.tracks):
        states = track.object_states
        steps = np.fromiter((s.timestep for s in states), dtype=np.int64, count=len(states))
        if len(steps) and (steps.min() < 0 or steps.max() >= len(scenario.timestamps_ns)):
            raise SceneError(source, f"track {track.track_id!r} has a timestep out of range")
        categories[i] = TrackCategory(track.category.value)
        keep = steps < num_steps
        kept = [s for s, k in zip(states, keep, strict=True) if k]
        if not kept:
            continue
        steps = steps[keep]
        positions[i, steps] = [s.position for s in kept]
        headings[i, steps] = [s.heading for s in kept]
        velocities[i, steps] = [s.velocity for s in kept]
        valid[i, steps] = True
    focal = scenario.focal_track_id
    ids = tuple(t.track_id for t in scenario.tracks)
    if focal in ids and categories[ids.index(focal)] != TrackCategory.FOCAL:
        raise SceneError(source, f"focal_track_id {focal!r} is not in category FOCAL_TRACK")
    if focal not in ids:
        raise SceneError(source, f"missing focal track: focal_track_id {focal!r} has no states")
    return Tracks(
        ids=ids,
        object_types=tuple(ObjectType(t.object_type.value) for t in scenario.tracks),
        categories=categories,
        positions=positions,
        valid=valid,
        headings=headings,
        velocities=velocities,
    )


def _lanes(static_map: ArgoverseStaticMap, source: Path | str) -> tuple[LaneSegment, ...]:
    lanes = []
    for lane_id, seg in static_map.vector_lane_segments.items():
        centerline = static_map.get_lane_segment_centerline(lane_id)[:, :2]
        lanes.append(
            LaneSegment(
                id=int(lane_id),
                centerline=centerline,
                lane_type=LaneType(seg.lane_type.value),
                is_intersection=bool(seg.is_intersection),
                left_boundary=seg.left_lane_boundary.xyz[:, :2],
                right_boundary=seg.right_lane_boundary.xyz[:, :2],
                left_neighbor=seg.left_neighbor_id,
                right_neighbor=seg.right_neighbor_id,
                predecessors=tuple(seg.predecessors),
                successors=tuple(seg.successors),
                left_mark=LaneMarkType(seg.left_mark_type.value),
                right_mark=LaneMarkType(seg.right_mark_type.value),
            )
        )
    return tuple(lanes)


@DATASETS.register("av2", config=Av2Config)
def av2_adapter(config: Av2Config) -> Av2Adapter:
    """Argoverse 2 motion forecasting (scenario parquet + map JSON; ``reader``: fast or av2)."""
    return Av2Adapter(reader=config.reader)
