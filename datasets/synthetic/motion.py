"""Motion models: vectorised car following along paths, walking pedestrians, measurement noise.

Vehicles (and cyclists) move along their `Path` with the Intelligent Driver Model (IDM): each
step, every agent accelerates towards its desired speed, capped by the path's curvature speed
envelope, and brakes for the nearest agent ahead on its current or next lane and for an active
stop line (a red light, or a stop sign until it has waited there). All agents advance together:
the loop runs over time steps only, each step being a handful of ``[N]`` / ``[N, N]`` numpy ops.

Scenes are independent, so `simulate_many` advances the agents of several scenes in the same
loop (the numpy calls of a step then cost about as much for 30 scenes as for one), with the
same floating-point operations per agent as `simulate`. A scene's drawing code asks for its
simulation by yielding a `SimJob` (a `Steps` generator): `run` answers one computation,
`run_many` answers the pending jobs of several computations with one `simulate_many` call.
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass
from typing import TypeVar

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


#: one simulation request: the agents' paths, their drivers and the times ``[S]`` (s)
SimJob = tuple[list[Path], Drivers, np.ndarray]
T = TypeVar("T")
#: a computation that needs simulations: yields `SimJob`s, is sent each job's arc lengths
Steps = Generator[SimJob, np.ndarray, T]


def run(steps: Steps[T]) -> T:
    """Run `steps` to the end, simulating each job it asks for on its own."""
    try:
        job = next(steps)
        while True:
            job = steps.send(simulate(*job))
    except StopIteration as stop:
        return stop.value


def run_many(computations: list[Steps[T]]) -> list[T]:
    """Run several independent `computations` in lockstep: the jobs they are waiting for are
    simulated together (`simulate_many`); the results are those `run` gives each of them."""
    results: list[T | None] = [None] * len(computations)
    pending: dict[int, SimJob] = {}

    def advance(i: int, value: np.ndarray | None) -> None:
        try:
            pending[i] = next(computations[i]) if value is None else computations[i].send(value)
        except StopIteration as stop:
            results[i] = stop.value

    for i in range(len(computations)):
        advance(i, None)
    while pending:
        order = list(pending)
        jobs = [pending.pop(i) for i in order]
        for i, out in zip(order, simulate_many(jobs), strict=True):
            advance(i, out)
    return results  # type: ignore[return-value]


def simulate(paths: list[Path], drv: Drivers, times: np.ndarray) -> np.ndarray:
    """Arc lengths ``[N, S]`` of every agent at ``times [S]`` (s) along its path."""
    return simulate_many([(paths, drv, times)])[0]


def simulate_many(jobs: list[SimJob]) -> list[np.ndarray]:
    """`simulate` of several independent scenes at once (arc lengths ``[N_j, S_j]`` per job).

    The scenes' agents are laid out side by side, ``B`` scenes of up to ``n`` agents, padded
    agents never leading anyone, so that every step costs one set of numpy calls for all the
    scenes: each agent goes through exactly the same floating-point operations as when its scene
    is simulated alone, and the results are identical.
    """
    out: list[np.ndarray | None] = [None] * len(jobs)
    groups: dict[int, list[int]] = {}
    for j, (paths, _, times) in enumerate(jobs):
        if paths:
            groups.setdefault(len(times), []).append(j)
        else:
            out[j] = np.zeros((0, len(times)))
    for members in groups.values():
        for j, s in zip(members, _simulate_group([jobs[j] for j in members]), strict=True):
            out[j] = s
    return out  # type: ignore[return-value]


def _simulate_group(jobs: list[SimJob]) -> list[np.ndarray]:
    """`simulate_many` for non-empty scenes with the same number of steps."""
    b = len(jobs)
    counts = [len(paths) for paths, _, _ in jobs]
    n = max(counts)
    steps = len(jobs[0][2])
    total = b * n
    real = np.zeros((b, n), dtype=bool)
    for j, c in enumerate(counts):
        real[j, :c] = True
    flat_real = real.ravel()
    all_paths = [p for paths, _, _ in jobs for p in paths]
    g_max = max(len(p.cum) for p in all_paths)
    k_max = max(len(p.lane_ids) for p in all_paths)
    env = np.ones((total, g_max))
    lane_ids = np.full((total, k_max + 1), -1, dtype=np.int64)
    lane_ids[~flat_real] = -2  # padding: a lane of its own
    enter = np.full((total, k_max + 1), np.inf)
    origin = np.zeros((total, k_max + 1))
    stop_s = np.full(total, np.inf)
    is_light = np.zeros(total, dtype=bool)
    is_stop = np.zeros(total, dtype=bool)
    # drivers of the padding: moderate values, never used by a real agent
    par = {name: np.ones(total) for name in ("a_max", "b_comf", "headway", "gap_min", "length")}
    par["gap_min"][:] = 2.0
    par["length"][:] = 4.0
    s0, v0, stop_wait = np.zeros(total), np.zeros(total), np.ones(total)
    red_from, red_until = np.zeros(total), np.zeros(total)
    v_des = np.ones((steps, total))
    noise = np.zeros((steps, total))
    dts = np.zeros((steps - 1, total))
    for j, (paths, drv, times) in enumerate(jobs):
        a, c = j * n, j * n + counts[j]
        for i, p in enumerate(paths):
            e = p.speed_limit(drv.a_lat[i], 1.6)
            env[a + i, : len(e)], env[a + i, len(e) :] = e, e[-1]
            k = len(p.lane_ids)
            lane_ids[a + i, :k] = p.lane_ids
            enter[a + i, :k], origin[a + i, :k] = p.lane_enter, p.lane_origin
        stop_s[a:c] = [p.stop_s for p in paths]
        is_light[a:c] = [p.control == "light" for p in paths]
        is_stop[a:c] = [p.control == "stop" for p in paths]
        for name, arr in par.items():
            arr[a:c] = getattr(drv, name)
        s0[a:c], v0[a:c], stop_wait[a:c] = drv.s0, drv.v0, drv.stop_wait
        red_from[a:c], red_until[a:c] = drv.red_from, drv.red_until
        v_des[:, a:c] = drv.v_des.T
        noise[:, a:c] = drv.a_noise.T
        dts[:, a:c] = (times[1:] - times[:-1])[:, None]
    enter[:, 0] = -np.inf  # agents before the path start count as on their first lane
    a_max, headway, gap_min = par["a_max"], par["headway"], par["gap_min"]
    rows = np.arange(total)
    s, v = s0.copy(), v0.copy()
    committed = np.zeros(total, dtype=bool)
    waited = np.zeros(total)
    released = np.zeros(total, dtype=bool)
    inv_ab = 1.0 / (2.0 * np.sqrt(a_max * par["b_comf"]))
    length = par["length"].reshape(b, n)
    half = (0.5 * (length[:, :, None] + length[:, None, :])).reshape(total, n)
    # candidates a follower may follow: another real agent of its own scene
    follow = ~np.eye(n, dtype=bool)[None] & real[:, None, :]
    lane3 = lane_ids.reshape(b, n, -1)
    enter3, origin3 = enter.reshape(b, n, -1), origin.reshape(b, n, -1)
    base = (np.arange(b) * n).repeat(n)  # flat index of each agent's scene's first agent
    # per-step inputs as contiguous [S, N] rows
    step_idx = np.arange(steps)[:, None]
    red_all = (step_idx >= red_from) & (step_idx < red_until) & is_light
    newly_red = red_all & ~np.concatenate([np.zeros((1, total), dtype=bool), red_all[:-1]])
    env_flat, env_row = env.ravel(), rows * g_max
    # which stop-line rules can apply at all: scenes without any red light (stop sign) skip
    # that bookkeeping; a step without an active stop line skips the stop-line term (it is then
    # 0 and max(inter, 0) == inter), so the arithmetic of every agent is unchanged
    any_red, any_stop = bool(red_all.any()), bool(is_stop.any())
    no_stop = ~is_stop
    g_top = g_max - 1
    out_t = np.empty((steps, total))
    lead, shift, half_lead = rows.copy(), np.full(total, np.inf), np.zeros(total)
    stop_here = np.zeros(total, dtype=bool)
    for t in range(steps):
        out_t[t] = s
        if t == steps - 1:
            break
        dt = dts[t]
        if t % LEADER_EVERY == 0:
            local, shift = _leaders(s.reshape(b, n), enter3, lane3, origin3, follow)
            half_lead = half[rows, local]
            lead = base + local
        g_lead = s[lead]
        g_lead += shift
        g_lead -= s
        g_lead -= half_lead
        np.maximum(g_lead, 0.1, out=g_lead)
        # stop line: red light (unless committed when it turned red) or stop sign until released
        active = None
        if any_red or any_stop:
            g_stop = stop_s - s - 1.0
            if any_red:
                committed |= newly_red[t] & (g_stop < v * v / 6.0 + 0.5)
                stop_here = red_all[t] & ~committed
            if any_stop:
                waited += (g_stop < 3.0) & (v < 0.3) & is_stop
                released |= waited >= stop_wait
                stop_sign = ~(no_stop | released)
                stop_here = (stop_here | stop_sign) if any_red else stop_sign
            stop_here &= g_stop > -0.5
            if stop_here.any():
                active = stop_here
        # IDM
        idx = (s + v).astype(np.int64)
        np.maximum(idx, 0, out=idx)
        np.minimum(idx, g_top, out=idx)
        idx += env_row
        v_free = env_flat[idx]
        np.minimum(v_des[t], v_free, out=v_free)
        np.maximum(v_free, 0.5, out=v_free)
        free = v / v_free
        free **= 4
        np.subtract(1.0, free, out=free)
        star = v - v[lead]
        star *= v
        star *= inv_ab
        star += v * headway
        np.maximum(star, 0.0, out=star)
        star += gap_min
        inter = star / g_lead
        inter **= 2
        if active is not None:
            star_stop = 0.5 * v
            star_stop *= headway
            star_stop += 0.5
            star_stop += v * v * inv_ab
            inter_stop = np.where(active, (star_stop / np.maximum(g_stop, 0.1)) ** 2, 0.0)
            np.maximum(inter, inter_stop, out=inter)
        acc = free - inter
        acc *= a_max
        acc += noise[t]
        np.maximum(acc, A_MIN, out=acc)
        np.minimum(acc, a_max, out=acc)
        acc *= dt
        acc += v
        v_new = np.maximum(acc, 0.0, out=acc)
        step = v + v_new
        step *= 0.5
        step *= dt
        s = s + step
        v = v_new
    return [out_t[:, j * n : j * n + c].T.copy() for j, c in enumerate(counts)]


def _leaders(
    s: np.ndarray,
    enter: np.ndarray,
    lane_ids: np.ndarray,
    origin: np.ndarray,
    follow: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest agent ahead on each agent's current or next lane, in each of ``B`` scenes.

    ``s [B, N]``; ``enter``, ``lane_ids``, ``origin`` ``[B, N, K]``; ``follow [B, N, N]`` which
    agents each agent may follow. Returns the leader's index in its scene, flattened ``[B * N]``,
    and ``shift [B * N]`` such that the leader's position in the follower's path coordinate is
    ``s[lead] + shift`` (inf when there is no leader; the index is then 0).
    """
    k = np.sum(s[:, :, None] >= enter, axis=2) - 1
    at = k[:, :, None]
    cur = np.take_along_axis(lane_ids, at, axis=2)[:, :, 0]
    nxt = np.take_along_axis(lane_ids, at + 1, axis=2)[:, :, 0]
    o_cur = np.take_along_axis(origin, at, axis=2)[:, :, 0]
    o_nxt = np.take_along_axis(origin, at + 1, axis=2)[:, :, 0]
    same = cur[:, None, :] == cur[:, :, None]
    on_next = (cur[:, None, :] == nxt[:, :, None]) & (nxt[:, :, None] >= 0)
    # shift[b, n, m]: add to s[b, m] to express it in n's path coordinate
    shift = (
        np.where(same, o_cur[:, :, None], np.where(on_next, o_nxt[:, :, None], np.inf))
        - o_cur[:, None, :]
    )
    rel = s[:, None, :] + shift - s[:, :, None]
    rel = np.where((rel > 0) & follow, rel, np.inf)
    lead = np.argmin(rel, axis=2)[:, :, None]
    none = np.isinf(np.take_along_axis(rel, lead, axis=2))
    gap = np.where(none, np.inf, np.take_along_axis(shift, lead, axis=2))
    return lead.ravel(), gap.ravel()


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
