"""Node-level lane graph for LaneGCN-style models: predecessor/successor/left/right adjacency.

Nodes are the ``nodes_per_segment`` node centres of every lane segment of `trajbench.features.
lanes` (node ``k`` of segment ``s`` has index ``s * nodes_per_segment + k``). Edges are int32
``[E, 2]`` rows ``(u, v)``: information flows from ``v`` to ``u``.

The cache stores the one-hop ``lane_graph/suc`` and ``left`` / ``right``; `dilate` (run by
`trajbench.features.builder.assemble`) derives:

* ``lane_graph/suc_{i}``: ``v`` is reached from ``u`` by exactly ``2**i`` successor hops
  (``i = 0 .. scales - 1``; LaneGCN's dilations). One hop is: the next node in the segment; the
  first node of the next segment of the same lane; the first node of the first segment of a
  successor lane (from the map's successor lists and, symmetrically, predecessor lists).
* ``lane_graph/pre_{i}``: the same with predecessor hops (the transpose of ``suc_{i}``).
* ``lane_graph/left`` / ``lane_graph/right``: ``v`` is the nearest node of ``u``'s left / right
  neighbour lane, kept when it is closer than ``neighbor_max_distance`` and its heading differs by
  less than ``neighbor_max_angle``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from trajbench.features.config import FeatureConfig
from trajbench.scene import LaneSegment


def node_positions(lane_arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Scene-frame node centres and unit headings ``[S * n, 2]`` from the lane primitives."""
    local = lane_arrays["lanes/local"].astype(np.float64)
    u = lane_arrays["lanes/vecs"].astype(np.float64)
    rot_t = np.stack([np.stack([u[:, 0], u[:, 1]], -1), np.stack([-u[:, 1], u[:, 0]], -1)], -2)
    samples = np.einsum("spj,sji->spi", local, rot_t) + lane_arrays["lanes/ctrs"][:, None]
    ctrs = (samples[:, :-1] + samples[:, 1:]) / 2.0
    vecs = samples[:, 1:] - samples[:, :-1]
    vecs /= np.maximum(np.linalg.norm(vecs, axis=-1, keepdims=True), 1e-12)
    return ctrs.reshape(-1, 2), vecs.reshape(-1, 2)


def _successor_edges(lanes: tuple[LaneSegment, ...], lane_index: np.ndarray,
                     segment: np.ndarray, n: int) -> np.ndarray:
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


def _neighbour_edges(lanes, lane_index, ctrs, vecs, n, side: str, config) -> np.ndarray:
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


def build_lane_graph(
    lanes: tuple[LaneSegment, ...], lane_arrays: dict[str, np.ndarray], config: FeatureConfig
) -> dict[str, np.ndarray]:
    """One-hop edges ``lane_graph/suc``, ``left``, ``right`` (what the cache stores).

    `lane_arrays` are `trajbench.features.lanes.lane_primitives`; `dilate` derives the
    ``suc_{i}`` / ``pre_{i}`` relations.
    """
    n = config.nodes_per_segment
    lane_index, segment = lane_arrays["lanes/lane_index"], lane_arrays["lanes/segment"]
    suc = _successor_edges(lanes, lane_index, segment, n)
    out = {"lane_graph/suc": suc[np.lexsort((suc[:, 1], suc[:, 0]))].astype(np.int32)}
    ctrs, vecs = node_positions(lane_arrays)
    for side in ("left", "right"):
        out[f"lane_graph/{side}"] = _neighbour_edges(
            lanes, lane_index, ctrs, vecs, n, side, config).astype(np.int32)
    return out


def dilate(suc: np.ndarray, num_nodes: int, scales: int) -> dict[str, np.ndarray]:
    """``lane_graph/suc_{i}`` and ``pre_{i}`` for ``i < scales`` from one-hop edges ``[E, 2]``.

    ``suc_{i}`` is the boolean ``2**i``-th power of the successor adjacency (repeated squaring
    with scipy.sparse); ``pre_{i}`` its transpose. Rows are sorted by (u, v).
    """
    adj = sp.csr_matrix((np.ones(len(suc), dtype=np.float32), (suc[:, 0], suc[:, 1])),
                        shape=(num_nodes, num_nodes))
    out: dict[str, np.ndarray] = {}
    power = adj
    for i in range(scales):
        if i:
            power = power @ power
            power.data[:] = 1.0
        coo = power.tocoo()
        edges = np.stack([coo.row, coo.col], -1).astype(np.int32)
        out[f"lane_graph/suc_{i}"] = edges[np.lexsort((edges[:, 1], edges[:, 0]))]
        out[f"lane_graph/pre_{i}"] = np.ascontiguousarray(
            edges[np.lexsort((edges[:, 0], edges[:, 1]))][:, ::-1])
    return out
