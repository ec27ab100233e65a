"""Planar polyline helpers for the synthetic generator (numpy only, float64, any 2-D frame).

Conventions: a polyline is ``[P, 2]``; arc length ``s`` starts at 0 at its first point; the left
normal of a direction ``(dx, dy)`` is ``(-dy, dx)`` (positive offsets move to the left).
"""

from __future__ import annotations

import numpy as np


def arclength(poly: np.ndarray) -> np.ndarray:
    """Cumulative arc length ``[P]`` of ``poly [P, 2]``."""
    step = np.hypot(*np.diff(poly, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(step)])


def at_distance(poly: np.ndarray, cum: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points ``[..., 2]`` at arc lengths ``s [...]`` along ``poly`` (``cum`` from `arclength`).

    Distances outside ``[0, length]`` extrapolate linearly along the first / last segment.
    """
    s = np.asarray(s, dtype=np.float64)
    x = np.interp(s, cum, poly[:, 0])
    y = np.interp(s, cum, poly[:, 1])
    out = np.stack([x, y], axis=-1)
    if len(poly) >= 2:
        before, after = s < 0.0, s > cum[-1]
        if before.any():
            d0 = _unit(poly[1] - poly[0])
            out[before] = poly[0] + s[before][:, None] * d0
        if after.any():
            d1 = _unit(poly[-1] - poly[-2])
            out[after] = poly[-1] + (s[after] - cum[-1])[:, None] * d1
    return out


def resample(poly: np.ndarray, spacing: float, min_points: int = 2) -> np.ndarray:
    """Resample ``poly`` to equally spaced points (about `spacing` metres apart, ends kept)."""
    cum = arclength(poly)
    n = max(min_points, int(np.ceil(cum[-1] / spacing)) + 1)
    return at_distance(poly, cum, np.linspace(0.0, cum[-1], n))


def tangents(poly: np.ndarray) -> np.ndarray:
    """Unit tangents ``[P, 2]`` (central differences, one-sided at the ends)."""
    d = np.gradient(poly, axis=0)
    return d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]


def headings(poly: np.ndarray) -> np.ndarray:
    """Tangent headings ``[P]`` (rad) of ``poly``."""
    t = tangents(poly)
    return np.arctan2(t[:, 1], t[:, 0])


def offset(poly: np.ndarray, d: float | np.ndarray) -> np.ndarray:
    """Shift ``poly`` by ``d`` metres along its left normal (``d`` scalar or ``[P]``)."""
    t = tangents(poly)
    normal = np.stack([-t[:, 1], t[:, 0]], axis=-1)
    return poly + np.asarray(d, dtype=np.float64)[..., None] * normal


def curve(
    start: np.ndarray, heading: float, pieces: list[tuple[float, float]], step: float = 0.5
) -> np.ndarray:
    """Integrate a path of constant-curvature pieces ``[(length m, curvature 1/m), ...]``.

    Returns ``[P, 2]`` points every `step` metres (last point exact), starting at ``start [2]``
    with tangent ``heading`` (rad).
    """
    ks, ls = [], []
    for length, k in pieces:
        n = max(1, int(round(length / step)))
        ks.append(np.full(n, k))
        ls.append(np.full(n, length / n))
    kappa, lengths = np.concatenate(ks), np.concatenate(ls)
    dtheta = kappa * lengths
    theta_end = heading + np.cumsum(dtheta)
    theta_mid = theta_end - 0.5 * dtheta
    steps = lengths[:, None] * np.stack([np.cos(theta_mid), np.sin(theta_mid)], axis=-1)
    return np.concatenate([start[None], start + np.cumsum(steps, axis=0)])


def bezier(
    p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray, spacing: float = 1.0
) -> np.ndarray:
    """Cubic Bezier ``[P, 2]`` from ``p0`` (unit direction ``d0``) to ``p1`` (arriving along
    ``d1``).

    Control points sit at 40 % of the chord length along the end directions, a close match of a
    circular arc for turns up to about 90 degrees. The result is resampled to `spacing`.
    """
    k = 0.4 * float(np.hypot(*(p1 - p0)))
    c0, c1 = p0 + k * d0, p1 - k * d1
    u = np.linspace(0.0, 1.0, 64)[:, None]
    pts = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * c0 + 3 * (1 - u) * u**2 * c1 + u**3 * p1
    return resample(pts, spacing)


def curvature(poly: np.ndarray) -> np.ndarray:
    """Signed curvature ``[P]`` (1/m) of an (about) equally spaced polyline."""
    h = np.unwrap(headings(poly))
    cum = arclength(poly)
    ds = np.maximum(np.gradient(cum), 1e-6)
    return np.gradient(h) / ds


def moving_average(x: np.ndarray, width: int, axis: int = -1) -> np.ndarray:
    """Centred moving average of odd `width` along `axis` with edge padding (same shape)."""
    if width <= 1:
        return x
    half = width // 2
    pad = [(0, 0)] * x.ndim
    pad[axis] = (half, half)
    xp = np.pad(x, pad, mode="edge")
    c = np.cumsum(xp, axis=axis, dtype=np.float64)
    zero = np.zeros_like(np.take(c, [0], axis=axis))
    c = np.concatenate([zero, c], axis=axis)
    n = x.shape[axis]
    return (
        np.take(c, np.arange(width, width + n), axis=axis) - np.take(c, np.arange(n), axis=axis)
    ) / width


def rasterize(
    polygons: list[np.ndarray], x0: float, y0: float, width: int, height: int
) -> np.ndarray:
    """Fill ``polygons`` (each ``[P, 2]``, implicitly closed) on a 1 m grid; uint8 ``[H, W]``.

    Cell ``[row, col]`` covers ``x in [x0 + col, x0 + col + 1)``, ``y in [y0 + row, y0 + row + 1)``
    and is set when its centre is inside a polygon (even-odd rule per polygon, union over
    polygons). Scanline fill: one ``[rows, edges]`` crossing table per polygon.
    """
    mask = np.zeros((height, width), dtype=np.uint8)
    for poly in polygons:
        px, py = poly[:, 0] - x0, poly[:, 1] - y0
        r_lo = max(0, int(np.floor(py.min())))
        r_hi = min(height, int(np.ceil(py.max())) + 1)
        if r_lo >= r_hi:
            continue
        yc = np.arange(r_lo, r_hi) + 0.5
        ax, ay, bx, by = px, py, np.roll(px, -1), np.roll(py, -1)
        crosses = (ay[None] > yc[:, None]) != (by[None] > yc[:, None])
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = ax[None] + (yc[:, None] - ay[None]) * (bx - ax)[None] / (by - ay)[None]
        xs = np.where(crosses, xs, np.inf)
        xs.sort(axis=1)
        n_pairs = xs.shape[1] // 2
        starts, ends = xs[:, 0 : 2 * n_pairs : 2], xs[:, 1 : 2 * n_pairs : 2]
        ok = np.isfinite(ends)
        # cells whose centre c + 0.5 lies in [start, end)
        c0 = np.clip(np.ceil(starts - 0.5), 0, width).astype(np.int64)
        c1 = np.clip(np.ceil(ends - 0.5), 0, width).astype(np.int64)
        diff = np.zeros((len(yc), width + 1), dtype=np.int32)
        rows = np.broadcast_to(np.arange(len(yc))[:, None], ok.shape)
        np.add.at(diff, (rows[ok], c0[ok]), 1)
        np.add.at(diff, (rows[ok], c1[ok]), -1)
        inside = np.cumsum(diff[:, :width], axis=1) > 0
        mask[r_lo:r_hi] |= inside.astype(np.uint8)
    return mask


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.hypot(*v)), 1e-9)
