"""The `Scene`: one scenario's tracks and map in the city (map) frame, validated on construction.

Every adapter (Argoverse 2, Argoverse 1, synthetic) produces `Scene`s and every feature builder
consumes them. A `Scene` can only exist in a valid state: its ``__post_init__`` rejects NaN or inf
coordinates, non-monotonic timestamps, a missing (or duplicated) focal track and focal or scored
tracks that do not cover the scenario's whole time grid, raising :class:`SceneError` with the
source file and the reason.

Tracks are stored as a struct of arrays on the scenario's common time grid ``T`` (110 steps for
AV2 train/val, 50 for AV2 test, 50 / 20 for AV1), so that feature builders are vectorised.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum, StrEnum

import numpy as np


class SceneError(ValueError):
    """A scenario file that cannot become a valid `Scene`; names the file and the reason."""

    def __init__(self, source: object, reason: str) -> None:
        self.source = str(source)
        self.reason = reason
        super().__init__(f"{self.source}: {reason}")


class TrackCategory(IntEnum):
    """AV2's track categories (same integer values as ``av2``'s ``TrackCategory``)."""

    FRAGMENT = 0
    UNSCORED = 1
    SCORED = 2
    FOCAL = 3


class ObjectType(StrEnum):
    """AV2's object types (same string values as ``av2``'s ``ObjectType``)."""

    VEHICLE = "vehicle"
    PEDESTRIAN = "pedestrian"
    MOTORCYCLIST = "motorcyclist"
    CYCLIST = "cyclist"
    BUS = "bus"
    STATIC = "static"
    BACKGROUND = "background"
    CONSTRUCTION = "construction"
    RIDERLESS_BICYCLE = "riderless_bicycle"
    UNKNOWN = "unknown"


class LaneType(StrEnum):
    """Lane types of AV2 maps; AV1 lanes are all ``VEHICLE``."""

    VEHICLE = "VEHICLE"
    BIKE = "BIKE"
    BUS = "BUS"


class TurnDirection(StrEnum):
    """AV1's turn_direction tag."""

    NONE = "NONE"
    LEFT = "LEFT"
    RIGHT = "RIGHT"


class LaneMarkType(StrEnum):
    """AV2's lane-boundary mark types."""

    DASH_SOLID_YELLOW = "DASH_SOLID_YELLOW"
    DASH_SOLID_WHITE = "DASH_SOLID_WHITE"
    DASHED_WHITE = "DASHED_WHITE"
    DASHED_YELLOW = "DASHED_YELLOW"
    DOUBLE_SOLID_YELLOW = "DOUBLE_SOLID_YELLOW"
    DOUBLE_SOLID_WHITE = "DOUBLE_SOLID_WHITE"
    DOUBLE_DASH_YELLOW = "DOUBLE_DASH_YELLOW"
    DOUBLE_DASH_WHITE = "DOUBLE_DASH_WHITE"
    SOLID_YELLOW = "SOLID_YELLOW"
    SOLID_WHITE = "SOLID_WHITE"
    SOLID_DASH_WHITE = "SOLID_DASH_WHITE"
    SOLID_DASH_YELLOW = "SOLID_DASH_YELLOW"
    SOLID_BLUE = "SOLID_BLUE"
    NONE = "NONE"
    UNKNOWN = "UNKNOWN"


@dataclass(frozen=True, eq=False)
class Tracks:
    """All tracks of a scenario on the common time grid (city frame).

    Attributes:
        ids: ``[N]`` track ids (AV2: the ego is ``"AV"``).
        object_types: ``[N]`` object types.
        categories: ``[N]`` int8 `TrackCategory` values.
        positions: ``[N, T, 2]`` float64 city-frame positions (m); 0 where not valid.
        valid: ``[N, T]`` bool, True where the track was observed at that step.
        headings: ``[N, T]`` float64 city-frame headings (rad), or None when the dataset has none.
        velocities: ``[N, T, 2]`` float64 city-frame velocities (m/s), or None.
        roles: ``[N]`` dataset-specific role strings (AV1: AGENT / AV / OTHERS), or None.
    """

    ids: tuple[str, ...]
    object_types: tuple[ObjectType, ...]
    categories: np.ndarray
    positions: np.ndarray
    valid: np.ndarray
    headings: np.ndarray | None = None
    velocities: np.ndarray | None = None
    roles: tuple[str, ...] | None = None

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def num_valid_steps(self) -> np.ndarray:
        """``[N]`` number of valid steps per track."""
        return self.valid.sum(axis=1)


@dataclass(frozen=True, eq=False)
class LaneSegment:
    """One lane segment (city frame).

    ``centerline [P, 2]`` (AV2: av2's 10-point midpoint line of the boundaries; AV1: the XML
    nodes). Fields a dataset does not provide are None: AV1 has no boundaries or mark types, AV2
    has no turn direction or traffic-control flag.
    """

    id: int
    centerline: np.ndarray
    lane_type: LaneType = LaneType.VEHICLE
    is_intersection: bool = False
    left_boundary: np.ndarray | None = None
    right_boundary: np.ndarray | None = None
    turn_direction: TurnDirection | None = None
    has_traffic_control: bool | None = None
    left_neighbor: int | None = None
    right_neighbor: int | None = None
    predecessors: tuple[int, ...] = ()
    successors: tuple[int, ...] = ()
    left_mark: LaneMarkType | None = None
    right_mark: LaneMarkType | None = None


@dataclass(frozen=True, eq=False)
class DrivableArea:
    """A drivable-area polygon ``[P, 2]`` (city frame)."""

    id: int
    polygon: np.ndarray


@dataclass(frozen=True, eq=False)
class PedestrianCrossing:
    """A pedestrian crossing bounded by two edges, each ``[2, 2]`` (city frame)."""

    id: int
    edge1: np.ndarray
    edge2: np.ndarray


@dataclass(frozen=True, eq=False)
class DrivableRaster:
    """AV1's drivable-area raster: ``mask [H, W]`` (1 m cells, indexed ``[row, col]``).

    ``city_to_image [3, 3]`` is the SE(2) matrix stored in AV1's
    ``*_npyimage_to_city_se2_*.npy`` file. Despite that name, argoverse-api applies it to city
    coordinates to get image coordinates, ``[col, row, 1] = M @ [x, y, 1]``, and so do we.
    """

    mask: np.ndarray
    city_to_image: np.ndarray

    def is_drivable(self, points: np.ndarray) -> np.ndarray:
        """Bool ``[N]``: whether city-frame ``points [N, 2]`` fall on drivable cells (floored)."""
        homog = np.concatenate([points, np.ones((len(points), 1))], axis=1)
        img = np.floor((homog @ self.city_to_image.T)[:, :2]).astype(np.int64)
        h, w = self.mask.shape
        inside = (img[:, 0] >= 0) & (img[:, 0] < w) & (img[:, 1] >= 0) & (img[:, 1] < h)
        out = np.zeros(len(points), dtype=bool)
        out[inside] = self.mask[img[inside, 1], img[inside, 0]] > 0
        return out


@dataclass(frozen=True, eq=False)
class SceneMap:
    """The map around a scenario (city frame). Empty when the dataset gave no map."""

    lanes: tuple[LaneSegment, ...] = ()
    drivable_areas: tuple[DrivableArea, ...] = ()
    crossings: tuple[PedestrianCrossing, ...] = ()
    raster: DrivableRaster | None = None

    @property
    def lane_ids(self) -> list[int]:
        return [lane.id for lane in self.lanes]


@dataclass(frozen=True)
class SceneMetadata:
    """Where a scene comes from and how its time grid splits.

    ``observed_steps`` + ``future_steps`` equals the scene's number of time steps; the test split
    has ``future_steps == 0``. ``source`` is the file the scene was read from (used in errors).
    """

    dataset: str
    split: str
    scenario_id: str
    city: str
    observed_steps: int
    future_steps: int
    map_available: bool
    source: str = ""


@dataclass(frozen=True, eq=False)
class Scene:
    """A validated scenario in the city frame: metadata, tracks, map and timestamps ``[T]`` (s)."""

    meta: SceneMetadata
    tracks: Tracks
    map: SceneMap
    timestamps: np.ndarray
    focal_index: int = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "focal_index", _validate(self))

    @property
    def num_steps(self) -> int:
        return len(self.timestamps)

    @property
    def focal_id(self) -> str:
        return self.tracks.ids[self.focal_index]


def _validate(scene: Scene) -> int:
    """Check every invariant of `scene`; return the focal track's index or raise `SceneError`."""
    meta, tracks, src = scene.meta, scene.tracks, scene.meta.source or scene.meta.scenario_id

    def fail(reason: str) -> None:
        raise SceneError(src, reason)

    ts = np.asarray(scene.timestamps, dtype=np.float64)
    t = len(ts)
    if t != meta.observed_steps + meta.future_steps:
        fail(
            f"{t} timestamps but observed_steps + future_steps = "
            f"{meta.observed_steps} + {meta.future_steps}"
        )
    if not np.all(np.isfinite(ts)):
        fail("timestamps contain NaN or inf")
    if t > 1 and not np.all(np.diff(ts) > 0):
        bad = int(np.argmax(np.diff(ts) <= 0))
        fail(f"timestamps are not strictly increasing (step {bad} -> {bad + 1})")

    n = len(tracks.ids)
    if len(set(tracks.ids)) != n:
        fail("duplicate track ids")
    if len(tracks.object_types) != n or tracks.categories.shape != (n,):
        fail("track ids, object types and categories differ in length")
    if tracks.positions.shape != (n, t, 2) or tracks.valid.shape != (n, t):
        fail(f"positions {tracks.positions.shape} / valid {tracks.valid.shape} != ({n}, {t}, 2)")
    _check_finite(tracks.positions, tracks.valid, tracks.ids, "position", fail)
    if tracks.headings is not None:
        if tracks.headings.shape != (n, t):
            fail(f"headings shape {tracks.headings.shape} != ({n}, {t})")
        _check_finite(tracks.headings, tracks.valid, tracks.ids, "heading", fail)
    if tracks.velocities is not None:
        if tracks.velocities.shape != (n, t, 2):
            fail(f"velocities shape {tracks.velocities.shape} != ({n}, {t}, 2)")
        _check_finite(tracks.velocities, tracks.valid, tracks.ids, "velocity", fail)

    focal = np.flatnonzero(tracks.categories == TrackCategory.FOCAL)
    if len(focal) == 0:
        fail("missing focal track" + (" (scenario has no tracks)" if n == 0 else ""))
    if len(focal) > 1:
        fail(f"{len(focal)} focal tracks, expected exactly one")
    must_cover = np.flatnonzero(tracks.categories >= TrackCategory.SCORED)
    for i in must_cover:
        missing = np.flatnonzero(~tracks.valid[i])
        if len(missing):
            kind = "focal" if tracks.categories[i] == TrackCategory.FOCAL else "scored"
            fail(
                f"{kind} track {tracks.ids[i]!r} is missing {len(missing)} of {t} steps "
                f"(first missing step {missing[0]}); it must cover the whole window"
            )

    if not _lanes_are_valid(scene.map.lanes):  # one vectorised check; the loop names the lane
        for lane in scene.map.lanes:
            cl = lane.centerline
            if cl.ndim != 2 or cl.shape[1] != 2 or len(cl) < 2:
                fail(f"lane {lane.id} centerline has shape {cl.shape}, expected [P>=2, 2]")
            for name in ("centerline", "left_boundary", "right_boundary"):
                arr = getattr(lane, name)
                if arr is not None and not np.all(np.isfinite(arr)):
                    fail(f"lane {lane.id} {name} contains NaN or inf")
    if meta.map_available and not scene.map.lanes:
        fail("map_available is True but the map has no lane segments")
    return int(focal[0])


def _lanes_are_valid(lanes: tuple[LaneSegment, ...]) -> bool:
    """Every centerline ``[P >= 2, 2]`` and every lane array finite (one numpy call)."""
    parts = []
    for lane in lanes:
        cl = lane.centerline
        if cl.ndim != 2 or cl.shape[1] != 2 or len(cl) < 2:
            return False
        parts.append(cl)
        parts.extend(a for a in (lane.left_boundary, lane.right_boundary) if a is not None)
    try:
        return not parts or bool(np.isfinite(np.concatenate(parts)).all())
    except ValueError:  # a boundary that is not [M, 2]: let the per-lane loop decide
        return False


def _check_finite(values: np.ndarray, valid: np.ndarray, ids: tuple[str, ...], what: str, fail):
    bad = ~np.isfinite(values)
    if bad.ndim == 3:
        bad = bad.any(axis=-1)
    bad &= valid
    if bad.any():
        i, step = np.argwhere(bad)[0]
        fail(f"track {ids[i]!r} has a NaN or inf {what} at step {step} ({int(bad.sum())} in all)")
