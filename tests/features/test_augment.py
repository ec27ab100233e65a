"""Mirror augmentation: the fixed mirror equals featurising the mirrored scene; reference mode
reproduces the official inconsistency."""

from __future__ import annotations

import numpy as np
import pytest
from scene_factory import make_scene, straight

from trajbench.features.augment import mirror
from trajbench.features.builder import assemble, build_features, build_primitives
from trajbench.features.config import FeatureConfig
from trajbench.scene import LaneMarkType, LaneSegment, ObjectType, TrackCategory, TurnDirection


def flip_lane(lane: LaneSegment) -> LaneSegment:
    f = np.array([1.0, -1.0])
    return LaneSegment(
        id=lane.id, centerline=lane.centerline * f, lane_type=lane.lane_type,
        is_intersection=lane.is_intersection,
        turn_direction={TurnDirection.LEFT: TurnDirection.RIGHT,
                        TurnDirection.RIGHT: TurnDirection.LEFT}.get(lane.turn_direction,
                                                                     lane.turn_direction),
        has_traffic_control=lane.has_traffic_control, left_neighbor=lane.right_neighbor,
        right_neighbor=lane.left_neighbor, left_mark=lane.right_mark, right_mark=lane.left_mark,
        predecessors=lane.predecessors, successors=lane.successors)


def scenes(layout: str, flip: bool):
    """A scene in the city frame whose focal agent sits at the origin heading +x, so that the
    scene frame is the city frame and mirroring the city mirrors the scene."""
    f = np.array([1.0, -1.0]) if flip else np.ones(2)
    observed, future = (20, 30) if layout == "av1" else (50, 60)
    t = observed + future
    v = np.array([4.0, 0.0])
    focal = straight(t, start=-v * 0.1 * (observed - 1), velocity=v)
    other = straight(t, start=(5.0, 6.0), velocity=(2.0, 1.0))
    lanes = (
        LaneSegment(id=1, centerline=np.array([[-30.0, 0.0], [0.0, 0.5], [30.0, 4.0]]),
                    left_neighbor=2, turn_direction=TurnDirection.LEFT,
                    has_traffic_control=False, left_mark=LaneMarkType.DASHED_WHITE,
                    right_mark=LaneMarkType.SOLID_WHITE),
        LaneSegment(id=2, centerline=np.array([[-30.0, 3.5], [30.0, 7.0]]), right_neighbor=1,
                    turn_direction=TurnDirection.NONE, has_traffic_control=True,
                    left_mark=LaneMarkType.DOUBLE_SOLID_YELLOW,
                    right_mark=LaneMarkType.DASHED_WHITE),
    )
    if flip:
        lanes = tuple(flip_lane(lane) for lane in lanes)
    kwargs = {}
    if layout == "av2":
        kwargs["headings"] = [np.zeros(t), np.full(t, np.arctan2(1, 2) * f[1])]
        kwargs["velocities"] = [np.tile(v, (t, 1)), np.tile(np.array([2.0, 1.0]) * f, (t, 1))]
    return make_scene([focal * f, other * f], lanes=lanes, dataset=layout, observed=observed,
                      future=future, categories=[TrackCategory.FOCAL, TrackCategory.SCORED],
                      types=[ObjectType.VEHICLE, ObjectType.CYCLIST], **kwargs)


def plain_flipped_mirrored(layout: str, mode: str):
    """Tensors of the scene, of the truly mirrored scene, and of the scene mirrored by `mode`."""
    cfg = FeatureConfig.for_dataset(layout)
    prims = build_primitives(scenes(layout, flip=False), cfg).arrays
    flipped = build_features(scenes(layout, flip=True), cfg).arrays
    ac, sc = mirror(prims, layout, mode)
    return assemble(prims, cfg), flipped, assemble(ac, cfg, sc)


@pytest.mark.parametrize("layout", ["av1", "av2"])
def test_fixed_mirror_equals_features_of_the_mirrored_scene(layout):
    plain, flipped, mirrored = plain_flipped_mirrored(layout, "fixed")
    for key, expected in flipped.items():
        if key.startswith("scene/"):
            continue
        assert np.allclose(mirrored[key], expected, atol=1e-4), key
    assert not np.allclose(mirrored["agents/history_sc"], plain["agents/history_sc"])


@pytest.mark.parametrize("layout", ["av1", "av2"])
def test_reference_mirror_leaves_scene_centric_inputs_unmirrored(layout):
    plain, flipped, ref = plain_flipped_mirrored(layout, "reference")
    for key in ("agents/history", "agents/future", "agents/ctrs", "agents/vecs", "lanes/ctrs",
                "lanes/vecs"):
        assert np.allclose(ref[key], flipped[key], atol=1e-4), key
    assert np.allclose(ref["agents/history_sc"], plain["agents/history_sc"])
    assert np.array_equal(ref["agents/future_sc"], plain["agents/future_sc"])
    assert np.array_equal(ref["lanes/features_sc"][..., :2], plain["lanes/features_sc"][..., :2])
    assert not np.allclose(ref["lanes/features_sc"][..., :2],
                           flipped["lanes/features_sc"][..., :2])
    # turn (AV1, channels 4-5) / crossability (AV2, channels 8-13) one-hots are not swapped
    sided = slice(4, 6) if layout == "av1" else slice(8, 14)
    assert np.array_equal(ref["lanes/features"][..., sided], plain["lanes/features"][..., sided])
    assert not np.array_equal(ref["lanes/features"][..., sided],
                              flipped["lanes/features"][..., sided])
    # neighbour flags do swap in both modes, in the lane-local and the scene-centric tensors
    assert np.array_equal(ref["lanes/features"][..., -2:], flipped["lanes/features"][..., -2:])
    assert np.array_equal(ref["lanes/features_sc"][..., -2:],
                          flipped["lanes/features_sc"][..., -2:])
    assert not np.array_equal(ref["lanes/features_sc"][..., -2:],
                              plain["lanes/features_sc"][..., -2:])


@pytest.mark.parametrize("mode", ["fixed", "reference"])
def test_mirror_does_not_modify_its_input(mode):
    arrays = build_primitives(scenes("av2", flip=False)).arrays
    before = {k: v.copy() for k, v in arrays.items()}
    mirror(arrays, "av2", mode)
    assert all(np.array_equal(before[k], arrays[k]) for k in arrays)


def test_unknown_mode():
    with pytest.raises(ValueError, match="unknown mirror mode"):
        mirror(build_primitives(scenes("av1", flip=False)).arrays, "av1", "sideways")
