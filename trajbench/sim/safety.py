"""Collisions (centre distance or oriented-box overlap) and off-road tests, city frame.

Boxes use default sizes per object type (`BOX_SIZES`, length x width in metres; the datasets
carry no sizes). Box overlap is the separating-axis test on the four box axes; boxes that only
touch count as overlapping. Off-road uses the scene's drivable-area polygons (AV2) or drivable
raster (AV1), through the same lookups as the DAC metric (`trajbench.metrics.dac`).
"""

from __future__ import annotations

import numpy as np

from trajbench.metrics.dac import points_in_polygons, raster_drivable
from trajbench.scene import ObjectType, SceneMap

#: (length, width) in metres per object type
BOX_SIZES: dict[ObjectType, tuple[float, float]] = {
    ObjectType.VEHICLE: (4.5, 2.0),
    ObjectType.BUS: (12.0, 2.6),
    ObjectType.MOTORCYCLIST: (2.2, 0.8),
    ObjectType.CYCLIST: (1.8, 0.7),
    ObjectType.RIDERLESS_BICYCLE: (1.8, 0.7),
    ObjectType.PEDESTRIAN: (0.6, 0.6),
    ObjectType.CONSTRUCTION: (0.5, 0.5),
    ObjectType.STATIC: (1.0, 1.0),
    ObjectType.BACKGROUND: (1.0, 1.0),
    ObjectType.UNKNOWN: (1.0, 1.0),
}
COLLISION_METHODS = ("box", "distance")
#: centre distance (m) below which two agents collide in the "distance" method
COLLISION_DISTANCE = 1.0


def box_sizes(object_types: tuple[ObjectType, ...]) -> np.ndarray:
    """``[N, 2]`` default (length, width) of each object type."""
    return np.array([BOX_SIZES.get(t, BOX_SIZES[ObjectType.UNKNOWN]) for t in object_types],
                    dtype=np.float64).reshape(-1, 2)


def boxes_overlap(ca: np.ndarray, ha: np.ndarray, sa: np.ndarray,
                  cb: np.ndarray, hb: np.ndarray, sb: np.ndarray) -> np.ndarray:
    """Bool ``[...]``: whether oriented boxes a and b overlap (broadcast over leading dims).

    ``c* [..., 2]`` centres, ``h* [...]`` headings (rad), ``s* [..., 2]`` (length, width).
    """
    ua = np.stack([np.cos(ha), np.sin(ha)], -1)  # length axis of a
    va = np.stack([-np.sin(ha), np.cos(ha)], -1)
    ub = np.stack([np.cos(hb), np.sin(hb)], -1)
    vb = np.stack([-np.sin(hb), np.cos(hb)], -1)
    d = cb - ca
    overlap = np.ones(np.broadcast_shapes(d.shape[:-1], ua.shape[:-1], ub.shape[:-1]), bool)
    for axis in (ua, va, ub, vb):
        ra = 0.5 * (sa[..., 0] * np.abs(np.sum(ua * axis, -1))
                    + sa[..., 1] * np.abs(np.sum(va * axis, -1)))
        rb = 0.5 * (sb[..., 0] * np.abs(np.sum(ub * axis, -1))
                    + sb[..., 1] * np.abs(np.sum(vb * axis, -1)))
        overlap &= np.abs(np.sum(d * axis, -1)) <= ra + rb
    return overlap


def collisions(rows: np.ndarray, positions: np.ndarray, headings: np.ndarray,
               present: np.ndarray, sizes: np.ndarray, method: str = "box",
               distance: float = COLLISION_DISTANCE) -> np.ndarray:
    """Bool ``[M, N, ...]``: track ``rows[m]`` collides with track ``n`` (never with itself).

    ``positions [N, ..., 2]``, ``headings [N, ...]``, ``present [N, ...]`` (city frame, any
    trailing time dims), ``sizes [N, 2]``. Absent tracks collide with nothing.
    """
    if method not in COLLISION_METHODS:
        raise ValueError(f"unknown collision method {method!r}; use one of {COLLISION_METHODS}")
    rows = np.asarray(rows, dtype=np.int64)
    extra = positions.ndim - 2
    pa, pb = positions[rows][:, None], positions[None]
    if method == "distance":
        hit = np.linalg.norm(pb - pa, axis=-1) < distance
    else:
        shape = (1,) * extra + (2,)
        sa = sizes[rows].reshape((len(rows), 1) + shape)
        sb = sizes.reshape((1, len(sizes)) + shape)
        hit = boxes_overlap(pa, headings[rows][:, None], sa, pb, headings[None], sb)
    hit &= present[rows][:, None] & present[None]
    hit[np.arange(len(rows)), rows] = False
    return hit


def drivable(points: np.ndarray, scene_map: SceneMap) -> np.ndarray | None:
    """Bool ``[...]``: city-frame ``points [..., 2]`` on drivable ground; None without a map.

    AV2: inside any drivable-area polygon; AV1: on a drivable raster cell.
    """
    if scene_map.drivable_areas:
        return points_in_polygons(points, scene_map.drivable_areas).numpy()
    if scene_map.raster is not None:
        return raster_drivable(points, scene_map.raster).numpy()
    return None
