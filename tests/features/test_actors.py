"""Actor selection, frames and actor tensors on hand-built scenes with hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scene_factory import make_scene, straight

from trajbench.features.actors import (
    actor_primitives,
    assemble_actors,
    scene_frame,
    select_actors,
)
from trajbench.features.config import FeatureConfig
from trajbench.features.frames import nearest_neighbour_pad
from trajbench.scene import LaneSegment, ObjectType, TrackCategory


def test_nearest_neighbour_pad_forward_then_backward():
    values = np.array([[[0.0], [1.0], [0.0], [3.0], [0.0]]])
    valid = np.array([[False, True, False, True, False]])
    padded = nearest_neighbour_pad(values, valid)
    assert padded[0, :, 0].tolist() == [1.0, 1.0, 1.0, 3.0, 3.0]


def build_actor_arrays(scene, cfg, frame, selected):
    prims = actor_primitives(scene, cfg, frame, selected)
    return assemble_actors(prims, prims, cfg)


def av1_scene():
    """AGENT moving along +y from (10, 20); AV static; a late-appearing and a far actor."""
    t = 50
    agent = straight(t, start=(10.0, 20.0), velocity=(0.0, 2.0))  # heading +90 deg
    av = np.tile([[13.0, 20.0]], (t, 1))
    late = straight(t, start=(10.0, 30.0), velocity=(1.0, 1.0))
    late_valid = np.arange(t) >= 5
    far = np.tile([[10.0, 120.0]], (t, 1))  # 100 m from the AGENT at t=19 (> 80)
    unseen = straight(t, start=(0.0, 0.0))
    unseen_valid = np.arange(t) >= 25  # appears after the observation window
    valid = [np.ones(t, bool), np.ones(t, bool), late_valid, np.ones(t, bool), unseen_valid]
    return make_scene(
        [agent, av, late, far, unseen], valid=valid, dataset="av1", observed=20, future=30,
        ids=["agent", "av", "late", "far", "unseen"], roles=("AGENT", "AV", "OTHERS", "OTHERS",
                                                             "OTHERS"),
        types=[ObjectType.VEHICLE, ObjectType.VEHICLE] + [ObjectType.UNKNOWN] * 3)


def test_av1_selection_and_scene_frame():
    scene, cfg = av1_scene(), FeatureConfig.av1()
    assert [scene.tracks.ids[i] for i in select_actors(scene, cfg)] == ["agent", "av", "late"]
    frame = scene_frame(scene, cfg)
    assert np.allclose(frame.origin, [10.0, 20.0 + 19 * 0.2])
    assert frame.theta == pytest.approx(math.pi / 2)  # displacement heading p[19] - p[0]


def test_av1_actor_tensors_hand_computed():
    scene, cfg = av1_scene(), FeatureConfig.av1()
    frame = scene_frame(scene, cfg)
    arrays = build_actor_arrays(scene, cfg, frame, select_actors(scene, cfg))
    hist, hist_sc = arrays["agents/history"], arrays["agents/history_sc"]
    assert hist.shape == (3, 3, 20) and hist_sc.shape == (3, 3, 20)
    # AGENT: scene frame = its local frame; moving +y in the city becomes +x.
    assert np.allclose(hist[0, 0], np.arange(-19, 1) * 0.2, atol=1e-5)
    assert np.allclose(hist[0, 1], 0.0, atol=1e-5)
    assert np.allclose(arrays["agents/ctrs"][0], 0.0, atol=1e-6)
    assert np.allclose(arrays["agents/vecs"][0], [1.0, 0.0], atol=1e-6)
    # AV at city (13, 20): offset (3, -3.8) from the origin; rotating by -90 deg maps (dx, dy)
    # to (dy, -dx) = (-3.8, -3). Stationary, so theta = atan2(0, 0) = 0: local = scene axes.
    assert np.allclose(arrays["agents/ctrs"][1], [-3.8, -3.0], atol=1e-5)
    assert np.allclose(arrays["agents/vecs"][1], [1.0, 0.0])
    assert np.allclose(hist[1, :2], 0.0, atol=1e-5)
    assert np.allclose(hist_sc[1, 0], -3.8, atol=1e-5) and np.allclose(hist_sc[1, 1], -3.0)
    # late actor: back-filled before step 5, flag 0 there; heading of p[19] - p[0] where p[0] is
    # the back-filled first observation (city direction (1, 1) -> scene direction (1, -1)).
    assert hist[2, 2].tolist() == [0.0] * 5 + [1.0] * 15
    assert np.allclose(arrays["agents/vecs"][2], [math.sqrt(0.5), -math.sqrt(0.5)], atol=1e-6)
    assert np.allclose(hist[2, :2, :5], hist[2, :2, 5:6])  # held value
    assert np.allclose(hist[2, 1], 0.0, atol=1e-5)  # moves along its own x-axis
    # targets: AGENT's future 30 steps ahead along +x, local frame
    fut = arrays["agents/future"]
    assert fut.shape == (3, 30, 2)
    assert np.allclose(fut[0, :, 0], np.arange(1, 31) * 0.2, atol=1e-5)
    assert arrays["agents/future_mask"].all()
    assert np.allclose(arrays["agents/future_sc"][0], fut[0], atol=1e-5)


def av2_scene(lanes=()):
    t = 110
    heading = 0.3
    v = np.array([math.cos(heading), math.sin(heading)]) * 5.0
    focal = straight(t, start=(100.0, 50.0), velocity=v)
    head = [np.full(t, heading)]
    vel = [np.tile(v, (t, 1))]
    pos = [focal]
    # AV: heading 1.0, velocity 2 m/s along x in the city frame (not aligned with the heading)
    pos.append(np.tile([[110.0, 50.0]], (t, 1)))
    head.append(np.full(t, 1.0))
    vel.append(np.tile([2.0, 0.0], (t, 1)))
    # a fragment far from every lane point
    pos.append(np.tile([[500.0, 500.0]], (t, 1)))
    head.append(np.zeros(t))
    vel.append(np.zeros((t, 2)))
    # a pedestrian scored track close to the road
    pos.append(np.tile([[105.0, 52.0]], (t, 1)))
    head.append(np.full(t, -0.5))
    vel.append(np.zeros((t, 2)))
    cats = [TrackCategory.FOCAL, TrackCategory.UNSCORED, TrackCategory.FRAGMENT,
            TrackCategory.SCORED]
    return make_scene(pos, categories=cats, headings=head, velocities=vel, lanes=lanes,
                      ids=["focal", "AV", "frag", "ped"],
                      types=[ObjectType.VEHICLE, ObjectType.VEHICLE, ObjectType.STATIC,
                             ObjectType.PEDESTRIAN])


def road():
    return (LaneSegment(id=1, centerline=np.array([[90.0, 45.0], [140.0, 60.0]])),)


def test_av2_selection_order_and_far_rule():
    scene = av2_scene(lanes=road())
    cfg = FeatureConfig.av2()
    # focal, AV, scored, then unscored/fragments; the fragment is > 20 m from every lane point
    assert [scene.tracks.ids[i] for i in select_actors(scene, cfg)] == ["focal", "AV", "ped"]
    no_map = av2_scene()
    assert [no_map.tracks.ids[i] for i in select_actors(no_map, cfg)] == ["focal", "AV", "ped",
                                                                          "frag"]


def test_av2_actor_tensors_hand_computed():
    scene, cfg = av2_scene(lanes=road()), FeatureConfig.av2()
    frame = scene_frame(scene, cfg)
    assert frame.theta == pytest.approx(0.3)  # the focal's data heading at t = 49
    arrays = build_actor_arrays(scene, cfg, frame, select_actors(scene, cfg))
    hist = arrays["agents/history"]
    assert hist.shape == (3, 14, 48)
    # focal: displacement 0.5 m per step along local x; heading 0; velocity (5, 0)
    assert np.allclose(hist[0, 0], 0.5, atol=1e-5) and np.allclose(hist[0, 1], 0.0, atol=1e-5)
    assert np.allclose(hist[0, 2], 1.0) and np.allclose(hist[0, 3], 0.0, atol=1e-6)
    assert np.allclose(hist[0, 4], 5.0, atol=1e-5) and np.allclose(hist[0, 5], 0.0, atol=1e-5)
    assert hist[0, 6:13, 0].tolist() == [1, 0, 0, 0, 0, 0, 0]
    assert np.all(hist[0, 13] == 1.0)
    # AV: local heading = own heading -> cos 1; velocity (2, 0) city = angle -1.0 rad in its own
    # frame: (2 cos 1, -2 sin 1)
    assert np.allclose(hist[1, 2], 1.0, atol=1e-6)
    assert np.allclose(hist[1, 4], 2 * math.cos(1.0), atol=1e-5)
    assert np.allclose(hist[1, 5], -2 * math.sin(1.0), atol=1e-5)
    assert np.allclose(arrays["agents/vecs"][1], [math.cos(0.7), math.sin(0.7)], atol=1e-6)
    # pedestrian type bit (index 1), scene-centric heading = -0.5 - 0.3
    assert hist[2, 6:13, 0].tolist() == [0, 1, 0, 0, 0, 0, 0]
    sc = arrays["agents/history_sc"]
    assert np.allclose(sc[2, 2], math.cos(-0.8), atol=1e-6)
    assert np.allclose(sc[2, 3], math.sin(-0.8), atol=1e-6)
    assert arrays["agents/yaw_loss_mask"].tolist() == [True, True, False]
    assert arrays["agents/is_av"].tolist() == [False, True, False]
    # future heading of the focal is 0 in its own frame; targets along +x at 0.5 m per step
    assert np.allclose(arrays["agents/future_heading"][0], 0.0, atol=1e-6)
    assert np.allclose(arrays["agents/future"][0, :, 0], np.arange(1, 61) * 0.5, atol=1e-4)


def test_av1_others_are_ordered_by_track_id_and_radius_is_inclusive():
    t = 50
    agent = straight(t, start=(0.0, 0.0), velocity=(1.0, 0.0))
    at_19 = agent[19]
    # exactly 80 m away at t = 19 (kept), and 80.01 m away (dropped)
    edge = np.tile(at_19 + [0.0, 80.0], (t, 1))
    beyond = np.tile(at_19 + [0.0, -80.01], (t, 1))
    near = np.tile(at_19 + [5.0, 5.0], (t, 1))
    scene = make_scene([agent, np.tile(at_19, (t, 1)), near, edge, beyond], dataset="av1",
                       observed=20, future=30, ids=["a", "b", "zz", "mm", "kk"],
                       roles=("AGENT", "AV", "OTHERS", "OTHERS", "OTHERS"))
    kept = [scene.tracks.ids[i] for i in select_actors(scene, FeatureConfig.av1())]
    assert kept == ["a", "b", "mm", "zz"]


def test_far_rule_uses_the_first_fifty_states():
    t = 110
    # the rule measures distances to centerline points, so use 1 m spacing
    points = np.stack([np.linspace(0.0, 100.0, 101), np.zeros(101)], -1)
    lanes = (LaneSegment(id=1, centerline=points),)
    focal = straight(t, start=(0.0, 0.0), velocity=(5.0, 0.0))
    head, vel = [np.zeros(t)] * 3, [np.tile([5.0, 0.0], (t, 1))] + [np.zeros((t, 2))] * 2
    # far (y = 30) for its first 50 states, then near: dropped
    late_near = np.where(np.arange(t)[:, None] < 50, [[50.0, 30.0]], [[50.0, 1.0]])
    # starts 10 steps late (back of the window), near for 45 states, then far: kept
    early_near = np.where(np.arange(t)[:, None] < 55, [[50.0, 1.0]], [[50.0, 30.0]])
    valid = [np.ones(t, bool), np.ones(t, bool), np.arange(t) >= 10]
    scene = make_scene([focal, late_near, early_near], headings=head, velocities=vel,
                       valid=valid, lanes=lanes, ids=["f", "late", "early"],
                       categories=[TrackCategory.FOCAL, TrackCategory.FRAGMENT,
                                   TrackCategory.UNSCORED])
    assert [scene.tracks.ids[i] for i in select_actors(scene, FeatureConfig.av2())] == [
        "f", "early"]


def test_av2_crop_padding_and_type_bits_on_a_gappy_accelerating_track():
    t = 110
    steps = np.arange(t)
    focal = np.stack([0.05 * steps**2, np.zeros(t)], -1)  # x = a t^2 / 2 with dt = 1 step
    speed = 0.1 * steps
    valid = np.ones(t, bool)
    valid[[3, 4, 20]] = False  # gaps in the observed window
    other = np.stack([10.0 + 0.5 * steps, np.full(t, 2.0)], -1)
    scene = make_scene(
        [focal, other], valid=[np.ones(t, bool), valid],
        headings=[np.zeros(t), np.zeros(t)],
        velocities=[np.stack([speed, np.zeros(t)], -1), np.tile([5.0, 0.0], (t, 1))],
        categories=[TrackCategory.FOCAL, TrackCategory.UNSCORED],
        types=[ObjectType.VEHICLE, ObjectType.BUS])
    cfg = FeatureConfig.av2()
    frame = scene_frame(scene, cfg)
    arrays = build_actor_arrays(scene, cfg, frame, select_actors(scene, cfg))
    hist = arrays["agents/history"]
    # the crop drops steps 0 and 1: channel 0 at history index k is x[k + 2] - x[k + 1]
    k = np.arange(48)
    assert np.allclose(hist[0, 0], 0.05 * ((k + 2) ** 2 - (k + 1) ** 2), atol=1e-4)
    assert np.allclose(hist[0, 4], 0.1 * (k + 2), atol=1e-5)  # velocity, same crop
    # the gappy track: flag 0, velocity 0 and type bits 0 at steps 3, 4 and 20
    for step in (3, 4, 20):
        col = step - 2
        assert hist[1, 13, col] == 0.0
        assert hist[1, 4, col] == 0.0 and hist[1, 5, col] == 0.0
        assert not hist[1, 6:13, col].any()
    assert hist[1, 10, 0] == 1.0  # bus bit where observed
    # positions are held over the gap: displacement 0 inside it
    assert hist[1, 0, 3 - 2] == pytest.approx(0.0, abs=1e-6)  # step 3 holds step 2's value
    assert hist[1, 0, 5 - 2] == pytest.approx(1.5, abs=1e-5)  # step 5 jumps 3 steps ahead
