"""The generator's fast paths give exactly what the straightforward code gives (bit for bit).

The synthetic data must not change when the generator gets faster: these tests compare each
shortcut with the plain numpy / json / pyarrow formulation it replaces, on the generator's own
inputs as well as on random ones.
"""

from __future__ import annotations

import gc
import json

import numpy as np
import pyarrow as pa
import pytest

from trajbench.datasets.synthetic import (
    AV1_SPEC,
    AV2_SPEC,
    av2_writer,
    draw_av1_scene,
    draw_av2_scene,
    generate,
    generator,
    motion,
    scene_rng,
)
from trajbench.datasets.synthetic import polylines as pl
from trajbench.datasets.synthetic.draws import Choice
from trajbench.datasets.synthetic.network import IdSource
from trajbench.datasets.synthetic.population import populate_steps
from trajbench.datasets.synthetic.roads import build_network
from trajbench.datasets.synthetic.routes import build_path
from trajbench.datasets.synthetic.scenes import WARMUP, _sim_times


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal bit for bit (NaNs and signed zeros included)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def _moving_average_reference(x: np.ndarray, width: int, axis: int = -1) -> np.ndarray:
    if width <= 1:
        return x
    half = width // 2
    pad = [(0, 0)] * x.ndim
    pad[axis] = (half, half)
    c = np.cumsum(np.pad(x, pad, mode="edge"), axis=axis, dtype=np.float64)
    c = np.concatenate([np.zeros_like(np.take(c, [0], axis=axis)), c], axis=axis)
    n = x.shape[axis]
    return (
        np.take(c, np.arange(width, width + n), axis=axis) - np.take(c, np.arange(n), axis=axis)
    ) / width


def test_polyline_helpers_match_numpy() -> None:
    rng = np.random.default_rng(0)
    ends = [(0.0, 1.0), (0.0, 0.0), (-3.7, 12.25), (5.0, -5.0), (1e-300, 2e-300), (0.0, 1e-320)]
    for a, b in ends:
        for num in (0, 1, 2, 3, 7, 64, 301):
            assert _same(pl.linspace(a, b, num), np.linspace(a, b, num)), (a, b, num)
    for _ in range(200):
        p = int(rng.integers(2, 80))
        poly = np.cumsum(rng.normal(size=(p, 2)) * rng.uniform(0.01, 5.0), axis=0)
        h = np.cumsum(rng.normal(0, 1.5, p))
        h[rng.random(p) < 0.1] += np.pi  # jumps of exactly pi: numpy's boundary rule
        assert _same(pl.gradient(poly), np.gradient(poly, axis=0))
        assert _same(pl.gradient(h), np.gradient(h))
        assert _same(pl.unwrap(h), np.unwrap(h))
        assert _same(
            pl.arclength(poly),
            np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))]),
        )
        t = pl.tangents(poly)
        assert _same(pl.left_normals(poly), np.stack([-t[:, 1], t[:, 0]], axis=-1))
        for width in (1, 3, 5, 9, 15):
            assert _same(pl.moving_average(h, width), _moving_average_reference(h, width))
    noise = rng.normal(size=(7, 41, 2))
    for width in (7, 9, 15):
        got = pl.moving_average(noise, width, axis=1)
        assert _same(got, _moving_average_reference(noise, width, axis=1))
        assert _same(
            pl.moving_average(noise[..., 0], width, axis=1),
            _moving_average_reference(noise[..., 0], width, axis=1),
        )
    with pytest.raises(ValueError):
        pl.gradient(np.zeros((1, 2)))


def test_choice_draws_like_generator_choice() -> None:
    meta = np.random.default_rng(1)
    for trial in range(200):
        k = int(meta.integers(1, 40))
        p = meta.random(k) ** 3
        p /= p.sum()
        items = [f"item{i}" for i in range(k)]
        fast, slow = np.random.default_rng(trial), np.random.default_rng(trial)
        choice = Choice(items, p)
        for _ in range(30):
            assert choice(fast) == str(slow.choice(items, p=p))
        assert fast.random() == slow.random()  # the same stream afterwards
    with pytest.raises(ValueError):
        Choice([1, 2], [1.0])


def _jobs(spec, seeds) -> list[motion.SimJob]:
    """The road-user simulations the generator asks for on fresh networks."""
    jobs = []
    for seed in seeds:
        rng = np.random.default_rng([seed, 77])
        net = build_network(rng, IdSource(rng, 1000), bikes=spec.bikes)
        times = _sim_times(rng, spec)
        jobs.append(next(populate_steps(rng, net, times, WARMUP, spec.bikes)))
    return jobs


def _simulate_reference(paths, drv: motion.Drivers, times: np.ndarray) -> np.ndarray:
    """The IDM loop written plainly, one scene at a time (what `simulate` must reproduce)."""
    n, steps = len(paths), len(times)
    if n == 0:
        return np.zeros((0, steps))
    g_max = max(len(p.cum) for p in paths)
    env = np.zeros((n, g_max))
    k_max = max(len(p.lane_ids) for p in paths)
    lane_ids = np.full((n, k_max + 1), -1, dtype=np.int64)
    enter = np.full((n, k_max + 1), np.inf)
    origin = np.zeros((n, k_max + 1))
    for i, p in enumerate(paths):
        e = p.speed_limit(drv.a_lat[i], 1.6)
        env[i, : len(e)], env[i, len(e) :] = e, e[-1]
        k = len(p.lane_ids)
        lane_ids[i, :k], enter[i, :k], origin[i, :k] = p.lane_ids, p.lane_enter, p.lane_origin
    enter[:, 0] = -np.inf
    stop_s = np.array([p.stop_s for p in paths])
    is_light = np.array([p.control == "light" for p in paths])
    is_stop = np.array([p.control == "stop" for p in paths])
    rows = np.arange(n)
    s, v = drv.s0.astype(np.float64).copy(), drv.v0.astype(np.float64).copy()
    committed, released = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    waited = np.zeros(n)
    inv_ab = 1.0 / (2.0 * np.sqrt(drv.a_max * drv.b_comf))
    half = 0.5 * (drv.length[:, None] + drv.length[None, :])
    no_self = ~np.eye(n, dtype=bool)
    step_idx = np.arange(steps)[:, None]
    red_all = (step_idx >= drv.red_from) & (step_idx < drv.red_until) & is_light
    newly_red = red_all & ~np.concatenate([np.zeros((1, n), dtype=bool), red_all[:-1]])
    out = np.empty((steps, n))
    lead, shift = rows.copy(), np.full(n, np.inf)
    for t in range(steps):
        out[t] = s
        if t == steps - 1:
            break
        dt = times[t + 1] - times[t]
        if t % motion.LEADER_EVERY == 0:
            k = np.sum(s[:, None] >= enter, axis=1) - 1
            cur, nxt = lane_ids[rows, k], lane_ids[rows, k + 1]
            same = cur[None, :] == cur[:, None]
            on_next = (cur[None, :] == nxt[:, None]) & (nxt[:, None] >= 0)
            sh = (
                np.where(
                    same,
                    origin[rows, k][:, None],
                    np.where(on_next, origin[rows, k + 1][:, None], np.inf),
                )
                - origin[rows, k][None, :]
            )
            rel = s[None, :] + sh - s[:, None]
            rel = np.where((rel > 0) & no_self, rel, np.inf)
            lead = np.argmin(rel, axis=1)
            shift = np.where(np.isinf(rel[rows, lead]), np.inf, sh[rows, lead])
        g_lead = np.maximum(s[lead] + shift - s - half[rows, lead], 0.1)
        g_stop = stop_s - s - 1.0
        committed |= newly_red[t] & (g_stop < v * v / 6.0 + 0.5)
        waited += (g_stop < 3.0) & (v < 0.3) & is_stop
        released |= waited >= drv.stop_wait
        active = ((red_all[t] & ~committed) | (is_stop & ~released)) & (g_stop > -0.5)
        idx = np.minimum(np.maximum((s + v).astype(np.int64), 0), g_max - 1)
        v_free = np.maximum(np.minimum(drv.v_des[:, t], env[rows, idx]), 0.5)
        free = 1.0 - (v / v_free) ** 4
        star = drv.gap_min + np.maximum(v * drv.headway + v * (v - v[lead]) * inv_ab, 0.0)
        star_stop = 0.5 + 0.5 * v * drv.headway + v * v * inv_ab
        inter_stop = np.where(active, (star_stop / np.maximum(g_stop, 0.1)) ** 2, 0.0)
        acc = drv.a_max * (free - np.maximum((star / g_lead) ** 2, inter_stop)) + drv.a_noise[:, t]
        acc = np.minimum(np.maximum(acc, motion.A_MIN), drv.a_max)
        v_new = np.maximum(v + acc * dt, 0.0)
        s = s + 0.5 * (v + v_new) * dt
        v = v_new
    return out.T.copy()


def test_batched_simulation_is_the_one_scene_simulation() -> None:
    jobs = _jobs(AV2_SPEC, range(8)) + _jobs(AV1_SPEC, range(4))  # two step counts, jittered dt
    controls = {p.control for paths, _, _ in jobs for p in paths}
    assert {"light", "stop", "none"} <= controls
    none = np.zeros(0)
    fields = (
        "a_max",
        "b_comf",
        "headway",
        "gap_min",
        "length",
        "s0",
        "v0",
        "red_from",
        "red_until",
        "stop_wait",
        "a_lat",
    )
    empty = motion.Drivers(
        v_des=np.zeros((0, 140)), a_noise=np.zeros((0, 140)), **dict.fromkeys(fields, none)
    )
    jobs.insert(3, ([], empty, jobs[0][2]))
    reference = [_simulate_reference(*job) for job in jobs]
    assert reference[3].shape == (0, 140)
    for got, want in zip(motion.simulate_many(jobs), reference, strict=True):
        assert _same(got, want)
    for job, want in zip(jobs[:3], reference[:3], strict=True):
        assert _same(motion.simulate(*job), want)
    rev = motion.simulate_many(jobs[::-1])[::-1]  # the batch's composition does not matter
    assert all(_same(a, b) for a, b in zip(rev, reference, strict=True))


def test_run_many_draws_the_scenes_run_draws() -> None:
    def draws(i: int):
        return generator.draw_av2_scene_steps(scene_rng(4, "val", i))

    together = motion.run_many([draws(i) for i in range(6)])
    for i, (scene, city, start, ground) in enumerate(together):
        alone = draw_av2_scene(scene_rng(4, "val", i))
        assert (city, start, ground) == alone[1:]
        assert _same(scene.positions, alone[0].positions)
        assert (
            _same(scene.velocities, alone[0].velocities)
            and scene.numbers.tolist() == alone[0].numbers.tolist()
        )
    av1 = motion.run_many(
        [generator.draw_av1_scene_steps(4, scene_rng(4, "val", i)) for i in range(3)]
    )
    for i, (scene, city, start) in enumerate(av1):
        alone = draw_av1_scene(4, scene_rng(4, "val", i))
        assert (city, start) == alone[1:] and _same(scene.positions, alone[0].positions)


def test_build_path_shares_geometry_without_changing_draws() -> None:
    rng = np.random.default_rng(3)
    net = build_network(rng, IdSource(rng, 1000))
    lane = next(k for k, v in net.lanes.items() if not v.is_intersection and v.successors)
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    first = build_path(net, lane, a)
    second = build_path(net, lane, b)  # same draws: the same route, served from the cache
    assert second is first and a.random() == b.random()
    assert net.transformed(0.3, np.array([10.0, 5.0])).path_cache == {}


def _points_reference(xy: np.ndarray, z) -> list[dict[str, float]]:
    zz = np.broadcast_to(np.asarray(z, dtype=np.float64), xy.shape[:1])
    arr = np.round(np.column_stack([xy, zz]), 2).tolist()
    return [{"x": x, "y": y, "z": z_} for x, y, z_ in arr]


def test_map_archive_and_json_match_the_plain_construction() -> None:
    for i in range(4):
        scene, _, _, ground = draw_av2_scene(scene_rng(2, "train", i))
        net = scene.network

        def height(xy: np.ndarray, ground=ground, net=net) -> np.ndarray:
            return (
                ground[0]
                + ground[1] * (xy[:, 0] - net.centre[0])
                + ground[2] * (xy[:, 1] - net.centre[1])
            )

        archive = av2_writer.map_archive(net, ground)
        for lane in net.lanes.values():
            got = archive["lane_segments"][str(lane.id)]
            assert got["centerline"] == _points_reference(lane.centerline, 0.0)
            assert got["left_lane_boundary"] == _points_reference(
                lane.left_boundary, height(lane.left_boundary)
            )
            assert got["right_lane_boundary"] == _points_reference(
                lane.right_boundary, height(lane.right_boundary)
            )
        for k, poly in enumerate(net.drivable):
            area = archive["drivable_areas"][str(av2_writer._area_id(net, k))]
            assert area["area_boundary"] == _points_reference(poly, height(poly))
        for c in net.crossings:
            got = archive["pedestrian_crossings"][str(c.id)]
            assert got["edge1"] == _points_reference(c.edge1, height(c.edge1))
            assert got["edge2"] == _points_reference(c.edge2, height(c.edge2))
        assert av2_writer.map_json_bytes(archive) == json.dumps(archive, sort_keys=True).encode(
            "utf-8"
        )
    tricky = {"b": [{"x": -0.0, "y": 0.01, "z": 1234567.89}], "a": {"1": None, "0": [True, False]}}
    assert av2_writer.map_json_bytes(tricky) == json.dumps(tricky, sort_keys=True).encode("utf-8")


def test_scenario_table_matches_object_columns() -> None:
    scene, city, start_ns, _ = draw_av2_scene(scene_rng(2, "val", 1))
    for sc in (scene, scene.truncated(50)):
        table = av2_writer.scenario_table(sc, "abc", city, start_ns)
        tr, _ = np.nonzero(sc.valid)
        ids = np.array(av2_writer.track_ids(sc), dtype=object)
        assert table.column("track_id").combine_chunks().equals(pa.array(ids[tr], type=pa.string()))
        types = np.array(sc.object_types, dtype=object)[tr]
        assert (
            table.column("object_type").combine_chunks().equals(pa.array(types, type=pa.string()))
        )
        for name, value in (
            ("scenario_id", "abc"),
            ("city", city),
            ("focal_track_id", ids[sc.focal]),
        ):
            want = pa.array(np.full(len(tr), value, dtype=object), type=pa.string())
            assert table.column(name).combine_chunks().equals(want)


def test_generate_restores_the_garbage_collector(tmp_path) -> None:
    before = gc.get_freeze_count()
    generate("av2", tmp_path, 1, seed=0, split="val", progress=False)
    assert gc.get_freeze_count() == before and gc.isenabled()
