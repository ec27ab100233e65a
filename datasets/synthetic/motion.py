"""Motion models: vectorised car following along paths, walking pedestrians, measurement noise.

Vehicles (and cyclists) move along their `Path` with the Intelligent Driver Model (IDM): each
step, every agent accelerates towards its desired speed, capped by the path's curvature speed
envelope, and brakes for the nearest agent ahead on its current or next lane and for an active
stop line (a red light, or a stop sign until it has waited there). All agents advance together:
the loop runs over time steps only, each step being a handful of ``[N]`` / ``[N, N]`` numpy ops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajbench.datasets.synthetic import polylines as pl
from trajbench.datasets.synthetic.routes import Path

A_MIN = -8.0  # hardest braking (m/s^2)
LEADER_EVERY = 4  # steps between leader searches


@dataclass
class Drivers:
    """Per-agent IDM parameters and controls for ``N`` agents over ``S`` simulation steps.

    ``v_des [N, S]`` desired speed (m/s); ``a_max``, ``b_comf`` (m/s^2), ``headway`` (s),
    ``gap_min`` (m), ``length`` (m) are ``[N]``; ``s0``, ``v0`` the initial arc length and
    speed. ``red_from`` / ``red_until`` ``[N]`` bound the step interval in which the agent's
    light is red (empty when ``red_from >= red_until``); ``stop_wait [N]`` steps to wait at a
    stop sign; ``a_noise [N, S]`` an additive acceleration perturbation.
    """

    v_des: np.ndarray
    a_max: np.ndarray
    b_comf: np.ndarray
    headway: np.ndarray
    gap_min: np.ndarray
    length: np.ndarray
    s0: np.ndarray
    v0: np.ndarray
    red_from: np.ndarray
    red_until: np.ndarray
    stop_wait: np.ndarray
    a_noise: np.ndarray
    a_lat: np.ndarray


def simulate(paths: list[Path], drv: Drivers, times: np.ndarray) -> np.ndarray:
    """Arc lengths ``[N, S]`` of every agent at ``times [S]`` (s) along its path."""
    n, steps = len(paths), len(times)
    out = np.zeros((n, steps))
    if n == 0:
        return out
    g_max = max(len(p.cum) for p in paths)
    env = np.zeros((n, g_max))
    k_max = max(len(p.lane_ids) for p in paths)
    lane_ids = np.full((n, k_max + 1), -1, dtype=np.int64)
    enter = np.full((n, k_max + 1), np.inf)
    origin = np.zeros((n, k_max + 1))
    for i, p in enumerate(paths):
        e = p.speed_limit(drv.a_lat[i], 1.6)
        env[i, : len(e)], env[i, len(e) :] = e, e[-1]
        k = len(p.lane_ids)
        lane_ids[i, :k], enter[i, :k], origin[i, :k] = p.lane_ids, p.lane_enter, p.lane_origin
    enter[:, 0] = -np.inf  # agents before the path start count as on their first lane
    stop_s = np.array([p.stop_s for p in paths])
    is_light = np.array([p.control == "light" for p in paths])
    is_stop = np.array([p.control == "stop" for p in paths])
    rows = np.arange(n)
    s, v = drv.s0.astype(np.float64).copy(), drv.v0.astype(np.float64).copy()
    committed = np.zeros(n, dtype=bool)
    waited = np.zeros(n)
    released = np.zeros(n, dtype=bool)
    inv_ab = 1.0 / (2.0 * np.sqrt(drv.a_max * drv.b_comf))
    half = 0.5 * (drv.length[:, None] + drv.length[None, :])
    no_self = ~np.eye(n, dtype=bool)
    # per-step inputs as contiguous [S, N] rows
    step_idx = np.arange(steps)[:, None]
    red_all = (step_idx >= drv.red_from) & (step_idx < drv.red_until) & is_light
    newly_red = red_all & ~np.concatenate([np.zeros((1, n), dtype=bool), red_all[:-1]])
    v_des = np.ascontiguousarray(drv.v_des.T)
    noise = np.ascontiguousarray(drv.a_noise.T)
    env_flat, env_row = env.ravel(), rows * g_max
    a_max, headway, gap_min = drv.a_max, drv.headway, drv.gap_min
    out_t = np.empty((steps, n))
    lead, shift, half_lead = rows.copy(), np.full(n, np.inf), np.zeros(n)
    for t in range(steps):
        out_t[t] = s
        if t == steps - 1:
            break
        dt = times[t + 1] - times[t]
        if t % LEADER_EVERY == 0:
            lead, shift = _leaders(s, enter, lane_ids, origin, rows, no_self)
            half_lead = half[rows, lead]
        g_lead = np.maximum(s[lead] + shift - s - half_lead, 0.1)
        # stop line: red light (unless committed when it turned red) or stop sign until released
        g_stop = stop_s - s - 1.0
        red = red_all[t]
        committed |= newly_red[t] & (g_stop < v * v / 6.0 + 0.5)
        waited += (g_stop < 3.0) & (v < 0.3) & is_stop
        released |= waited >= drv.stop_wait
        active = ((red & ~committed) | (is_stop & ~released)) & (g_stop > -0.5)
        # IDM
        idx = np.minimum(np.maximum((s + v).astype(np.int64), 0), g_max - 1)
        v_free = np.maximum(np.minimum(v_des[t], env_flat[env_row + idx]), 0.5)
        free = 1.0 - (v / v_free) ** 4
        star = gap_min + np.maximum(v * headway + v * (v - v[lead]) * inv_ab, 0.0)
        inter = (star / g_lead) ** 2
        star_stop = 0.5 + 0.5 * v * headway + v * v * inv_ab
        inter_stop = np.where(active, (star_stop / np.maximum(g_stop, 0.1)) ** 2, 0.0)
        acc = a_max * (free - np.maximum(inter, inter_stop)) + noise[t]
        acc = np.minimum(np.maximum(acc, A_MIN), a_max)
        v_new = np.maximum(v + acc * dt, 0.0)
        s = s + 0.5 * (v + v_new) * dt
        v = v_new
    return out_t.T.copy()


def _leaders(
    s: np.ndarray,
    enter: np.ndarray,
    lane_ids: np.ndarray,
    origin: np.ndarray,
    rows: np.ndarray,
    no_self: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest agent ahead on each agent's current or next lane.

    Returns the leader index ``[N]`` and ``shift [N]`` such that the leader's position in the
    follower's path coordinate is ``s[lead] + shift`` (inf when there is no leader).
    """
    k = np.sum(s[:, None] >= enter, axis=1) - 1
    cur, nxt = lane_ids[rows, k], lane_ids[rows, k + 1]
    o_cur, o_nxt = origin[rows, k], origin[rows, k + 1]
    same = cur[None, :] == cur[:, None]
    on_next = (cur[None, :] == nxt[:, None]) & (nxt[:, None] >= 0)
    # shift[n, m]: add to s[m] to express it in n's path coordinate
    shift = (
        np.where(same, o_cur[:, None], np.where(on_next, o_nxt[:, None], np.inf)) - o_cur[None, :]
    )
    rel = s[None, :] + shift - s[:, None]
    rel = np.where((rel > 0) & no_self, rel, np.inf)
    lead = np.argmin(rel, axis=1)
    none = np.isinf(rel[rows, lead])
    return lead, np.where(none, np.inf, shift[rows, lead])


def walk(
    path: np.ndarray,
    times: np.ndarray,
    speed: float,
    s0: float,
    rng: np.random.Generator,
    pause_at: float | None = None,
    pause: float = 0.0,
) -> np.ndarray:
    """Arc lengths ``[S]`` of a pedestrian along ``path [P, 2]``, optionally pausing `pause` s
    when reaching arc length `pause_at` (e.g. the kerb before a crossing)."""
    dt = np.diff(times, prepend=times[0])
    wobble = pl.moving_average(rng.normal(0.0, 0.25 * speed, len(times)), 9)
    v = np.maximum(speed + wobble, 0.05)
    s = s0 + np.cumsum(v * dt)
    if pause_at is not None and pause > 0 and s[-1] > pause_at > s0:
        t_arr = times[np.searchsorted(s, pause_at)]
        rel = times - t_arr
        shifted = np.interp(times - pause, times, s)
        s = np.where(rel < 0, s, np.where(rel < pause, pause_at, shifted))
        s = np.maximum.accumulate(s)
    return s


def smooth_noise(
    rng: np.random.Generator, shape: tuple[int, ...], sigma: np.ndarray | float, width: int = 7
) -> np.ndarray:
    """Temporally correlated Gaussian noise ``shape = [N, T, ...]`` with std ``sigma [N]``."""
    x = pl.moving_average(rng.normal(0.0, 1.0, shape), width, axis=1) * np.sqrt(width)
    sig = np.asarray(sigma, dtype=np.float64).reshape((-1,) + (1,) * (len(shape) - 1))
    return x * sig


def kinematics(
    positions: np.ndarray, times: np.ndarray, fallback_heading: np.ndarray, v_min: float = 0.8
) -> tuple[np.ndarray, np.ndarray]:
    """Velocities ``[N, T, 2]`` (derivative of ``positions [N, T, 2]``) and headings ``[N, T]``.

    The heading is the direction of motion where the speed exceeds `v_min` and
    ``fallback_heading [N, T]`` (e.g. the path tangent) elsewhere.
    """
    if positions.shape[1] < 2:
        return np.zeros_like(positions), fallback_heading.copy()
    vel = np.gradient(positions, times, axis=1)
    speed = np.hypot(vel[..., 0], vel[..., 1])
    moving = np.arctan2(vel[..., 1], vel[..., 0])
    # blend smoothly between the two around v_min to avoid jumps
    w = np.clip((speed - 0.5 * v_min) / (0.5 * v_min), 0.0, 1.0)
    diff = np.angle(np.exp(1j * (moving - fallback_heading)))
    return vel, fallback_heading + w * diff
