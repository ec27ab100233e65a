"""Planar polyline helpers for the synthetic generator (numpy only, float64, any 2-D frame).

Conventions: a polyline is ``[P, 2]``; arc length ``s`` starts at 0 at its first point; the left
normal of a direction ``(dx, dy)`` is ``(-dy, dx)`` (positive offsets move to the left).

The generator calls these helpers hundreds of thousands of times on arrays of a few dozen
points, where numpy's per-call overhead dominates. `linspace`, `gradient`, `unwrap` and the
bodies below therefore spell out exactly the floating-point operations of ``np.linspace``,
``np.gradient`` (unit spacing, first-order edges) and ``np.unwrap`` without their argument
handling: the results are bit-identical (tests/datasets/synthetic/test_synth_scenes.py compares
them), so the generated files do not change.
"""

from __future__ import annotations

import math

import numpy as np

_PI = math.pi


def linspace(start: float, stop: float, num: int) -> np.ndarray:
    """``np.linspace(start, stop, num)`` for scalar ends (same values, bit for bit)."""
    start, stop = float(start), float(stop)
    y = np.arange(num, dtype=np.float64)
    delta = stop - start
    if num > 1:
        div = num - 1
        step = delta / div
        if step == 0:
            y /= div
            y *= delta
        else:
            y *= step
    else:
        y = y * delta
    y += start
    if num > 1:
        y[-1] = stop
    return y


def gradient(f: np.ndarray) -> np.ndarray:
    """``np.gradient(f, axis=0)`` with unit spacing for float64 ``f [P, ...]``, ``P >= 2``."""
    if len(f) < 2:
        return np.gradient(f, axis=0)  # raises like numpy
    out = np.empty(f.shape)
    out[1:-1] = (f[2:] - f[:-2]) / 2.0
    out[0] = f[1] - f[0]
    out[-1] = f[-1] - f[-2]
    return out


def unwrap(p: np.ndarray) -> np.ndarray:
    """``np.unwrap(p)`` (period 2 pi) for a float64 ``p [P]``."""
    dd = p[1:] - p[:-1]
    ddmod = np.mod(dd - -_PI, 2 * _PI) + -_PI
    np.copyto(ddmod, _PI, where=(ddmod == -_PI) & (dd > 0))
    ph_correct = ddmod - dd
    np.copyto(ph_correct, 0, where=np.abs(dd) < _PI)
    up = np.array(p, dtype=np.float64)
    up[1:] = p[1:] + ph_correct.cumsum()
    return up


def arclength(poly: np.ndarray) -> np.ndarray:
    """Cumulative arc length ``[P]`` of ``poly [P, 2]``."""
    if len(poly) < 2:
        return np.zeros(1)
    d = poly[1:] - poly[:-1]
    out = np.empty(len(poly))
    out[0] = 0.0
    np.cumsum(np.hypot(d[:, 0], d[:, 1]), out=out[1:])
    return out


def at_distance(poly: np.ndarray, cum: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points ``[..., 2]`` at arc lengths ``s [...]`` along ``poly`` (``cum`` from `arclength`).

    Distances outside ``[0, length]`` extrapolate linearly along the first / last segment.
    """
    s = np.asarray(s, dtype=np.float64)
    out = np.empty(s.shape + (2,))
    out[..., 0] = np.interp(s, cum, poly[:, 0])
    out[..., 1] = np.interp(s, cum, poly[:, 1])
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
    n = max(min_points, math.ceil(cum[-1] / spacing) + 1)
    return at_distance(poly, cum, linspace(0.0, cum[-1], n))


def tangents(poly: np.ndarray) -> np.ndarray:
    """Unit tangents ``[P, 2]`` (central differences, one-sided at the ends)."""
    d = gradient(poly)
    return d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]


def headings(poly: np.ndarray) -> np.ndarray:
    """Tangent headings ``[P]`` (rad) of ``poly``."""
    t = tangents(poly)
    return np.arctan2(t[:, 1], t[:, 0])


def offset(poly: np.ndarray, d: float | np.ndarray) -> np.ndarray:
    """Shift ``poly`` by ``d`` metres along its left normal (``d`` scalar or ``[P]``)."""
    return poly + np.asarray(d, dtype=np.float64)[..., None] * left_normals(poly)


def left_normals(poly: np.ndarray) -> np.ndarray:
    """Unit left normals ``[P, 2]`` of ``poly`` (what `offset` shifts along)."""
    t = tangents(poly)
    normal = np.empty_like(t)
    normal[:, 0] = -t[:, 1]
    normal[:, 1] = t[:, 0]
    return normal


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
    u = _BEZIER_U
    pts = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * c0 + 3 * (1 - u) * u**2 * c1 + u**3 * p1
    return resample(pts, spacing)


_BEZIER_U = np.linspace(0.0, 1.0, 64)[:, None]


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
    axis = axis % x.ndim
    n = x.shape[axis]
    # edge padding, a leading zero and a running sum along `axis`, built in one buffer
    shape = list(x.shape)
    shape[axis] = n + 2 * half + 1
    c = np.empty(shape)
    lead = (slice(None),) * axis
    c[lead + (slice(0, 1),)] = 0.0
    c[lead + (slice(1, half + 1),)] = x[lead + (slice(0, 1),)]
    c[lead + (slice(half + 1, half + 1 + n),)] = x
    c[lead + (slice(half + 1 + n, None),)] = x[lead + (slice(n - 1, n),)]
    np.cumsum(c[lead + (slice(1, None),)], axis=axis, out=c[lead + (slice(1, None),)])
    return (c[lead + (slice(width, width + n),)] - c[lead + (slice(0, n),)]) / width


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
