"""Lane segmentation and lane tensors (sections 1.1 and 1.5; AV2 scene-centric: Appendix C).

Each centerline of length ``l`` is cut into ``n = max(floor(l / L), 1)`` equal parts (``L`` = 10 m
for AV1, 15 m for AV2), so parts are ``L`` to ``2L`` long, or ``l`` when ``l < L``. For part
``i`` over arc lengths ``[i d, (i + 1) d]``:

* agent-centric: 11 equally spaced samples (scene frame); anchor ``a`` = their mean; direction
  ``u`` = unit(last - first); the samples move into the lane-local frame (origin ``a``, x-axis
  ``u``); the 10 node centres are midpoints of consecutive samples and the 10 node vectors their
  differences.
* scene-centric: 10 equally spaced samples over the same interval (scene-frame positions).

`lane_primitives` computes the compact arrays the cache stores; `assemble_lanes` turns them into
the reference tensors (float32; ``S`` segments):

=====================  ===============  ==================================================
key                    shape            content / frame
=====================  ===============  ==================================================
``lanes/features``     ``[S, 10, C]``   AV1 (C=10): node ctr x, y, node vec x, y, turn left,
                                        turn right, traffic control, intersection, has left,
                                        has right. AV2 (C=16): node ctr, node vec,
                                        intersection, lane type (3), cross left (3), cross
                                        right (3), has left, has right. Lane-local frame.
``lanes/features_sc``  ``[S, 10, C']``  the same attributes after the 10 scene-frame sample
                                        points (AV1: C'=8, AV2: C'=14). Scene frame.
``lanes/ctrs``         ``[S, 2]``       anchor ``a``, scene frame
``lanes/vecs``         ``[S, 2]``       direction ``u``, scene frame
``lanes/lane_index``   ``[S]`` int32    index of the parent lane in ``scene.map.lanes``
``lanes/segment``      ``[S]`` int32    part number ``i`` within the parent lane
=====================  ===============  ==================================================

Lanes of zero length, and segments whose first and last samples coincide (a closed loop), are
skipped: their direction is undefined (the reference would produce NaN).
"""

from __future__ import annotations

import numpy as np

from trajbench.features.config import FeatureConfig
from trajbench.features.frames import SceneFrame
from trajbench.geometry import to_frame
from trajbench.scene import LaneMarkType, LaneSegment, LaneType, TurnDirection

CROSSABLE = frozenset({
    LaneMarkType.DASH_SOLID_YELLOW, LaneMarkType.DASH_SOLID_WHITE, LaneMarkType.DASHED_WHITE,
    LaneMarkType.DASHED_YELLOW, LaneMarkType.DOUBLE_DASH_YELLOW, LaneMarkType.DOUBLE_DASH_WHITE,
})
NOT_CROSSABLE = frozenset({
    LaneMarkType.DOUBLE_SOLID_YELLOW, LaneMarkType.DOUBLE_SOLID_WHITE, LaneMarkType.SOLID_YELLOW,
    LaneMarkType.SOLID_WHITE, LaneMarkType.SOLID_DASH_WHITE, LaneMarkType.SOLID_DASH_YELLOW,
    LaneMarkType.SOLID_BLUE,
})
LANE_TYPES = (LaneType.VEHICLE, LaneType.BIKE, LaneType.BUS)

#: attribute channel names per layout (after the 4 geometric / 2 positional channels)
ATTRIBUTES = {
    "av1": ("turn_left", "turn_right", "traffic_control", "intersection", "has_left", "has_right"),
    "av2": ("intersection", "type_vehicle", "type_bike", "type_bus", "cross_left_yes",
            "cross_left_no", "cross_left_other", "cross_right_yes", "cross_right_no",
            "cross_right_other", "has_left", "has_right"),
}


def crossability(mark: LaneMarkType | None) -> tuple[float, float, float]:
    """One-hot (crossable, not crossable, other) of a boundary mark type (section 1.5)."""
    if mark in CROSSABLE:
        return (1.0, 0.0, 0.0)
    if mark in NOT_CROSSABLE:
        return (0.0, 1.0, 0.0)
    return (0.0, 0.0, 1.0)


def lane_attributes(lane: LaneSegment, layout: str) -> list[float]:
    """Per-point attribute channels of one lane, in `ATTRIBUTES[layout]` order."""
    left = float(lane.left_neighbor is not None)
    right = float(lane.right_neighbor is not None)
    if layout == "av1":
        turn = lane.turn_direction or TurnDirection.NONE
        return [float(turn == TurnDirection.LEFT), float(turn == TurnDirection.RIGHT),
                float(bool(lane.has_traffic_control)), float(lane.is_intersection), left, right]
    lane_type = [float(lane.lane_type == t) for t in LANE_TYPES]
    return [float(lane.is_intersection), *lane_type, *crossability(lane.left_mark),
            *crossability(lane.right_mark), left, right]


def segment_samples(
    centerlines: list[np.ndarray], segment_length: float, num_nodes: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cut every polyline into equal parts and sample them, vectorised over all lanes.

    Args:
        centerlines: L polylines ``[P_l, 2]`` (any frame).
        segment_length: nominal part length (m).
        num_nodes: nodes per part (10).

    Returns:
        ``ac [S, num_nodes + 1, 2]`` and ``sc [S, num_nodes, 2]`` samples (same frame as the
        input), ``lane_index [S]`` and ``segment [S]``. Zero-length polylines give no parts.
    """
    if not centerlines:
        empty = np.zeros((0, 2))
        return (np.zeros((0, num_nodes + 1, 2)), np.zeros((0, num_nodes, 2)),
                empty[:, 0].astype(np.int32), empty[:, 0].astype(np.int32))
    counts = np.array([len(c) for c in centerlines])
    pts = np.concatenate(centerlines).astype(np.float64)
    owner = np.repeat(np.arange(len(centerlines)), counts)
    step = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
    step[owner[1:] != owner[:-1]] = 0.0  # no length across lane boundaries
    cum = np.concatenate([[0.0], np.cumsum(step)])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    lane_len = cum[starts + counts - 1] - cum[starts]
    # Shift each lane to its own arc-length interval, separated by a 1 m gap, so that one
    # searchsorted over the concatenation serves every lane.
    base = np.concatenate([[0.0], np.cumsum(lane_len + 1.0)[:-1]])
    global_cum = cum - cum[starts][owner] + base[owner]

    usable = lane_len > 0
    n_seg = np.where(usable, np.maximum(np.floor(lane_len / segment_length), 1), 0).astype(int)
    lane_index = np.repeat(np.arange(len(centerlines)), n_seg).astype(np.int32)
    segment = (np.arange(n_seg.sum()) - np.repeat(np.cumsum(n_seg) - n_seg, n_seg)).astype(
        np.int32)
    ds = lane_len[lane_index] / n_seg[lane_index]

    def sample(n: int) -> np.ndarray:
        frac = np.linspace(0.0, 1.0, n)
        s = (segment[:, None] + frac[None]) * ds[:, None]
        s = np.minimum(s, lane_len[lane_index][:, None])
        g = (s + base[lane_index][:, None]).ravel()
        j = np.clip(np.searchsorted(global_cum, g, side="right") - 1, 0, len(pts) - 2)
        span = global_cum[j + 1] - global_cum[j]
        t = np.where(span > 0, (g - global_cum[j]) / np.where(span > 0, span, 1.0), 0.0)
        out = pts[j] + t[:, None] * (pts[j + 1] - pts[j])
        return out.reshape(len(segment), n, 2)

    return sample(num_nodes + 1), sample(num_nodes), lane_index, segment


#: segments whose chord (last sample - first sample) is shorter than this have no direction
MIN_CHORD = 1e-6


def lane_primitives(
    lanes: tuple[LaneSegment, ...], config: FeatureConfig, frame: SceneFrame
) -> dict[str, np.ndarray]:
    """The compact per-segment arrays the cache stores.

    Segments are cut and sampled in the city frame (as the reference measures lengths there) and
    moved into the scene frame in float64. Stored: ``lanes/local [S, n + 1, 2]`` (agent-centric
    samples in the lane-local frame), ``lanes/ctrs`` / ``lanes/vecs [S, 2]`` (anchor and
    direction, scene frame), ``lanes/points [S, n, 2]`` (scene-centric samples, scene frame),
    ``lanes/attrs [S, C]`` uint8 in `ATTRIBUTES` order, ``lanes/lane_index`` and
    ``lanes/segment``. Segments without a direction (chord < `MIN_CHORD`) are dropped.
    `assemble_lanes` builds the reference tensors.
    """
    n = config.nodes_per_segment
    ac, sc, lane_index, segment = segment_samples([lane.centerline for lane in lanes],
                                                  config.segment_length, n)
    ac, sc = to_frame(ac, frame.origin, frame.rot), to_frame(sc, frame.origin, frame.rot)
    chord = ac[:, -1] - ac[:, 0]
    length = np.linalg.norm(chord, axis=-1)
    keep = length >= MIN_CHORD
    ac, sc, chord, length = ac[keep], sc[keep], chord[keep], length[keep]
    lane_index, segment = lane_index[keep], segment[keep]
    anchor = ac.mean(axis=1)
    u = chord / length[:, None]
    lane_rot = np.stack([np.stack([u[:, 0], -u[:, 1]], -1), np.stack([u[:, 1], u[:, 0]], -1)], -2)
    local = np.einsum("spj,sji->spi", ac - anchor[:, None], lane_rot)
    num_attr = len(ATTRIBUTES[config.layout])
    per_lane = np.array([lane_attributes(lane, config.layout) for lane in lanes],
                        dtype=np.uint8).reshape(len(lanes), num_attr)
    return {
        "lanes/local": local.astype(np.float32),
        "lanes/ctrs": anchor.astype(np.float32),
        "lanes/vecs": u.astype(np.float32),
        "lanes/points": sc.astype(np.float32),
        "lanes/attrs": per_lane[lane_index],
        "lanes/lane_index": lane_index,
        "lanes/segment": segment,
    }


def assemble_lanes(
    ac: dict[str, np.ndarray], sc: dict[str, np.ndarray], config: FeatureConfig
) -> dict[str, np.ndarray]:
    """Reference ``lanes/*`` tensors (module table) from `lane_primitives`.

    `ac` feeds the lane-local tensor, anchors and directions; `sc` the scene-centric tensor (they
    differ only under the reference mirror).
    """
    n = config.nodes_per_segment
    local = ac["lanes/local"].astype(np.float64)
    node_ctrs = (local[:, :-1] + local[:, 1:]) / 2.0
    node_vecs = local[:, 1:] - local[:, :-1]

    def per_point(attrs: np.ndarray) -> np.ndarray:
        return np.broadcast_to(attrs[:, None].astype(np.float32), (len(attrs), n, attrs.shape[1]))

    return {
        "lanes/features": np.concatenate([node_ctrs, node_vecs, per_point(ac["lanes/attrs"])],
                                         -1).astype(np.float32),
        "lanes/features_sc": np.concatenate([sc["lanes/points"], per_point(sc["lanes/attrs"])],
                                            -1).astype(np.float32),
        "lanes/ctrs": ac["lanes/ctrs"],
        "lanes/vecs": ac["lanes/vecs"],
        "lanes/lane_index": ac["lanes/lane_index"],
        "lanes/segment": ac["lanes/segment"],
    }

