"""Drivable-area compliance (DAC), vectorised over every predicted point.

Shapes: ``trajectories [N, K, T, 2]`` in the **city frame** (global map coordinates, metres; pass
float64: the raster lookup rounds to whole metres, which float32 cannot resolve at city-scale
coordinates). DAC per agent = (number of compliant trajectories among the first ``min(k, K)``
in the given order) / ``min(k, K)``; a trajectory complies when every one of its T points is
drivable. The modes are *not* re-ranked by probability (AV1's ``get_drivable_area_compliance``;
order them beforehand to score the top-k most likely).

* :func:`dac_raster` -- the AV1 definition on a :class:`trajbench.scene.DrivableRaster`
  (reference section 5.1). One raster per call: group the sequences by city.
* :func:`dac_polygons` -- **ours, for AV2** (which has no official DAC): the same rule against the
  drivable-area polygons of a scene; a point is drivable when it is inside any polygon
  (even-odd rule, the half-open convention of :func:`trajbench.geometry.points_in_polygon`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from trajbench.scene import DrivableArea, DrivableRaster

#: Point-edge pairs evaluated per chunk in :func:`points_in_polygons`.
_CHUNK_PAIRS = 1 << 22


def _city_to_image(city_to_image: np.ndarray) -> tuple[Tensor, Tensor]:
    """``(R [2, 2], t [2])`` with ``image = city @ R.T + t`` (float64)."""
    m = np.asarray(city_to_image, dtype=np.float64)
    return torch.from_numpy(np.ascontiguousarray(m[:2, :2])), torch.from_numpy(m[:2, 2].copy())


def raster_drivable(
    points: Tensor | np.ndarray, raster: DrivableRaster, *, argoverse_indexing: bool = True
) -> Tensor:
    """Bool ``[...]``: whether city-frame ``points [..., 2]`` fall on drivable raster cells.

    The AV1 lookup (``ArgoverseMap.get_raster_layer_points_boolean``, layer driveable_area):
    coordinates are rounded to whole metres (``round``, half to even), mapped through
    ``raster.city_to_image`` (the stored AV1 matrix, applied to city coordinates as argoverse-api
    does) to ``(col, row)``, and a cell counts when its mask value is
    non-zero. Points off the image are not drivable.

    Args:
        points: ``[..., 2]`` city-frame coordinates.
        raster: the city's raster.
        argoverse_indexing: True (default) reproduces argoverse exactly: image coordinates are
            truncated toward zero and only indices ``> 0`` are looked up, so row 0 and column 0
            count as not drivable. False floors the image coordinates and looks up every cell of
            the image. Both agree away from the image border for AV1's translation-only maps.
    """
    pts = torch.as_tensor(points).to(torch.float64)
    if pts.shape[-1] != 2:
        raise ValueError(f"points must be [..., 2], got {tuple(pts.shape)}")
    shape = pts.shape[:-1]
    pts = pts.reshape(-1, 2).cpu()
    rot, trans = _city_to_image(raster.city_to_image)
    img = torch.round(pts) @ rot.T + trans
    if argoverse_indexing:
        ij = img.to(torch.int64)  # truncation toward zero, like numpy's astype
        lo = 1
    else:
        ij = torch.floor(img).to(torch.int64)
        lo = 0
    mask = torch.as_tensor(np.asarray(raster.mask))
    h, w = mask.shape
    col, row = ij[:, 0], ij[:, 1]
    inside = (col >= lo) & (col < w) & (row >= lo) & (row < h)
    flat = torch.where(inside, row * w + col, 0)
    hit = (mask.reshape(-1)[flat] != 0) & inside
    return hit.reshape(shape)


def _dac_from_points(drivable: Tensor) -> Tensor:
    """``[N]`` DAC from per-point drivability ``[N, k', T]``."""
    compliant = drivable.all(dim=-1)
    return compliant.sum(dim=-1).to(torch.float64) / compliant.shape[-1]


def _first_modes(trajectories: Tensor | np.ndarray, k: int) -> Tensor:
    traj = torch.as_tensor(trajectories)
    if traj.ndim != 4 or traj.shape[-1] != 2:
        raise ValueError(f"trajectories must be [N, K, T, 2], got {tuple(traj.shape)}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if traj.shape[1] == 0 or traj.shape[2] == 0:
        raise ValueError("trajectories need at least one mode and one step")
    return traj[:, : min(k, traj.shape[1])]


def dac_raster(
    trajectories: Tensor | np.ndarray,
    raster: DrivableRaster,
    k: int = 6,
    *,
    argoverse_indexing: bool = True,
) -> Tensor:
    """``[N]`` float64 AV1 drivable-area compliance on a drivable raster.

    Args:
        trajectories: ``[N, K, T, 2]`` city-frame predictions, in the order to be scored.
        raster: the city's drivable raster.
        k: the first ``min(k, K)`` trajectories count.
        argoverse_indexing: see :func:`raster_drivable`.
    """
    traj = _first_modes(trajectories, k)
    drivable = raster_drivable(traj, raster, argoverse_indexing=argoverse_indexing)
    return _dac_from_points(drivable)


def _polygon_edges(polygons: Sequence[DrivableArea | np.ndarray]) -> tuple[Tensor, Tensor, int]:
    """``(edges [E, 4] = x0 y0 x1 y1, polygon index [E], P)`` of closed rings (float64)."""
    edges, owner = [], []
    for i, poly in enumerate(polygons):
        ring = np.asarray(poly.polygon if isinstance(poly, DrivableArea) else poly, np.float64)
        if ring.ndim != 2 or ring.shape[1] < 2:
            raise ValueError(f"polygon {i} must be [P, 2], got {ring.shape}")
        ring = ring[:, :2]
        edges.append(np.concatenate([ring, np.roll(ring, -1, axis=0)], axis=1))
        owner.append(np.full(len(ring), i, dtype=np.int64))
    if not edges:
        return torch.zeros((0, 4), dtype=torch.float64), torch.zeros(0, dtype=torch.int64), 0
    return (
        torch.from_numpy(np.concatenate(edges)),
        torch.from_numpy(np.concatenate(owner)),
        len(edges),
    )


def points_in_polygons(
    points: Tensor | np.ndarray, polygons: Sequence[DrivableArea | np.ndarray]
) -> Tensor:
    """Bool ``[...]``: whether each of ``points [..., 2]`` lies inside any polygon ``[P_i, 2]``.

    Even-odd rule per polygon (a point crosses an edge when exactly one end is strictly above it
    and it is strictly left of the crossing), identical to
    :func:`trajbench.geometry.points_in_polygon`; computed for all point-edge pairs at once in
    chunks, in float64.
    """
    pts = torch.as_tensor(points).to(torch.float64)
    if pts.shape[-1] != 2:
        raise ValueError(f"points must be [..., 2], got {tuple(pts.shape)}")
    shape = pts.shape[:-1]
    pts = pts.reshape(-1, 2).cpu()
    edges, owner, num_polys = _polygon_edges(polygons)
    out = torch.zeros(len(pts), dtype=torch.bool)
    if num_polys == 0 or len(pts) == 0:
        return out.reshape(shape)
    one_hot = torch.zeros((len(edges), num_polys), dtype=torch.float64)
    one_hot[torch.arange(len(edges)), owner] = 1.0
    x0, y0, x1, y1 = edges.unbind(dim=1)
    rows = max(1, _CHUNK_PAIRS // len(edges))
    for start in range(0, len(pts), rows):
        x = pts[start : start + rows, 0:1]
        y = pts[start : start + rows, 1:2]
        crosses = (y0 > y) != (y1 > y)
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        hits = (crosses & (x < x_at)).to(torch.float64)
        counts = (hits @ one_hot).to(torch.int64)  # exact: counts are small integers
        out[start : start + rows] = (counts % 2 == 1).any(dim=1)
    return out.reshape(shape)


def dac_polygons(
    trajectories: Tensor | np.ndarray,
    polygons: Sequence[DrivableArea | np.ndarray],
    k: int = 6,
) -> Tensor:
    """``[N]`` float64 drivable-area compliance against drivable-area polygons (**ours**, AV2).

    Args:
        trajectories: ``[N, K, T, 2]`` city-frame predictions, in the order to be scored.
        polygons: the scene's drivable areas (``DrivableArea`` or ``[P, 2]`` arrays).
        k: the first ``min(k, K)`` trajectories count.
    """
    traj = _first_modes(trajectories, k)
    return _dac_from_points(points_in_polygons(traj, polygons))
