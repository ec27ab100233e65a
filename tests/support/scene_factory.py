"""Hand-built `Scene`s for unit tests (city frame, explicit numbers)."""

from __future__ import annotations

import numpy as np

from trajbench.scene import (
    LaneSegment,
    ObjectType,
    Scene,
    SceneMap,
    SceneMetadata,
    TrackCategory,
    Tracks,
)


def make_scene(
    positions: list[np.ndarray],
    categories: list[int] | None = None,
    valid: list[np.ndarray] | None = None,
    headings: list[np.ndarray] | None = None,
    velocities: list[np.ndarray] | None = None,
    lanes: tuple[LaneSegment, ...] = (),
    dataset: str = "av2",
    observed: int = 50,
    future: int = 60,
    ids: list[str] | None = None,
    types: list[ObjectType] | None = None,
    roles: tuple[str, ...] | None = None,
) -> Scene:
    """A scene from per-track ``[T, 2]`` positions; track 0 is focal unless `categories` says."""
    n = len(positions)
    t = observed + future
    pos = np.stack([np.asarray(p, dtype=np.float64) for p in positions])
    assert pos.shape == (n, t, 2), pos.shape
    cats = np.array(categories if categories is not None else
                    [TrackCategory.FOCAL] + [TrackCategory.UNSCORED] * (n - 1), dtype=np.int8)
    val = np.stack(valid) if valid is not None else np.ones((n, t), dtype=bool)
    tracks = Tracks(
        ids=tuple(ids or [str(i) for i in range(n)]),
        object_types=tuple(types or [ObjectType.VEHICLE] * n),
        categories=cats,
        positions=np.where(val[..., None], pos, 0.0),
        valid=val,
        headings=None if headings is None else np.stack(headings).astype(np.float64),
        velocities=None if velocities is None else np.stack(velocities).astype(np.float64),
        roles=roles,
    )
    meta = SceneMetadata(dataset=dataset, split="val", scenario_id="hand", city="TEST",
                         observed_steps=observed, future_steps=future,
                         map_available=bool(lanes), source="hand-built")
    return Scene(meta=meta, tracks=tracks, map=SceneMap(lanes=tuple(lanes)),
                 timestamps=np.arange(t) * 0.1)


def straight(t: int, start=(0.0, 0.0), velocity=(1.0, 0.0), dt: float = 0.1) -> np.ndarray:
    """``[T, 2]`` constant-velocity track."""
    steps = np.arange(t)[:, None] * dt
    return np.asarray(start)[None] + steps * np.asarray(velocity)[None]
