"""Mirror augmentation about the scene x-axis (y -> -y), section 1.3, on cached primitives.

`mirror` works on the compact arrays of `trajbench.features.builder.build_primitives` and
returns two dicts, ``(agent_centric, scene_centric)``, for `trajbench.features.builder.assemble`:

* ``"fixed"`` (default): a consistent mirror; both dicts are the mirrored scene. Positions,
  headings, velocities and lane samples flip, local frames follow, left/right neighbour flags
  and lane-graph left/right edges swap, AV1 turn-left/turn-right and AV2 cross-left/cross-right
  swap.
* ``"reference"``: what the official DGFNet / SIMPL training does. The agent-centric side is
  mirrored but keeps the turn / crossability one-hots unswapped (as the reference does for AV1
turns and SIMPL for AV2 crossability); the scene-centric side
  (``agents/history_sc``, ``agents/future_sc``, ``lanes/features_sc``) stays unmirrored except
  for the swapped neighbour flags, which the reference shares between both lane tensors.

The input is left untouched. The RPE is computed after this, at collate time.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

MirrorMode = Literal["fixed", "reference"]

# column pairs of lanes/attrs (see trajbench.features.lanes.ATTRIBUTES)
_NEIGHBOURS = {"av1": ((4, 5),), "av2": ((10, 11),)}
_SIDED = {"av1": ((0, 1),), "av2": ((4, 7), (5, 8), (6, 9))}  # turn / crossability


def _swap_columns(attrs: np.ndarray, pairs: tuple[tuple[int, int], ...]) -> np.ndarray:
    out = attrs.copy()
    for i, j in pairs:
        out[:, [i, j]] = attrs[:, [j, i]]
    return out


def _flip_geometry(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = dict(arrays)
    for key in ("agents/local", "agents/ctrs", "agents/velocity", "lanes/local", "lanes/ctrs",
                "lanes/vecs", "lanes/points"):
        if key in out:
            out[key] = out[key] * np.array([1, -1], dtype=out[key].dtype)
    for key in ("agents/theta", "agents/heading"):
        if key in out:
            out[key] = -out[key]
    if "lane_graph/left" in out:
        out["lane_graph/left"], out["lane_graph/right"] = out["lane_graph/right"], out[
            "lane_graph/left"]
    return out


def mirror(arrays: dict[str, np.ndarray], layout: str, mode: MirrorMode = "fixed"):
    """Mirrored ``(agent_centric, scene_centric)`` primitives (see the module docstring)."""
    if mode not in ("fixed", "reference"):
        raise ValueError(f"unknown mirror mode {mode!r}; use 'fixed' or 'reference'")
    swapped = _swap_columns(arrays["lanes/attrs"], _NEIGHBOURS[layout])
    ac = _flip_geometry(arrays)
    if mode == "fixed":
        ac["lanes/attrs"] = _swap_columns(swapped, _SIDED[layout])
        return ac, ac
    ac["lanes/attrs"] = swapped
    sc = {**arrays, "lanes/attrs": swapped}
    return ac, sc
