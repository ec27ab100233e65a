"""Map data structures of the synthetic generator: lanes, crossings, corridors, networks.

All geometry is in one planar frame (a local frame while a network is built, the city frame once
`RoadNetwork.transformed` has moved it); polylines are ``[P, 2]`` in travel direction.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from trajbench.datasets.synthetic import polylines as pl


@dataclass
class Lane:
    """One lane segment (local or city frame). Polylines are ``[P, 2]`` in travel direction."""

    id: int
    centerline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    lane_type: str = "VEHICLE"
    is_intersection: bool = False
    turn_direction: str = "NONE"
    has_traffic_control: bool = False
    left_mark: str = "NONE"
    right_mark: str = "NONE"
    left_neighbor: int | None = None
    right_neighbor: int | None = None
    #: same-direction neighbours across a dashed line (lane changes allowed)
    change_left: int | None = None
    change_right: int | None = None
    predecessors: list[int] = field(default_factory=list)
    successors: list[int] = field(default_factory=list)
    #: arc length (m, from the lane start) of a stop line, its control ("light" / "stop") and
    #: signal group; None / "none" on lanes that do not end at a controlled junction
    stop_s: float | None = None
    control: str = "none"
    phase: int = 0


@dataclass
class Corridor:
    """A road's reference line ``[P, 2]`` with carriageway half widths and an optional crossing.

    ``left_edge`` / ``right_edge`` (m) are the carriageway edges left / right of the reference
    line (outer lane or bike-lane boundary); the kerb is a further ``shoulder`` metres out.
    ``crossing_s`` is the arc length of a pedestrian crossing's centre, or None.
    """

    ref: np.ndarray
    left_edge: float
    right_edge: float
    shoulder: float = 0.6
    crossing_s: float | None = None
    _sampled: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(
        default=None, init=False, repr=False, compare=False
    )

    def sampled(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The reference resampled every metre ``[P, 2]``, its arc length ``[P]`` and left
        normals ``[P, 2]`` (cached; ``pl.offset(points, d) == points + d * normals``)."""
        if self._sampled is None:
            points = pl.resample(self.ref, 1.0)
            self._sampled = (points, pl.arclength(points), pl.left_normals(points))
        return self._sampled


@dataclass
class Crossing:
    """A pedestrian crossing: two parallel edges ``[2, 2]`` across the carriageway."""

    id: int
    edge1: np.ndarray
    edge2: np.ndarray


@dataclass
class RoadNetwork:
    """Lanes, drivable-area polygons ``[P, 2]``, crossings and pedestrian / parking geometry.

    ``parking`` holds shoulder polylines in the travel direction of the adjacent lanes;
    ``kind`` is one of "straight", "curved", "tjunction", "crossroads".
    """

    kind: str
    lanes: dict[int, Lane]
    drivable: list[np.ndarray]
    crossings: list[Crossing]
    corridors: list[Corridor]
    parking: list[np.ndarray]
    centre: np.ndarray
    _cum: dict[int, np.ndarray] = field(default_factory=dict, repr=False, compare=False)
    #: driving paths by lane sequence (`routes.build_path`); geometry only, no random draws
    path_cache: dict[tuple[int, ...], Any] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def lane_cum(self, lane_id: int) -> np.ndarray:
        """Cumulative arc length ``[P]`` of a lane's centerline (cached)."""
        cum = self._cum.get(lane_id)
        if cum is None:
            cum = self._cum[lane_id] = pl.arclength(self.lanes[lane_id].centerline)
        return cum

    def transformed(self, angle: float, offset: np.ndarray) -> RoadNetwork:
        """Copy rotated by `angle` (rad) about the local origin, then shifted by ``offset [2]``."""
        c, s = np.cos(angle), np.sin(angle)
        rot = np.array([[c, s], [-s, c]])  # row vectors: p @ rot rotates by +angle

        def tf(p: np.ndarray) -> np.ndarray:
            return p @ rot + offset

        lanes = {
            k: replace(
                v,
                centerline=tf(v.centerline),
                left_boundary=tf(v.left_boundary),
                right_boundary=tf(v.right_boundary),
            )
            for k, v in self.lanes.items()
        }
        return RoadNetwork(
            kind=self.kind,
            lanes=lanes,
            drivable=[tf(p) for p in self.drivable],
            crossings=[Crossing(x.id, tf(x.edge1), tf(x.edge2)) for x in self.crossings],
            corridors=[replace(c_, ref=tf(c_.ref)) for c_ in self.corridors],
            parking=[tf(p) for p in self.parking],
            centre=tf(self.centre[None])[0],
        )

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of all drivable-area polygons."""
        pts = np.concatenate(self.drivable)
        return (*pts.min(axis=0), *pts.max(axis=0))


class IdSource:
    """Increasing integer ids with random gaps, like real map ids."""

    def __init__(self, rng: np.random.Generator, start: int) -> None:
        self.rng, self.next = rng, start

    def __call__(self) -> int:
        self.next += int(self.rng.integers(1, 12))
        return self.next
