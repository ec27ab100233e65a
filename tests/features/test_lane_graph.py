"""Node-level lane graph on a hand-built map: chains, successor links, dilations, neighbours."""

from __future__ import annotations

import numpy as np

from trajbench.features.config import FeatureConfig
from trajbench.features.frames import SceneFrame
from trajbench.features.lane_graph import build_lane_graph, dilate
from trajbench.features.lanes import lane_primitives
from trajbench.scene import LaneSegment

IDENTITY = SceneFrame(origin=np.zeros(2), theta=0.0)


def graph(lanes, **overrides):
    cfg = FeatureConfig.av1(**overrides)
    arrays = lane_primitives(lanes, cfg, IDENTITY)
    g = build_lane_graph(lanes, arrays, cfg)
    g.update(dilate(g["lane_graph/suc"], len(arrays["lanes/lane_index"]) * 10,
                    cfg.lane_graph_scales))
    return arrays, g


def edge_set(edges):
    return {tuple(e) for e in edges.tolist()}


def test_chain_within_lane_and_across_successor():
    # lane 1: 20 m -> 2 segments (nodes 0..19); lane 2 succeeds it: 5 m -> 1 segment (20..29)
    lanes = (
        LaneSegment(id=1, centerline=np.array([[0.0, 0.0], [20.0, 0.0]]), successors=(2,)),
        LaneSegment(id=2, centerline=np.array([[20.0, 0.0], [25.0, 0.0]])),
    )
    arrays, g = graph(lanes)
    suc = edge_set(g["lane_graph/suc_0"])
    expected = {(k, k + 1) for k in range(29)}  # a single path through all 30 nodes
    assert suc == expected
    assert edge_set(g["lane_graph/pre_0"]) == {(v, u) for u, v in expected}
    assert edge_set(g["lane_graph/suc_1"]) == {(k, k + 2) for k in range(28)}
    assert edge_set(g["lane_graph/suc_3"]) == {(k, k + 8) for k in range(22)}


def test_predecessor_lists_also_link():
    lanes = (
        LaneSegment(id=1, centerline=np.array([[0.0, 0.0], [5.0, 0.0]])),
        LaneSegment(id=2, centerline=np.array([[5.0, 0.0], [9.0, 0.0]]), predecessors=(1,)),
        LaneSegment(id=3, centerline=np.array([[5.0, 0.0], [9.0, 3.0]]), predecessors=(1, 99)),
    )
    _, g = graph(lanes)
    suc = edge_set(g["lane_graph/suc_0"])
    assert (9, 10) in suc and (9, 20) in suc  # branch to both successors
    assert (19, 20) not in suc  # lanes 2 and 3 are siblings, not a chain


def test_left_right_neighbour_nodes():
    lanes = (
        LaneSegment(id=1, centerline=np.array([[0.0, 0.0], [10.0, 0.0]]), left_neighbor=2),
        LaneSegment(id=2, centerline=np.array([[0.0, 3.5], [10.0, 3.5]]), right_neighbor=1),
        # an oncoming lane on the right of lane 1: rejected by the heading test
        LaneSegment(id=3, centerline=np.array([[10.0, -3.5], [0.0, -3.5]]), left_neighbor=1),
    )
    _, g = graph(lanes)
    assert edge_set(g["lane_graph/left"]) == {(k, 10 + k) for k in range(10)}
    assert edge_set(g["lane_graph/right"]) == {(10 + k, k) for k in range(10)}
    _, far = graph(lanes, neighbor_max_distance=3.0)
    assert len(far["lane_graph/left"]) == 0
