"""Drivable-area compliance on a hand-built raster and hand-built polygons."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajbench.geometry import points_in_polygon
from trajbench.metrics import dac_polygons, dac_raster, points_in_polygons, raster_drivable
from trajbench.scene import DrivableArea, DrivableRaster

# 4 rows x 5 cols; city = image + (10, 20): cell (col c, row r) is city (10 + c, 20 + r).
MASK = np.array(
    [
        [1, 1, 1, 1, 1],
        [1, 1, 1, 0, 1],
        [1, 1, 1, 1, 1],
        [0, 0, 1, 1, 1],
    ],
    dtype=np.uint8,
)
SHIFT = np.array([[1.0, 0.0, 10.0], [0.0, 1.0, 20.0], [0.0, 0.0, 1.0]])
RASTER = DrivableRaster(mask=MASK, city_to_image=np.linalg.inv(SHIFT))


def _lookup(points, raster: DrivableRaster = RASTER, **kw) -> list[bool]:
    pts = torch.tensor(points, dtype=torch.float64)
    return raster_drivable(pts, raster, **kw).tolist()


def test_rounding_to_whole_metres() -> None:
    assert _lookup([[12.4, 21.4], [13.0, 21.0], [12.6, 21.4]]) == [True, False, False]
    # half to even (numpy's round): 12.5 -> 12 (col 2, drivable), not 13 (col 3, not)
    assert _lookup([[12.5, 21.0]]) == [True]
    # 13.5 -> 14 (col 4, drivable): rounding, not flooring (col 3)
    assert _lookup([[13.5, 21.0]]) == [True]
    assert _lookup([[12.0, 23.0], [11.0, 23.0], [11.4, 22.6]]) == [True, False, False]


def test_off_image_and_the_argoverse_border_rule() -> None:
    off = [[15.0, 21.0], [9.0, 21.0], [12.0, 24.0], [12.0, 19.0], [9.4, 21.0]]
    assert _lookup(off) == [False] * 5
    assert _lookup(off, argoverse_indexing=False) == [False] * 5
    border = [[10.0, 22.0], [12.0, 20.0], [9.6, 21.0]]  # column 0, row 0, col 0 after rounding
    assert _lookup(border) == [False, False, False]  # argoverse looks up indices > 0 only
    assert _lookup(border, argoverse_indexing=False) == [True, True, True]


def _argoverse_reference(points: np.ndarray, mask: np.ndarray, city_to_image: np.ndarray):
    """The argoverse lookup written out point by point (round, SE(2), astype, > 0 bounds)."""
    inv = city_to_image
    out = []
    for p in points:
        c = np.round(p).astype(np.int64).astype(np.float64)
        col, row = (inv[:2, :2] @ c + inv[:2, 2]).astype(np.int64)
        inside = 0 < row < mask.shape[0] and 0 < col < mask.shape[1]
        out.append(bool(inside and mask[row, col] == 1))
    return out


@pytest.mark.parametrize("angle", [np.pi / 2, 0.5236, -2.0])
def test_rotated_raster_matches_a_pointwise_reference(angle: float) -> None:
    rng = np.random.default_rng(3)
    mask = (rng.random((12, 9)) < 0.6).astype(np.uint8)
    c, s = np.cos(angle), np.sin(angle)
    m = np.array([[c, -s, 30.0], [s, c, 20.0], [0.0, 0.0, 1.0]])
    raster = DrivableRaster(mask=mask, city_to_image=np.linalg.inv(m))
    img = rng.uniform(-2, 14, size=(2000, 2))
    pts = img @ m[:2, :2].T + m[:2, 2]
    ours = raster_drivable(torch.from_numpy(pts), raster).tolist()
    assert ours == _argoverse_reference(pts, mask, np.linalg.inv(m))
    assert 200 < sum(ours) < 1800


def test_quarter_turn_by_hand() -> None:
    # city_x = 30 - row, city_y = 20 + col
    m = np.array([[0.0, -1.0, 30.0], [1.0, 0.0, 20.0], [0.0, 0.0, 1.0]])
    raster = DrivableRaster(mask=MASK, city_to_image=np.linalg.inv(m))
    assert _lookup([[28.2, 22.7], [27.0, 21.0]], raster) == [True, False]  # (3, 2) and (1, 3)


def test_dac_raster_first_k_in_list_order() -> None:
    on = [[12.0, 22.0], [13.0, 22.0]]
    traj = torch.tensor(
        [
            [on, [[12.0, 22.0], [13.0, 21.0]], [[15.0, 21.0], [12.0, 22.0]]],
            [on, on, on],
        ],
        dtype=torch.float64,
    )
    assert dac_raster(traj, RASTER, k=2).tolist() == [0.5, 1.0]
    assert dac_raster(traj, RASTER, k=3).tolist() == pytest.approx([1 / 3, 1.0])
    assert dac_raster(traj, RASTER, k=6).tolist() == pytest.approx([1 / 3, 1.0])
    assert dac_raster(traj, RASTER, k=1).tolist() == [1.0, 1.0]
    assert dac_raster(traj.numpy(), RASTER, k=2).tolist() == [0.5, 1.0]  # numpy input too


SQUARE_A = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
SQUARE_B = np.array([[3.0, 3.0], [6.0, 3.0], [6.0, 6.0], [3.0, 6.0], [3.0, 3.0]])  # closed ring
TRIANGLE = np.array([[10.0, 0.0], [12.0, 0.0], [11.0, 2.0]])
POLYGONS = [DrivableArea(1, SQUARE_A), DrivableArea(2, SQUARE_B), TRIANGLE]


def test_points_in_polygons_by_hand() -> None:
    pts = torch.tensor(
        [[1, 1], [5, 5], [3.5, 3.5], [8, 8], [11, 0.5], [11, 1.9], [10.1, 1.5], [-1, 2]],
        dtype=torch.float64,
    )
    expected = [True, True, True, False, True, True, False, False]
    assert points_in_polygons(pts, POLYGONS).tolist() == expected
    assert points_in_polygons(pts, []).tolist() == [False] * 8


def test_points_in_polygons_matches_geometry() -> None:
    rng = np.random.default_rng(4)
    polys = []
    for _ in range(7):
        ang = np.sort(rng.uniform(0, 2 * np.pi, size=rng.integers(3, 12)))
        rad = rng.uniform(1, 4, size=len(ang))
        polys.append(
            rng.uniform(-8, 8, size=2) + np.stack([np.cos(ang), np.sin(ang)], 1) * rad[:, None]
        )
    pts = rng.uniform(-12, 12, size=(3000, 2))
    expected = np.zeros(len(pts), dtype=bool)
    for poly in polys:
        expected |= points_in_polygon(pts, poly)
    assert points_in_polygons(torch.from_numpy(pts), polys).numpy().tolist() == expected.tolist()
    assert 300 < expected.sum() < 2700


def test_dac_polygons() -> None:
    inside = [[1.0, 1.0], [2.0, 2.0], [5.0, 5.0]]  # A, A, B
    leaves = [[1.0, 1.0], [8.0, 8.0], [2.0, 2.0]]
    traj = torch.tensor([[inside, leaves, inside], [leaves, leaves, inside]])
    assert dac_polygons(traj, POLYGONS).tolist() == pytest.approx([2 / 3, 1 / 3])
    assert dac_polygons(traj, POLYGONS, k=2).tolist() == [0.5, 0.0]
    with pytest.raises(ValueError, match="trajectories"):
        dac_polygons(traj[0], POLYGONS)
