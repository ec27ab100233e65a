"""Nearest-neighbour padding, the scene frame and the agent-local frames (sections 1.1 and 1.5).

Frame conventions follow the reference (``p' = (p - o) @ R(theta)``):

* AV1 scene frame: origin = focal position at the last observed step ``t_o``; angle = heading of
  the focal displacement ``p[t_o] - p[0]`` (not the instantaneous heading).
* AV1 agent-local frame: origin = the actor's scene-frame position at ``t_o``; angle = heading of
  its displacement ``p[t_o] - p[0]`` over the padded track (``atan2(0, 0) = 0`` for a stationary
  actor).
* AV2 scene frame / agent-local frame: origin = position at ``t_o``; angle = the dataset heading
  at ``t_o`` (nearest-neighbour padded).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajbench.geometry import rotation_matrix


def nearest_neighbour_pad(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid steps of ``values [N, T, ...]`` by forward then backward hold.

    Each missing step takes the last valid value before it; steps before the first valid one take
    the first valid value (the reference's ``padding_traj_nn``). Rows with no valid step are
    returned unchanged.
    """
    n, t = valid.shape
    steps = np.arange(t)
    last_seen = np.maximum.accumulate(np.where(valid, steps, -1), axis=1)
    first_seen = np.argmax(valid, axis=1)
    source = np.where(last_seen >= 0, last_seen, first_seen[:, None])
    return values[np.arange(n)[:, None], source]


@dataclass(frozen=True)
class SceneFrame:
    """The per-sample normalised frame: ``origin [2]`` and ``rot [2, 2]`` in the city frame."""

    origin: np.ndarray
    theta: float

    @property
    def rot(self) -> np.ndarray:
        return rotation_matrix(self.theta)


def displacement_heading(positions: np.ndarray, last_observed: int) -> np.ndarray:
    """``[N]`` angle of ``p[:, t_o] - p[:, 0]`` for padded positions ``p [N, T, 2]``."""
    d = positions[:, last_observed] - positions[:, 0]
    return np.arctan2(d[:, 1], d[:, 0])


def agent_frames(
    positions_sc: np.ndarray, thetas: np.ndarray, last_observed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Agent-local frames from scene-frame padded tracks.

    Args:
        positions_sc: ``[A, T, 2]`` padded positions, scene frame.
        thetas: ``[A]`` local-frame angles in the scene frame.
        last_observed: index of the last observed step.

    Returns:
        ``ctrs [A, 2]`` (scene frame), ``vecs [A, 2] = (cos, sin)`` and ``rots [A, 2, 2]``.
    """
    ctrs = positions_sc[:, last_observed]
    vecs = np.stack([np.cos(thetas), np.sin(thetas)], axis=-1)
    return ctrs, vecs, rotation_matrix(thetas)


def to_agent_frames(points_sc: np.ndarray, ctrs: np.ndarray, rots: np.ndarray) -> np.ndarray:
    """Scene-frame ``points [A, T, 2]`` into each actor's local frame: ``(p - c_n) @ R_n``."""
    return np.einsum("atj,aji->ati", points_sc - ctrs[:, None], rots)


def rotate_vectors(vectors: np.ndarray, rots: np.ndarray) -> np.ndarray:
    """Rotate free vectors ``[A, T, 2]`` (e.g. velocities) into the local frames: ``v @ R_n``."""
    return np.einsum("atj,aji->ati", vectors, rots)
