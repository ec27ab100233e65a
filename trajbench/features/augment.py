"""Mirror augmentation about the scene x-axis (y -> -y), section 1.3.

Two modes:

* ``"fixed"`` (default): a consistent mirror. Every agent-centric and scene-centric input and
  target is flipped (y, sin of headings, y-velocity, future headings), left/right neighbour flags
  and lane-graph left/right edges swap, AV1 turn-left/turn-right swap and AV2 cross-left /
  cross-right swap.
* ``"reference"``: what the official DGFNet / SIMPL training does. Agent-centric inputs, centres,
  headings and agent-local targets are flipped and the neighbour flags swap; the scene-centric
  inputs (``agents/history_sc``, ``agents/future_sc``, lane sample points) are left unmirrored
  and the turn / crossability one-hots are not swapped.

Operates on one scene's feature arrays (numpy, see `trajbench.features.builder`); returns new
arrays and leaves the input untouched. RPE must be computed after this (the collate does).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

MirrorMode = Literal["fixed", "reference"]

# channel indices per layout: (negated channels, swapped pairs (fixed only), swapped pairs always)
_HISTORY_NEG = {"av1": (1,), "av2": (1, 3, 5)}
_LANE_NEG = (1, 3)  # node ctr y, node vec y (lane-local)
_LANE_SC_NEG = (1,)  # sample point y (scene frame)
_LANE_SWAP_ALWAYS = {"av1": ((8, 9),), "av2": ((14, 15),)}
_LANE_SWAP_FIXED = {"av1": ((4, 5),), "av2": ((8, 11), (9, 12), (10, 13))}
_LANE_SC_SWAP_ALWAYS = {"av1": ((6, 7),), "av2": ((12, 13),)}
_LANE_SC_SWAP_FIXED = {"av1": ((2, 3),), "av2": ((6, 9), (7, 10), (8, 11))}


def _negate(a: np.ndarray, channels: tuple[int, ...], axis: int) -> None:
    idx = [slice(None)] * a.ndim
    idx[axis] = list(channels)
    a[tuple(idx)] *= -1


def _swap(a: np.ndarray, pairs: tuple[tuple[int, int], ...], axis: int) -> None:
    for i, j in pairs:
        ii = [slice(None)] * a.ndim
        jj = [slice(None)] * a.ndim
        ii[axis], jj[axis] = i, j
        tmp = a[tuple(ii)].copy()
        a[tuple(ii)] = a[tuple(jj)]
        a[tuple(jj)] = tmp


def mirror(arrays: dict[str, np.ndarray], layout: str, mode: MirrorMode = "fixed"):
    """Mirrored copy of one scene's feature arrays (see the module docstring)."""
    if mode not in ("fixed", "reference"):
        raise ValueError(f"unknown mirror mode {mode!r}; use 'fixed' or 'reference'")
    fixed = mode == "fixed"
    out = {k: v.copy() for k, v in arrays.items()}
    _negate(out["agents/history"], _HISTORY_NEG[layout], axis=1)
    for key in ("agents/past", "agents/future", "agents/ctrs", "agents/vecs", "lanes/ctrs",
                "lanes/vecs"):
        out[key][..., 1] *= -1
    if "agents/future_heading" in out:
        out["agents/future_heading"] *= -1
    _negate(out["lanes/features"], _LANE_NEG, axis=-1)
    _swap(out["lanes/features"], _LANE_SWAP_ALWAYS[layout], axis=-1)
    _swap(out["lanes/features_sc"], _LANE_SC_SWAP_ALWAYS[layout], axis=-1)
    if fixed:
        _negate(out["agents/history_sc"], _HISTORY_NEG[layout], axis=1)
        out["agents/future_sc"][..., 1] *= -1
        _negate(out["lanes/features_sc"], _LANE_SC_NEG, axis=-1)
        _swap(out["lanes/features"], _LANE_SWAP_FIXED[layout], axis=-1)
        _swap(out["lanes/features_sc"], _LANE_SC_SWAP_FIXED[layout], axis=-1)
    if "lane_graph/left" in out:
        out["lane_graph/left"], out["lane_graph/right"] = (out["lane_graph/right"],
                                                           out["lane_graph/left"])
    return out
