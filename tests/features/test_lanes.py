"""Lane segmentation and lane tensors on hand-built lanes with hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from lane_arrays import build_lane_arrays

from trajbench.features.config import FeatureConfig
from trajbench.features.frames import SceneFrame
from trajbench.features.lanes import crossability, segment_samples
from trajbench.scene import LaneMarkType, LaneSegment, LaneType, TurnDirection

IDENTITY = SceneFrame(origin=np.zeros(2), theta=0.0)


@pytest.mark.parametrize(("length", "seg_len", "expected"), [
    (25.0, 10.0, 2),  # floor(2.5) = 2 parts of 12.5 m
    (9.0, 10.0, 1),  # shorter than L: one part of 9 m
    (30.0, 15.0, 2),
    (44.9, 15.0, 2),  # 2 parts of 22.45 m
])
def test_segment_counts_and_lengths(length, seg_len, expected):
    line = np.array([[0.0, 0.0], [length / 2, 0.0], [length, 0.0]])
    ac, sc, lane_index, segment = segment_samples([line], seg_len, 10)
    assert len(ac) == expected and segment.tolist() == list(range(expected))
    ds = length / expected
    for i in range(expected):
        assert np.allclose(ac[i, :, 0], np.linspace(i * ds, (i + 1) * ds, 11))
        assert np.allclose(sc[i, :, 0], np.linspace(i * ds, (i + 1) * ds, 10))


def test_samples_follow_a_bent_polyline_and_lanes_stay_separate():
    bent = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])  # 20 m, L = 10 -> 2 parts
    other = np.array([[100.0, 100.0], [100.0, 105.0]])  # 5 m -> 1 part
    ac, sc, lane_index, segment = segment_samples([bent, other], 10.0, 10)
    assert lane_index.tolist() == [0, 0, 1]
    assert np.allclose(ac[0], np.stack([np.arange(11), np.zeros(11)], -1))
    assert np.allclose(ac[1], np.stack([np.full(11, 10.0), np.arange(11)], -1))
    assert np.allclose(ac[2], np.stack([np.full(11, 100.0), 100 + np.linspace(0, 5, 11)], -1))


def test_zero_length_lane_is_skipped():
    ac, _, lane_index, _ = segment_samples(
        [np.array([[1.0, 1.0], [1.0, 1.0]]), np.array([[0.0, 0.0], [4.0, 0.0]])], 10.0, 10)
    assert lane_index.tolist() == [1]


def test_av1_lane_tensors_hand_computed():
    # 10 m lane along +y in the city; the scene frame is rotated by +90 deg about (0, 0), so the
    # lane runs along scene +x from (0, 0) to (10, 0).
    lane = LaneSegment(id=7, centerline=np.array([[0.0, 0.0], [0.0, 10.0]]),
                       turn_direction=TurnDirection.LEFT, has_traffic_control=True,
                       is_intersection=True, left_neighbor=8)
    frame = SceneFrame(origin=np.zeros(2), theta=math.pi / 2)
    out = build_lane_arrays((lane,), FeatureConfig.av1(), frame)
    feats, feats_sc = out["lanes/features"], out["lanes/features_sc"]
    assert feats.shape == (1, 10, 10) and feats_sc.shape == (1, 10, 8)
    assert np.allclose(out["lanes/ctrs"], [[5.0, 0.0]], atol=1e-5)
    assert np.allclose(out["lanes/vecs"], [[1.0, 0.0]], atol=1e-6)
    # node centres are midpoints of 11 samples, relative to the anchor: -4.5 .. 4.5
    assert np.allclose(feats[0, :, 0], np.arange(10) - 4.5, atol=1e-5)
    assert np.allclose(feats[0, :, 2:4], [[1.0, 0.0]] * 10, atol=1e-5)
    # turn left, right, control, intersection, has left, has right
    assert feats[0, 0, 4:].tolist() == [1, 0, 1, 1, 1, 0]
    assert np.allclose(feats_sc[0, :, 0], np.linspace(0, 10, 10), atol=1e-5)
    assert feats_sc[0, 0, 2:].tolist() == [1, 0, 1, 1, 1, 0]


def test_lane_local_frame_rotation_matches_reference_convention():
    # A lane along the diagonal: direction u = (1, 1)/sqrt 2; in its own frame it lies on +x.
    lane = LaneSegment(id=1, centerline=np.array([[0.0, 0.0], [10.0, 10.0]]))
    out = build_lane_arrays((lane,), FeatureConfig.av1(), IDENTITY)
    assert np.allclose(out["lanes/vecs"][0], [math.sqrt(0.5)] * 2, atol=1e-6)
    step = math.sqrt(200) / 10
    assert np.allclose(out["lanes/features"][0, :, 1], 0.0, atol=1e-5)
    assert np.allclose(out["lanes/features"][0, :, 2], step, atol=1e-5)


def test_av2_channels():
    lane = LaneSegment(id=3, centerline=np.array([[0.0, 0.0], [15.0, 0.0]]),
                       lane_type=LaneType.BIKE, is_intersection=False, right_neighbor=4,
                       left_mark=LaneMarkType.DOUBLE_SOLID_YELLOW, right_mark=LaneMarkType.NONE)
    out = build_lane_arrays((lane,), FeatureConfig.av2(), IDENTITY)
    assert out["lanes/features"].shape == (1, 10, 16)
    assert out["lanes/features_sc"].shape == (1, 10, 14)
    # intersection, type (vehicle, bike, bus), cross left (yes, no, other), cross right, l, r
    assert out["lanes/features"][0, 3, 4:].tolist() == [0, 0, 1, 0, 0, 1, 0, 0, 0, 1, 0, 1]
    assert out["lanes/features_sc"][0, 3, 2:].tolist() == [0, 0, 1, 0, 0, 1, 0, 0, 0, 1, 0, 1]


def test_crossability_classes():
    assert crossability(LaneMarkType.DASHED_WHITE) == (1.0, 0.0, 0.0)
    assert crossability(LaneMarkType.SOLID_DASH_WHITE) == (0.0, 1.0, 0.0)
    assert crossability(LaneMarkType.UNKNOWN) == (0.0, 0.0, 1.0)
    assert crossability(None) == (0.0, 0.0, 1.0)


def test_no_lanes_gives_empty_arrays():
    out = build_lane_arrays((), FeatureConfig.av1(), IDENTITY)
    assert out["lanes/features"].shape == (0, 10, 10)
    assert out["lanes/features_sc"].shape == (0, 10, 8)
    assert out["lanes/ctrs"].shape == (0, 2)


def test_anchor_is_the_mean_of_11_samples_and_direction_the_chord():
    # one 8 m part along an L: 11 samples at 0.8 m spacing, 5 along +x then 5 along +y
    lane = LaneSegment(id=1, centerline=np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]))
    out = build_lane_arrays((lane,), FeatureConfig.av1(), IDENTITY)
    s = np.linspace(0.0, 8.0, 11)
    samples = np.where(s[:, None] <= 4.0, np.stack([s, 0 * s], -1),
                       np.stack([np.full(11, 4.0), s - 4.0], -1))
    anchor = samples.mean(axis=0)
    u = (samples[-1] - samples[0]) / np.linalg.norm(samples[-1] - samples[0])
    assert np.allclose(out["lanes/ctrs"][0], anchor, atol=1e-6)
    assert np.allclose(out["lanes/vecs"][0], u, atol=1e-6)
    rot = np.array([[u[0], -u[1]], [u[1], u[0]]])
    local = (samples - anchor) @ rot
    assert np.allclose(out["lanes/features"][0, :, 0:2], (local[:-1] + local[1:]) / 2, atol=1e-5)
    assert np.allclose(out["lanes/features"][0, :, 2:4], np.diff(local, axis=0), atol=1e-5)


def test_closed_and_microscopic_lanes_give_no_nan():
    loop = LaneSegment(id=1, centerline=np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 3.0],
                                                  [0.0, 0.0]]))
    tiny = LaneSegment(id=2, centerline=np.array([[150.0, 150.0], [150.000002, 150.0]]))
    good = LaneSegment(id=3, centerline=np.array([[0.0, 5.0], [9.0, 5.0]]))
    out = build_lane_arrays((loop, tiny, good), FeatureConfig.av1(), IDENTITY)
    assert out["lanes/lane_index"].tolist() == [1, 2]  # the loop's chord is zero: dropped
    assert all(np.isfinite(v).all() for v in out.values() if v.dtype.kind == "f")
