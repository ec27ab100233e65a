"""Motion headings, finite-difference kinematics and their histogram divergence (city frame).

One heading rule serves the environment (step by step) and the metrics (whole trajectories), so
a log replay reproduces the log's headings exactly: the heading is the direction of the last
displacement when it is longer than ``min_step`` metres, else the previous heading is held.
"""

from __future__ import annotations

import numpy as np

from trajbench.geometry import wrap_angle

#: displacement (m per step) below which the heading is held (0.5 m/s at 10 Hz)
MIN_HEADING_STEP = 0.05

#: fixed histogram bin edges of the realism metrics (values outside are clipped into the ends)
BINS: dict[str, np.ndarray] = {
    "speed": np.linspace(0.0, 40.0, 81),  # m/s
    "accel": np.linspace(-10.0, 10.0, 81),  # m/s^2 (longitudinal: change of speed)
    "jerk": np.linspace(-50.0, 50.0, 101),  # m/s^3
    "yaw_rate": np.linspace(-1.5, 1.5, 61),  # rad/s
}
#: steps of history a kinematic value needs (jerk: 3 differences back)
KINEMATIC_CONTEXT = 3


def step_heading(prev_heading: np.ndarray, prev_pos: np.ndarray, new_pos: np.ndarray,
                 min_step: float = MIN_HEADING_STEP) -> np.ndarray:
    """``[N]`` headings after moving from ``prev_pos [N, 2]`` to ``new_pos [N, 2]`` (city frame)."""
    d = new_pos - prev_pos
    moved = np.hypot(d[..., 0], d[..., 1]) > min_step
    return np.where(moved, np.arctan2(d[..., 1], d[..., 0]), prev_heading)


def log_headings(positions: np.ndarray, valid: np.ndarray, lookahead: np.ndarray,
                 min_step: float = MIN_HEADING_STEP) -> np.ndarray:
    """``[N, T]`` headings of logged tracks ``positions [N, T, 2]`` / ``valid [N, T]`` by the
    `step_heading` rule (city frame).

    Until a track first moves more than `min_step` in one step, it gets the direction of that
    first move, searched among its steps before ``lookahead [N]`` (0 if none): pass the start
    step for the controlled agents, so that their initial heading never peeks at the future.
    """
    n, t = valid.shape
    d = np.diff(positions, axis=1)
    moved = valid[:, 1:] & valid[:, :-1] & (np.hypot(d[..., 0], d[..., 1]) > min_step)
    angle = np.arctan2(d[..., 1], d[..., 0])
    current = np.zeros(n)
    for i in range(n):
        first = np.flatnonzero(moved[i, : max(int(lookahead[i]), 0)])
        if len(first):
            current[i] = angle[i, first[0]]
    out = np.empty((n, t))
    out[:, 0] = current
    for k in range(1, t):
        current = np.where(moved[:, k - 1], angle[:, k - 1], current)
        out[:, k] = current
    return out


def kinematics(positions: np.ndarray, headings: np.ndarray, timestamps: np.ndarray,
               steps: int) -> dict[str, np.ndarray]:
    """Speed, acceleration, jerk and yaw rate ``[N, steps]`` at the last `steps` time steps.

    ``positions [N, S, 2]`` and ``headings [N, S]`` (city frame) and ``timestamps [S]`` (s) must
    reach at least ``KINEMATIC_CONTEXT`` steps before the first evaluated one. Speed is the step
    length over the step time, acceleration its change, jerk the change of that; yaw rate the
    wrapped heading change over the step time.
    """
    if positions.shape[1] < steps + KINEMATIC_CONTEXT + 1:
        raise ValueError(f"kinematics of {steps} steps need {steps + KINEMATIC_CONTEXT + 1} "
                         f"positions, got {positions.shape[1]}")
    dt = np.diff(np.asarray(timestamps, dtype=np.float64))
    d = np.diff(positions, axis=1)
    speed = np.hypot(d[..., 0], d[..., 1]) / dt
    accel = np.diff(speed, axis=1) / dt[1:]
    jerk = np.diff(accel, axis=1) / dt[2:]
    yaw_rate = wrap_angle(np.diff(headings, axis=1)) / dt
    return {"speed": speed[:, -steps:], "accel": accel[:, -steps:], "jerk": jerk[:, -steps:],
            "yaw_rate": yaw_rate[:, -steps:]}


def histogram(values: np.ndarray, name: str) -> np.ndarray:
    """Counts ``[B]`` (int64) of `values` in the fixed bins ``BINS[name]`` (clipped to range)."""
    edges = BINS[name]
    flat = np.clip(np.asarray(values, dtype=np.float64).ravel(), edges[0], edges[-1])
    counts, _ = np.histogram(flat[np.isfinite(flat)], bins=edges)
    return counts.astype(np.int64)


def jensen_shannon(p_counts: np.ndarray, q_counts: np.ndarray) -> float | None:
    """Jensen-Shannon divergence (base 2, in [0, 1]) of two histograms; None if one is empty."""
    p = np.asarray(p_counts, dtype=np.float64)
    q = np.asarray(q_counts, dtype=np.float64)
    if p.sum() <= 0 or q.sum() <= 0:
        return None
    p, q = p / p.sum(), q / q.sum()
    m = 0.5 * (p + q)

    def kl(a: np.ndarray) -> float:
        nz = a > 0
        return float(np.sum(a[nz] * np.log2(a[nz] / m[nz])))

    return max(0.0, 0.5 * kl(p) + 0.5 * kl(q))
