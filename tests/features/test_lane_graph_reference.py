"""`build_lane_graph` (vectorised) is bit-identical to the per-lane code it replaced.

`reference_build_lane_graph` is that code, kept verbatim as the slow reference: one Python pass
per lane with a distance matrix per lane pair, and dicts / sets for the successor links. Both are
compared with `np.array_equal` (rows in order) and on dtype on real AV2 scenes, synthetic scenes,
random maps and small adversarial maps.
"""

from __future__ import annotations

import numpy as np
import pytest

from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.features.actors import scene_frame
from trajbench.features.config import FeatureConfig
from trajbench.features.frames import SceneFrame
from trajbench.features.lane_graph import build_lane_graph, node_positions
from trajbench.features.lanes import lane_primitives
from trajbench.scene import LaneSegment

IDENTITY = SceneFrame(origin=np.zeros(2), theta=0.0)
KEYS = ("lane_graph/suc", "lane_graph/left", "lane_graph/right")


# --- the reference: the per-lane implementation as it was before vectorisation ----------------


def _reference_successor_edges(lanes, lane_index, segment, n):
    s = len(lane_index)
    base = np.arange(s) * n
    within = np.stack([(base[:, None] + np.arange(n - 1)).ravel(),
                       (base[:, None] + np.arange(1, n)).ravel()], -1)
    same_lane = lane_index[1:] == lane_index[:-1]
    chain = np.stack([base[:-1][same_lane] + n - 1, base[1:][same_lane]], -1)
    first_seg: dict[int, int] = {}
    last_seg: dict[int, int] = {}
    for idx, (lane, seg) in enumerate(zip(lane_index.tolist(), segment.tolist(), strict=True)):
        if seg == 0:
            first_seg[lane] = idx
        last_seg[lane] = idx
    pos = {lane.id: i for i, lane in enumerate(lanes)}
    pairs: set[tuple[int, int]] = set()
    for i, lane in enumerate(lanes):
        pairs.update((i, pos[j]) for j in lane.successors if j in pos)
        pairs.update((pos[j], i) for j in lane.predecessors if j in pos)
    links = [(last_seg[a] * n + n - 1, first_seg[b] * n) for a, b in sorted(pairs)
             if a in last_seg and b in first_seg]
    across = np.array(links, dtype=np.int64).reshape(-1, 2)
    return np.concatenate([within, chain.reshape(-1, 2), across])


def _reference_neighbour_edges(lanes, lane_index, ctrs, vecs, n, side, config):
    pos = {lane.id: i for i, lane in enumerate(lanes)}
    nodes_of_lane: dict[int, np.ndarray] = {}
    for lane in np.unique(lane_index):
        segs = np.flatnonzero(lane_index == lane)
        nodes_of_lane[int(lane)] = (segs[:, None] * n + np.arange(n)).ravel()
    edges = []
    for lane, src in nodes_of_lane.items():
        nb = getattr(lanes[lane], f"{side}_neighbor")
        dst = nodes_of_lane.get(pos.get(nb, -1)) if nb is not None else None
        if dst is None:
            continue
        d = np.linalg.norm(ctrs[src][:, None] - ctrs[dst][None], axis=-1)
        nearest = d.argmin(axis=1)
        cos = (vecs[src] * vecs[dst[nearest]]).sum(-1)
        ok = (d[np.arange(len(src)), nearest] < config.neighbor_max_distance) & (
            cos > np.cos(config.neighbor_max_angle))
        edges.append(np.stack([src[ok], dst[nearest[ok]]], -1))
    return np.concatenate(edges) if edges else np.zeros((0, 2), dtype=np.int64)


def reference_build_lane_graph(lanes, lane_arrays, config):
    n = config.nodes_per_segment
    lane_index, segment = lane_arrays["lanes/lane_index"], lane_arrays["lanes/segment"]
    suc = _reference_successor_edges(lanes, lane_index, segment, n)
    out = {"lane_graph/suc": suc[np.lexsort((suc[:, 1], suc[:, 0]))].astype(np.int32)}
    ctrs, vecs = node_positions(lane_arrays)
    for side in ("left", "right"):
        out[f"lane_graph/{side}"] = _reference_neighbour_edges(
            lanes, lane_index, ctrs, vecs, n, side, config).astype(np.int32)
    return out


# --- helpers ---------------------------------------------------------------------------------


def assert_matches_reference(lanes, arrays, config) -> dict[str, np.ndarray]:
    got = build_lane_graph(lanes, arrays, config)
    want = reference_build_lane_graph(lanes, arrays, config)
    assert sorted(got) == sorted(want)
    for key in KEYS:
        assert got[key].dtype == want[key].dtype == np.int32, key
        assert got[key].shape == want[key].shape, key
        assert np.array_equal(got[key], want[key]), key
    return got


#: layouts and thresholds to compare under: the presets, and loose thresholds (more edges, more
#: far-away nearest nodes)
CONFIGS = {
    "av2": FeatureConfig.av2(),
    "av1": FeatureConfig.av1(),
    "av2-loose": FeatureConfig.av2(neighbor_max_distance=50.0, neighbor_max_angle=3.0),
}


def check_scene(scene) -> int:
    """Compare on `scene` under every `CONFIGS` entry, lanes as `build_primitives` makes them;
    returns the number of neighbour edges seen (to show the comparison was not vacuous)."""
    edges = 0
    for config in CONFIGS.values():
        arrays = lane_primitives(scene.map.lanes, config, scene_frame(scene, config))
        got = assert_matches_reference(scene.map.lanes, arrays, config)
        edges += len(got["lane_graph/left"]) + len(got["lane_graph/right"])
    return edges


def lane(lane_id, points, **kw) -> LaneSegment:
    return LaneSegment(id=lane_id, centerline=np.asarray(points, dtype=np.float64), **kw)


# --- real and synthetic scenes -----------------------------------------------------------------


@pytest.mark.parametrize("split", ["val", "test", "fixture-variant"])
def test_real_av2_scenes_match_reference(av2_root, split):
    if not (av2_root / split).is_dir():
        pytest.skip(f"no AV2 split {split!r} under {av2_root}")
    adapter = Av2Adapter()
    files = adapter.scenario_files(av2_root, split)
    edges = sum(check_scene(adapter.load(path, split)) for path in files)
    assert edges > 0


def test_synthetic_av2_scenes_match_reference(tmp_path):
    from trajbench.datasets.synthetic import generate

    generate("av2", tmp_path, 4, seed=5, split="val", progress=False)
    adapter = Av2Adapter()
    edges = sum(check_scene(adapter.load(path, "val"))
                for path in adapter.scenario_files(tmp_path, "val"))
    assert edges > 0


def test_synthetic_av1_scenes_match_reference(synth_root):
    from trajbench.datasets.synthetic_source import SyntheticAdapter

    adapter = SyntheticAdapter()
    edges = sum(check_scene(adapter.load(path, "val"))
                for path in adapter.scenario_files(synth_root, "val"))
    assert edges > 0


# --- random maps -------------------------------------------------------------------------------


def random_map(rng: np.random.Generator) -> tuple[LaneSegment, ...]:
    """Lanes with repeated ids, ids missing from the map, self links, zero-length lanes and
    closed loops (dropped segments), on a small grid so that neighbours are often in range and
    distances often tie."""
    num = int(rng.integers(0, 12))
    ids = rng.integers(0, max(num, 1) + 2, size=num)  # repeats, and ids no lane has

    def some_id():
        return None if rng.random() < 0.3 else int(rng.integers(-1, num + 3))

    lanes = []
    for k in range(num):
        kind = rng.random()
        start = rng.integers(-4, 5, size=2).astype(np.float64)
        if kind < 0.1:  # zero length: no segments
            points = np.stack([start, start])
        elif kind < 0.2:  # a closed 12 m square, then 12 m straight: segment 0 is dropped
            points = start + np.array([[0, 0], [3, 0], [3, 3], [0, 3], [0, 0], [12, 0]], float)
        elif kind < 0.3:  # a closed loop alone: no segments either
            points = start + np.array([[0, 0], [3, 0], [3, 3], [0, 3], [0, 0]], float)
        else:
            steps = rng.integers(-3, 4, size=(int(rng.integers(1, 6)), 2)) * rng.choice([1, 5])
            points = start + np.concatenate([[[0, 0]], np.cumsum(steps, axis=0)])
        lanes.append(lane(
            int(ids[k]), points, left_neighbor=some_id(), right_neighbor=some_id(),
            successors=tuple(j for j in (some_id(), some_id()) if j is not None),
            predecessors=tuple(j for j in (some_id(),) if j is not None)))
    return tuple(lanes)


@pytest.mark.parametrize("seed", range(4))
def test_random_maps_match_reference(seed):
    rng = np.random.default_rng(seed)
    config = FeatureConfig.av1(neighbor_max_distance=8.0, neighbor_max_angle=2.0)
    for _ in range(100):
        lanes = random_map(rng)
        frame = SceneFrame(origin=rng.normal(size=2), theta=float(rng.choice([0.0, 0.7])))
        assert_matches_reference(lanes, lane_primitives(lanes, config, frame), config)


def test_shuffled_segment_order_matches_reference():
    """The rewrite does not rely on `lane_index` being sorted (lane_primitives' order)."""
    rng = np.random.default_rng(7)
    config = FeatureConfig.av1(neighbor_max_distance=8.0, neighbor_max_angle=2.0)
    for _ in range(50):
        lanes = random_map(rng)
        arrays = lane_primitives(lanes, config, IDENTITY)
        perm = rng.permutation(len(arrays["lanes/lane_index"]))
        assert_matches_reference(lanes, {k: v[perm] for k, v in arrays.items()}, config)


# --- adversarial hand-built maps ---------------------------------------------------------------


def test_distance_ties_take_the_first_nearest_node():
    # lane 1's nodes sit at x = 0.5 .. 9.5, its left neighbour's at x = 0 .. 10 (shifted by half a
    # node spacing): every node of lane 1 is equally far from two nodes of lane 2
    lanes = (lane(1, [[0, 0], [10, 0]], left_neighbor=2, right_neighbor=3),
             lane(2, [[-0.5, 2], [9.5, 2]], right_neighbor=1),
             lane(3, [[0.5, -2], [10.5, -2]], left_neighbor=1))
    config = FeatureConfig.av1()
    arrays = lane_primitives(lanes, config, IDENTITY)
    ctrs, _ = node_positions(arrays)
    d = np.linalg.norm(ctrs[:10][:, None] - ctrs[10:20][None], axis=-1)
    assert (np.sort(d, axis=1)[:, 0] == np.sort(d, axis=1)[:, 1]).sum() >= 5  # real ties
    got = assert_matches_reference(lanes, arrays, config)
    assert len(got["lane_graph/left"]) == 20 and len(got["lane_graph/right"]) == 20


def straight_arrays(anchors, lane_index, segment, n: int = 10) -> dict[str, np.ndarray]:
    """Hand-made primitives, exact in binary: one straight segment along +x (unit node spacing)
    at each of `anchors`, so node centres are ``anchor + (k - 4.5, 0)``."""
    local = np.stack([np.arange(n + 1) - n / 2, np.zeros(n + 1)], -1)
    return {
        "lanes/local": np.stack([local] * len(anchors)).astype(np.float32),
        "lanes/ctrs": np.asarray(anchors, np.float32),
        "lanes/vecs": np.array([[1.0, 0.0]] * len(anchors), np.float32),
        "lanes/lane_index": np.asarray(lane_index, np.int32),
        "lanes/segment": np.asarray(segment, np.int32),
    }


def test_exact_ties_in_hand_made_node_positions():
    # source nodes at half-integers, candidates at integers: each source node ties between two
    n = 10
    arrays = straight_arrays([[0.0, 0.0], [0.5, 1.0], [-0.5, -1.0]], [0, 1, 2], [0, 0, 0])
    lanes = (lane(1, [[0, 0], [1, 0]], left_neighbor=2, right_neighbor=3),
             lane(2, [[0, 0], [1, 0]], right_neighbor=1), lane(3, [[0, 0], [1, 0]]))
    ctrs, _ = node_positions(arrays)
    d = np.linalg.norm(ctrs[:n][:, None] - ctrs[n:2 * n][None], axis=-1)
    assert (np.sum(d == d.min(axis=1, keepdims=True), axis=1) == 2).sum() >= 9
    got = assert_matches_reference(lanes, arrays, FeatureConfig.av1())
    assert len(got["lane_graph/left"]) == n and len(got["lane_graph/right"]) == 2 * n


def test_nan_node_positions_give_no_edge():
    lanes = (lane(1, [[0, 0], [10, 0]], left_neighbor=2), lane(2, [[0, 2], [10, 2]]),
             lane(3, [[0, 4], [10, 4]], right_neighbor=2))
    config = FeatureConfig.av1()
    arrays = dict(lane_primitives(lanes, config, IDENTITY))
    arrays["lanes/local"] = arrays["lanes/local"].copy()
    arrays["lanes/local"][1, 3] = np.nan  # two node centres of lane 2 are NaN
    got = assert_matches_reference(lanes, arrays, config)
    assert len(got["lane_graph/left"]) == 0 and len(got["lane_graph/right"]) == 0


def test_neighbour_without_segments_or_not_in_the_map():
    lanes = (lane(1, [[0, 0], [10, 0]], left_neighbor=2, right_neighbor=99),
             lane(2, [[0, 2], [0, 2]], right_neighbor=1),  # zero length: no segments
             lane(3, [[0, -2], [10, -2]], left_neighbor=1, right_neighbor=None))
    config = FeatureConfig.av1()
    got = assert_matches_reference(lanes, lane_primitives(lanes, config, IDENTITY), config)
    assert len(got["lane_graph/left"]) == 10 and len(got["lane_graph/right"]) == 0


def test_duplicate_lane_ids_resolve_to_the_last_lane():
    lanes = (lane(1, [[0, 0], [10, 0]], left_neighbor=2, successors=(2,)),
             lane(2, [[0, 2], [10, 2]], predecessors=(1,)),
             lane(2, [[10, 0], [20, 0]], right_neighbor=1, successors=(1,)),
             lane(1, [[0, -2], [10, -2]], left_neighbor=2))
    config = FeatureConfig.av1(neighbor_max_distance=20.0)
    assert_matches_reference(lanes, lane_primitives(lanes, config, IDENTITY), config)


def test_own_successor_and_own_neighbour():
    lanes = (lane(1, [[0, 0], [30, 0]], successors=(1,), predecessors=(1,), left_neighbor=1),
             lane(2, [[30, 0], [40, 0]], predecessors=(1, 1), successors=(2, 7)))
    config = FeatureConfig.av1()
    got = assert_matches_reference(lanes, lane_primitives(lanes, config, IDENTITY), config)
    suc = {tuple(e) for e in got["lane_graph/suc"].tolist()}
    assert (29, 0) in suc and (39, 30) in suc and (29, 30) in suc
    assert len(got["lane_graph/left"]) == 30  # each node is its own nearest neighbour node


def test_lane_with_segment_zero_dropped():
    # 12 m closed square then 12 m straight: two 12 m parts, the first a closed loop (dropped);
    # the lane keeps only segment 1, so nothing links into it, but it links out
    loop = [[0, 0], [3, 0], [3, 3], [0, 3], [0, 0], [12, 0]]
    lanes = (lane(1, [[-10, 0], [0, 0]], successors=(2,)),
             lane(2, loop, successors=(3,), left_neighbor=3),
             lane(3, [[12, 0], [22, 0]], predecessors=(2,), right_neighbor=2))
    config = FeatureConfig.av1()
    arrays = lane_primitives(lanes, config, IDENTITY)
    assert arrays["lanes/lane_index"].tolist() == [0, 1, 2]
    assert arrays["lanes/segment"].tolist() == [0, 1, 0]
    got = assert_matches_reference(lanes, arrays, config)
    suc = {tuple(e) for e in got["lane_graph/suc"].tolist()}
    assert (9, 10) not in suc and (19, 20) in suc


def test_empty_maps():
    config = FeatureConfig.av1()
    for lanes in ((), (lane(1, [[0, 0], [0, 0]], left_neighbor=1, successors=(1,)),)):
        got = assert_matches_reference(lanes, lane_primitives(lanes, config, IDENTITY), config)
        assert all(got[key].shape == (0, 2) for key in KEYS)


def test_values_exactly_at_the_thresholds_are_rejected():
    lanes = (lane(1, [[0, 0], [1, 0]], left_neighbor=2), lane(2, [[0, 0], [1, 0]]))
    arrays = straight_arrays([[0.0, 0.0], [0.0, 2.0]], [0, 1], [0, 0])
    at = assert_matches_reference(lanes, arrays, FeatureConfig.av1(neighbor_max_distance=2.0))
    above = assert_matches_reference(
        lanes, arrays, FeatureConfig.av1(neighbor_max_distance=np.nextafter(2.0, 3.0)))
    assert len(at["lane_graph/left"]) == 0 and len(above["lane_graph/left"]) == 10
    # parallel unit headings: cosine exactly 1 == cos(0), so a zero angle keeps nothing
    parallel = assert_matches_reference(lanes, arrays, FeatureConfig.av1(neighbor_max_angle=0.0))
    assert len(parallel["lane_graph/left"]) == 0


def test_repeated_segment_numbers_in_hand_made_arrays():
    # not what lane_primitives makes, but defined by the reference: the last segment numbered 0
    # of a lane is its first, the last segment its last
    lanes = (lane(1, [[0, 0], [1, 0]], successors=(2,), left_neighbor=2),
             lane(2, [[0, 0], [1, 0]], successors=(1,), right_neighbor=1))
    arrays = straight_arrays([[0.0, 0.0], [10.0, 0.0], [0.0, 2.0], [10.0, 2.0], [20.0, 2.0]],
                             [0, 0, 1, 1, 1], [0, 0, 0, 1, 0])
    assert_matches_reference(lanes, arrays, FeatureConfig.av1())


def test_norm_of_two_components_is_the_plain_expression():
    """The rewrite measures ``sqrt(dx * dx + dy * dy)``: the same floats as `np.linalg.norm` over
    a last axis of size 2 (one addition of the two squares)."""
    diff = np.random.default_rng(0).normal(size=(100_000, 2)) * np.logspace(-8, 8, 100_000)[:, None]
    expected = np.linalg.norm(diff, axis=-1)
    assert np.array_equal(np.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]), expected)
