"""Argoverse 2 motion-forecasting adapter, reading files with the ``av2`` package's own loaders.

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

import numpy as np
import pyarrow.parquet as pq
from av2.datasets.motion_forecasting.data_schema import ArgoverseScenario
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.map.map_api import ArgoverseStaticMap

from trajbench.adapter import DatasetAdapter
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


@dataclass(frozen=True)
class Av2Config:
    """Argoverse 2 adapter options (none yet: the format fixes everything)."""


class Av2Adapter(DatasetAdapter):
    """Argoverse 2 scenario parquet + map JSON → `Scene` (city frame)."""

    name = "av2"
    observed_steps = OBSERVED_STEPS
    future_steps = FUTURE_STEPS

    def fingerprint(self) -> str:
        return f"{super().fingerprint()}:av2={importlib.metadata.version('av2')}"

    def scenario_files(self, root: Path, split: str) -> list[Path]:
        folder = Path(root) / split
        files = sorted(folder.glob("*/scenario_*.parquet"))
        if not files:
            raise FileNotFoundError(f"{folder}: no */scenario_*.parquet files (Argoverse 2 layout)")
        return files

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
        return scenario_to_scene(scenario, static_map, split, source=path)


REQUIRED_COLUMNS = (
    "observed", "track_id", "object_type", "object_category", "timestep", "position_x",
    "position_y", "heading", "velocity_x", "velocity_y", "scenario_id", "start_timestamp",
    "end_timestamp", "num_timestamps", "focal_track_id", "city",
)
OBJECT_TYPES = frozenset(t.value for t in ObjectType)


def check_parquet(path: Path) -> None:
    """Fail early, naming the problem, on files av2's loader would reject obscurely.

    Reads only the footer and the ``object_type`` column: unreadable file, missing columns, no
    rows, unknown object types.
    """
    try:
        parquet = pq.ParquetFile(path)
    except Exception as exc:  # pyarrow raises a zoo of errors on damaged files
        raise SceneError(path, f"unreadable parquet ({type(exc).__name__}: {exc})") from exc
    columns = set(parquet.schema_arrow.names)
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise SceneError(path, f"parquet lacks a required column: {', '.join(missing)}")
    if parquet.metadata.num_rows == 0:
        raise SceneError(path, "missing focal track: the scenario has no rows")
    types = set(parquet.read(columns=["object_type"]).column(0).unique().to_pylist())
    unknown = sorted(str(t) for t in types - OBJECT_TYPES)
    if unknown:
        raise SceneError(path, f"unknown object type(s) {', '.join(map(repr, unknown))}")


def scenario_to_scene(
    scenario: ArgoverseScenario,
    static_map: ArgoverseStaticMap,
    split: str,
    source: Path | str = "",
) -> Scene:
    """Convert av2's objects to a validated `Scene`; test splits keep the 50 observed steps."""
    is_test = split in TEST_SPLITS
    num_steps = OBSERVED_STEPS if is_test else len(scenario.timestamps_ns)
    if not is_test and num_steps != OBSERVED_STEPS + FUTURE_STEPS:
        raise SceneError(source, f"{num_steps} timestamps, expected 110 for split {split!r}")
    tracks = _tracks(scenario, num_steps, source)
    lanes = _lanes(static_map, source)
    if not lanes:
        raise SceneError(source, "map archive has no lane segments")
    scene_map = SceneMap(
        lanes=lanes,
        drivable_areas=tuple(
            DrivableArea(int(da.id), da.xyz[:, :2].astype(np.float64))
            for da in static_map.vector_drivable_areas.values()
        ),
        crossings=tuple(
            PedestrianCrossing(int(pc.id), pc.edge1.xyz[:, :2], pc.edge2.xyz[:, :2])
            for pc in static_map.vector_pedestrian_crossings.values()
        ),
    )
    meta = SceneMetadata(
        dataset="av2",
        split=split,
        scenario_id=scenario.scenario_id,
        city=scenario.city_name,
        observed_steps=OBSERVED_STEPS,
        future_steps=num_steps - OBSERVED_STEPS,
        map_available=True,
        source=str(source),
    )
    timestamps = scenario.timestamps_ns[:num_steps].astype(np.float64) * 1e-9
    return Scene(meta=meta, tracks=tracks, map=scene_map, timestamps=timestamps)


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
    """Argoverse 2 motion forecasting (scenario parquet + map JSON, via the av2 package)."""
    return Av2Adapter()
