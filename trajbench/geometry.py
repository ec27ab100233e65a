"""Planar geometry: SE(2) frames and polyline resampling (numpy, float64 in, any float out).

Rotation convention (the reference's, section 0): a frame with origin ``o`` and angle ``theta``
maps row vectors as ``p' = (p - o) @ R(theta)`` with ``R(theta) = [[cos, -sin], [sin, cos]]``.
This rotates by ``-theta``, so a heading of ``theta`` maps onto ``+x``. The inverse is
``p = p' @ R(theta).T + o``.
"""

from __future__ import annotations

import numpy as np


def rotation_matrix(theta: float | np.ndarray) -> np.ndarray:
    """``R(theta) = [[cos, -sin], [sin, cos]]``; shape ``[..., 2, 2]`` for array input."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_frame(points: np.ndarray, origin: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Move ``points [..., 2]`` into the frame ``(origin [2], rot [2, 2])``: ``(p - o) @ R``."""
    return (points - origin) @ rot


def from_frame(points: np.ndarray, origin: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_frame`: ``p' @ R.T + o``."""
    return points @ rot.T + origin


def wrap_angle(theta: np.ndarray | float) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``."""
    return (np.asarray(theta) + np.pi) % (2.0 * np.pi) - np.pi


def polyline_lengths(polyline: np.ndarray) -> np.ndarray:
    """Cumulative arc length ``[P]`` of a polyline ``[P, 2]`` (starts at 0)."""
    steps = np.linalg.norm(np.diff(polyline, axis=0), axis=-1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def interpolate_along(polyline: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """Points ``[N, 2]`` at arc lengths ``distances [N]`` along ``polyline [P, 2]``.

    Distances are clamped to ``[0, length]`` (as shapely's ``interpolate`` does). A polyline whose
    points all coincide returns its first point.
    """
    polyline = np.asarray(polyline, dtype=np.float64)
    cum = polyline_lengths(polyline)
    total = cum[-1]
    d = np.clip(np.asarray(distances, dtype=np.float64), 0.0, total)
    if total <= 0.0 or len(polyline) == 1:
        return np.repeat(polyline[:1], len(d), axis=0)
    # Drop zero-length steps so that searchsorted is well defined.
    keep = np.concatenate([[True], np.diff(cum) > 0])
    cum, pts = cum[keep], polyline[keep]
    idx = np.clip(np.searchsorted(cum, d, side="right") - 1, 0, len(cum) - 2)
    seg_len = cum[idx + 1] - cum[idx]
    frac = (d - cum[idx]) / seg_len
    return pts[idx] + frac[:, None] * (pts[idx + 1] - pts[idx])


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd rule test of ``points [N, 2]`` against a closed ``polygon [P, 2]``; bool ``[N]``."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return np.count_nonzero(crosses & (x < x_at), axis=1) % 2 == 1
