"""SE(2) convention and polyline interpolation."""

from __future__ import annotations

import math

import numpy as np

from trajbench.geometry import (
    from_frame,
    interpolate_along,
    points_in_polygon,
    rotation_matrix,
    to_frame,
    wrap_angle,
)


def test_heading_maps_onto_plus_x():
    rot = rotation_matrix(math.pi / 2)
    p = to_frame(np.array([[3.0, 5.0]]), np.array([3.0, 4.0]), rot)
    assert np.allclose(p, [[1.0, 0.0]])  # a point 1 m ahead along +y ends on +x
    assert np.allclose(from_frame(p, np.array([3.0, 4.0]), rot), [[3.0, 5.0]])


def test_interpolate_clamps_and_skips_duplicates():
    line = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 0.0], [2.0, 3.0]])
    out = interpolate_along(line, np.array([-1.0, 1.0, 2.0, 4.0, 9.0]))
    assert np.allclose(out, [[0, 0], [1, 0], [2, 0], [2, 2], [2, 3]])


def test_points_in_polygon_and_wrap():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    assert points_in_polygon(np.array([[1.0, 1.0], [3.0, 1.0]]), square).tolist() == [True, False]
    assert np.allclose(wrap_angle(np.array([3 * math.pi / 2, -3 * math.pi / 2])),
                       [-math.pi / 2, math.pi / 2])
