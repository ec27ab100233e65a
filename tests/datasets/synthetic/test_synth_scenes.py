"""The generative model in memory: plausible motion, varied difficulty, genuinely open futures."""

from __future__ import annotations

import numpy as np
import pytest

from trajbench.datasets.synthetic import draw_av1_scene, draw_av2_scene, scene_rng
from trajbench.datasets.synthetic import polylines as pl
from trajbench.datasets.synthetic.network import IdSource
from trajbench.datasets.synthetic.roads import build_network


@pytest.fixture(scope="module")
def scenes():
    return [draw_av2_scene(scene_rng(11, "train", i))[0] for i in range(30)]


def _heading_change(xy: np.ndarray) -> float:
    d = np.diff(xy, axis=0)
    d = d[np.hypot(*d.T) > 0.05]
    if len(d) < 2:
        return 0.0
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return float(abs(np.median(h[-5:]) - np.median(h[:5])))


def test_same_seed_same_scene() -> None:
    a, b = (draw_av2_scene(scene_rng(5, "val", 3))[0] for _ in range(2))
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.object_types == b.object_types and list(a.numbers) == list(b.numbers)
    c = draw_av2_scene(scene_rng(5, "val", 4))[0]
    assert c.positions.shape != a.positions.shape or not np.allclose(c.positions, a.positions)


def test_focal_difficulty_varies(scenes) -> None:
    turned_in_future = easy = hard = 0
    for sc in scenes:
        xy = sc.positions[sc.focal]
        past, future = _heading_change(xy[:50]), _heading_change(xy[49:])
        if sc.focal_mode == "branch":
            assert sc.network.kind in ("crossroads", "tjunction")
        if past < 0.1 and future > np.deg2rad(45):
            turned_in_future += 1  # straight history, turning future: only the map hints at it
        # constant-velocity extrapolation from the last 0.5 s over the 6 s horizon
        cv = xy[49] + (xy[49] - xy[44]) / 0.5 * 6.0
        fde = float(np.hypot(*(cv - xy[109])))
        easy += fde < 8.0
        hard += fde > 20.0
    assert turned_in_future >= 3 and easy >= 2 and hard >= 5


def test_focal_agents_are_mined_for_manoeuvres(scenes) -> None:
    """Most focal agents do something (AV1-style mining); each mode's focal does what it says."""
    modes = [sc.focal_mode for sc in scenes]
    assert sum(m in ("turn", "branch", "speed", "lane_change") for m in modes) >= 0.75 * len(modes)
    assert modes.count("turn") >= 0.3 * len(modes)
    for sc in scenes:
        xy, t_obs = sc.positions[sc.focal], 49
        if sc.focal_mode == "turn":  # measured on the noisy output, the clean threshold is 0.6
            assert _heading_change(xy[t_obs:]) > 0.45, sc.focal_mode
        if sc.focal_mode == "speed":
            v = np.hypot(*np.diff(pl.moving_average(xy, 5, axis=0), axis=0).T) / 0.1
            v_obs, v_future = v[t_obs - 3], v[t_obs + 2 : -3]
            stops_or_starts = v_future.min() < 1.0 or v_obs < 1.5
            assert stops_or_starts or abs(v_future[-1] - v_obs) > 2.0, (v_obs, v_future[-1])


def test_branch_choice_is_independent_of_the_history() -> None:
    """Focal agents in "branch" mode with the same kind of history turn every way."""
    turns = set()
    for i in range(120):
        sc = draw_av2_scene(scene_rng(21, "train", i))[0]
        if sc.focal_mode != "branch":
            continue
        xy = sc.positions[sc.focal]
        d0, d1 = xy[49] - xy[40], xy[-1] - xy[-10]
        cross = d0[0] * d1[1] - d0[1] * d1[0]
        angle = np.arctan2(cross, d0 @ d1)
        turns.add("LEFT" if angle > 0.6 else "RIGHT" if angle < -0.6 else "NONE")
        if len(turns) == 3:
            break
    assert turns == {"LEFT", "RIGHT", "NONE"}


def test_vehicles_stay_on_lanes_and_never_collide(scenes) -> None:
    for sc in scenes[:8]:
        lane_pts = np.concatenate(
            [pl.resample(lane.centerline, 0.5) for lane in sc.network.lanes.values()]
        )
        movers = [
            i
            for i, t in enumerate(sc.object_types)
            if t in ("vehicle", "bus")
            and np.hypot(*np.diff(sc.positions[i][sc.valid[i]], axis=0).T).mean() > 0.2
        ]
        for i in movers:
            xy = sc.positions[i][sc.valid[i]][::5]
            d = np.sqrt(((xy[:, None] - lane_pts[None]) ** 2).sum(-1)).min(1)
            assert d.max() < 2.0, f"track {sc.numbers[i]} leaves its lane by {d.max():.2f} m"
        veh = [i for i, t in enumerate(sc.object_types) if t in ("vehicle", "bus", "motorcyclist")]
        for a in veh:
            for b in veh:
                if a < b:
                    both = sc.valid[a] & sc.valid[b]
                    gap = np.hypot(*(sc.positions[a][both] - sc.positions[b][both]).T)
                    assert not len(gap) or gap.min() > 1.4


def test_accelerations_are_physical(scenes) -> None:
    for sc in scenes:
        for i, t in enumerate(sc.object_types):
            if t != "vehicle" or not sc.valid[i].all():
                continue
            v = np.hypot(*sc.velocities[i].T)
            assert v.max() < 25.0
            acc = np.diff(pl.moving_average(v, 5)) / 0.1
            assert np.abs(acc).max() < 9.0


def test_scenes_contain_every_kind_of_road_user(scenes) -> None:
    types = {t for sc in scenes for t in sc.object_types}
    assert {"vehicle", "pedestrian", "cyclist", "static"} <= types
    stopped = sum(
        1
        for sc in scenes
        for i in range(len(sc.numbers))
        if sc.object_types[i] == "vehicle"
        and sc.valid[i].all()
        and np.hypot(*sc.velocities[i].T).min() < 0.3
        and np.hypot(*sc.velocities[i].T).max() > 3.0
    )
    assert stopped >= 3  # vehicles that stop and go (lights, stop signs, queues)


def test_network_connectors_and_marks() -> None:
    kinds, turns = set(), set()
    for i in range(12):
        rng = np.random.default_rng([0, i])
        net = build_network(rng, IdSource(rng, 1000))
        kinds.add(net.kind)
        for lane in net.lanes.values():
            if lane.is_intersection:
                turns.add(lane.turn_direction)
                assert lane.left_neighbor is None and lane.right_neighbor is None
                assert len(lane.predecessors) == 1 and len(lane.successors) == 1
            else:
                assert lane.turn_direction == "NONE"
            if lane.change_left is not None:
                assert lane.left_mark == "DASHED_WHITE" and lane.left_neighbor == lane.change_left
    assert kinds == {"crossroads", "tjunction", "straight", "curved"}
    assert turns == {"LEFT", "RIGHT", "NONE"}


def test_av1_scene_lies_on_its_tile() -> None:
    sc, city, start = draw_av1_scene(4, scene_rng(4, "train", 0))
    assert city in ("PIT", "MIA") and 3.159e8 < start < 3.16e8
    assert sc.positions.shape[1] == 50 and sc.valid[sc.focal].all() and sc.valid[sc.av].all()
    assert np.all(np.abs(np.diff(sc.times) - 0.1) < 0.011)
    xmin, ymin, xmax, ymax = sc.network.bounds()
    xy = sc.positions[sc.valid]
    assert (xy[:, 0] > xmin - 30).all() and (xy[:, 0] < xmax + 30).all()
    assert (xy[:, 1] > ymin - 30).all() and (xy[:, 1] < ymax + 30).all()
