"""Closed-loop metric pieces: box overlap, collisions, kinematics, divergences, aggregation."""

from __future__ import annotations

import numpy as np
import pytest

from trajbench.scene import ObjectType
from trajbench.sim.kinematics import (
    BINS,
    histogram,
    jensen_shannon,
    kinematics,
    log_headings,
    step_heading,
)
from trajbench.sim.metrics import aggregate
from trajbench.sim.safety import BOX_SIZES, box_sizes, boxes_overlap, collisions

UNIT = np.array([1.0, 1.0])


def _overlap(xa, ha, sa, xb, hb, sb) -> bool:
    return bool(boxes_overlap(np.array(xa, float), np.float64(ha), np.array(sa, float),
                              np.array(xb, float), np.float64(hb), np.array(sb, float)))


def test_box_overlap_uses_orientation():
    assert _overlap([0, 0], 0, UNIT, [0.99, 0], 0, UNIT)
    assert not _overlap([0, 0], 0, UNIT, [1.01, 0], 0, UNIT)
    # a unit square turned 45 degrees reaches 0.707 m from its centre along x
    assert _overlap([0, 0], 0, UNIT, [1.2, 0], np.pi / 4, UNIT)
    assert not _overlap([0, 0], 0, UNIT, [1.22, 0], np.pi / 4, UNIT)
    car = BOX_SIZES[ObjectType.VEHICLE]
    assert _overlap([0, 0], 0, car, [4.4, 0], 0, car)  # nose to tail
    assert _overlap([0, 0], 0, car, [3.0, 0], np.pi / 2, car)  # T-bone: 2.25 + 1.0 > 3.0
    assert not _overlap([0, 0], 0, car, [3.3, 0], np.pi / 2, car)
    assert not _overlap([0, 0], np.pi / 2, car, [4.4, 0], np.pi / 2, car)  # side by side
    assert not _overlap([0, 0], 0, car, [0, 2.05], 0, car)
    assert _overlap([0, 0], 0, car, [0, 1.95], 0, car)


def test_collisions_exclude_self_and_absent_tracks():
    pos = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.6], [30.0, 0.0]])
    heads = np.zeros(4)
    present = np.array([True, True, False, True])
    sizes = box_sizes((ObjectType.PEDESTRIAN,) * 4)
    hit = collisions(np.array([0, 3]), pos, heads, present, sizes, "box")
    np.testing.assert_array_equal(hit, [[False, True, False, False], [False] * 4])
    near = collisions(np.array([0]), pos, heads, np.ones(4, bool), sizes, "distance")
    np.testing.assert_array_equal(near, [[False, True, True, False]])
    with pytest.raises(ValueError, match="unknown collision method"):
        collisions(np.array([0]), pos, heads, present, sizes, "circles")


def test_kinematics_of_constant_acceleration_and_turning():
    t = np.arange(12) * 0.1
    x = 0.5 * 2.0 * t**2 + 5.0 * t  # a = 2 m/s^2 from 5 m/s
    line = np.stack([x, np.zeros_like(x)], -1)[None]
    k = kinematics(line, np.zeros((1, 12)), t, 8)
    np.testing.assert_allclose(k["accel"], 2.0, atol=1e-9)
    np.testing.assert_allclose(k["jerk"], 0.0, atol=1e-6)
    np.testing.assert_allclose(k["speed"][0], 5.0 + 2.0 * (t[3:11] + 0.05), atol=1e-9)
    omega, radius = 0.5, 10.0
    circle = radius * np.stack([np.sin(omega * t), 1 - np.cos(omega * t)], -1)[None]
    heads = log_headings(circle, np.ones((1, 12), bool), np.array([11]))
    k = kinematics(circle, heads, t, 8)
    np.testing.assert_allclose(k["yaw_rate"], omega, atol=1e-9)
    np.testing.assert_allclose(k["speed"], k["speed"][0, 0], atol=1e-9)
    with pytest.raises(ValueError, match="9 steps need 13 positions, got 12"):
        kinematics(circle, heads, t, 9)


def test_heading_rule_holds_when_slow_and_never_peeks_past_lookahead():
    assert step_heading(np.array([1.0]), np.zeros((1, 2)), np.array([[0.01, 0.01]])) == 1.0
    assert step_heading(np.array([1.0]), np.zeros((1, 2)), np.array([[0.0, 1.0]])) == \
        pytest.approx(np.pi / 2)
    # stands still for 4 steps, then drives north
    pos = np.zeros((1, 8, 2))
    pos[0, 4:, 1] = np.arange(1, 5)
    valid = np.ones((1, 8), bool)
    np.testing.assert_allclose(log_headings(pos, valid, np.array([7]))[0], np.pi / 2)
    blind = log_headings(pos, valid, np.array([3]))[0]  # the move is after the lookahead
    np.testing.assert_allclose(blind[:4], 0.0)
    np.testing.assert_allclose(blind[4:], np.pi / 2)


def test_histograms_and_jensen_shannon():
    counts = histogram(np.array([-5.0, 0.1, 39.9, 100.0]), "speed")
    assert counts.sum() == 4 and counts[0] == 2 and counts[-1] == 2
    assert len(counts) == len(BINS["speed"]) - 1
    p = np.array([3, 1, 0, 0])
    assert jensen_shannon(p, p * 5) == 0.0
    assert jensen_shannon(p, np.array([0, 0, 2, 2])) == pytest.approx(1.0)
    q = np.array([1, 1, 1, 1])
    assert jensen_shannon(p, q) == pytest.approx(jensen_shannon(q, p))
    assert 0.0 < jensen_shannon(p, q) < 1.0
    assert jensen_shannon(p, np.zeros(4)) is None


def _result(agents: int, ade: float, collided: int, hist: list[int]) -> dict:
    counts = {"agents": agents, "ade_sum": ade * agents, "fde_sum": 2 * ade * agents,
              "collided": collided, "collided_distance": 0, "log_collided": 0,
              "map_agents": agents, "offroad": 0, "log_offroad": 0}
    h = {k: np.zeros(len(v) - 1, int).tolist() for k, v in BINS.items()}
    h["speed"][: len(hist)] = hist
    return {"counts": counts, "focal_ade": ade, "focal_fde": 2 * ade,
            "histograms": {"sim": h, "log": {k: list(v) for k, v in h.items()}}}


def test_aggregate_is_agent_weighted_with_pooled_histograms():
    results = [_result(1, 1.0, 1, [1]), _result(3, 3.0, 0, [0, 3])]
    results[1]["histograms"]["log"]["speed"] = [3] + [0] * 79  # differs from its sim
    agg = aggregate(results)
    assert agg["num_scenarios"] == 2 and agg["num_agents"] == 4
    assert agg["ade"] == pytest.approx((1.0 + 9.0) / 4)
    assert agg["focal_ade"] == pytest.approx(2.0)
    assert agg["collision_rate"] == pytest.approx(0.25)
    # pooled sim speed counts [1, 3] against log [4, 0]
    assert agg["jsd"]["speed"] == pytest.approx(jensen_shannon([1, 3], [4, 0]))
    assert agg["jsd"]["accel"] is None
    assert aggregate([]) == {"num_scenarios": 0}
