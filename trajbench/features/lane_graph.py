"""Node-level lane graph for LaneGCN-style models: predecessor/successor/left/right adjacency.

Nodes are the ``nodes_per_segment`` node centres of every lane segment of `trajbench.features.
lanes` (node ``k`` of segment ``s`` has index ``s * nodes_per_segment + k``). Edges are int32
``[E, 2]`` rows ``(u, v)``: information flows from ``v`` to ``u``.

The cache stores the one-hop ``lane_graph/suc`` and ``left`` / ``right``; `dilate` (run by
`trajbench.features.builder.assemble`) derives:

* ``lane_graph/suc_{i}``: ``v`` is reached from ``u`` by exactly ``2**i`` successor hops
  (``i = 0 .. scales - 1``; LaneGCN's dilations). One hop is: the next node in the segment; the
  first node of the next segment of the same lane; from the lane's last node, the first node of
  segment 0 of a successor lane (none if that segment was dropped; from the map's successor
  lists and, symmetrically, predecessor lists).
* ``lane_graph/pre_{i}``: the same with predecessor hops (the transpose of ``suc_{i}``).
* ``lane_graph/left`` / ``lane_graph/right``: ``v`` is the nearest node of ``u``'s left / right
  neighbour lane, kept when it is closer than ``neighbor_max_distance`` and its heading differs by
  less than ``neighbor_max_angle``.

Both are whole-scene array operations (all candidate node pairs at once, flattened, for the
neighbours; no Python loop over segments). They give bit-identical edges, in the same order, to
the per-lane code kept as the reference in ``tests/features/test_lane_graph_reference.py``.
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


def _ranges(first: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenated ``arange(first[i], first[i] + lengths[i])`` over ``i`` (int64 ``[sum]``)."""
    offsets = np.cumsum(lengths) - lengths
    return np.repeat(first - offsets, lengths) + np.arange(int(lengths.sum()))


def _lane_runs(
    lane_index: np.ndarray, num_lanes: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments grouped by parent lane: ``order [S]`` (segment indices by lane, then by index;
    the identity for the non-decreasing `lane_index` of `lane_primitives`) and ``start``,
    ``count [L']`` int64 (each lane's run in `order`; ``L' >= num_lanes``; 0: no segments)."""
    order = np.argsort(lane_index, kind="stable")
    count = np.bincount(lane_index, minlength=num_lanes).astype(np.int64)
    return order, np.cumsum(count) - count, count


def _successor_edges(lanes: tuple[LaneSegment, ...], lane_index: np.ndarray,
                     segment: np.ndarray, n: int) -> np.ndarray:
    """Unsorted one-hop successor edges ``[E, 2]`` int64 (`build_lane_graph` sorts them).

    In order: within segments; last node -> first node of the next segment of the same lane;
    last node of the last segment of lane ``a`` -> first node of segment 0 of lane ``b`` for the
    distinct map links ``(a, b)`` (successor and predecessor lists; lanes by position in `lanes`,
    the last one of a repeated id) in sorted order.
    """
    s = len(lane_index)
    base = np.arange(s) * n
    within = np.stack([(base[:, None] + np.arange(n - 1)).ravel(),
                       (base[:, None] + np.arange(1, n)).ravel()], -1)
    same_lane = lane_index[1:] == lane_index[:-1]
    chain = np.stack([base[:-1][same_lane] + n - 1, base[1:][same_lane]], -1)
    order, start, count = _lane_runs(lane_index, len(lanes))
    num = len(count)
    # per lane (-1: none): its last segment, and its last segment numbered 0
    last_seg = np.full(num, -1, dtype=np.int64)
    has = count > 0
    last_seg[has] = order[(start + count - 1)[has]]
    zero = np.flatnonzero(segment == 0)[::-1]
    zero_lanes, at = np.unique(lane_index[zero], return_index=True)
    first_seg = np.full(num, -1, dtype=np.int64)
    first_seg[zero_lanes] = zero[at]
    pos = {lane.id: i for i, lane in enumerate(lanes)}
    links = [i * num + pos[j] for i, lane in enumerate(lanes) for j in lane.successors
             if j in pos]
    links += [pos[j] * num + i for i, lane in enumerate(lanes) for j in lane.predecessors
              if j in pos]
    pairs = np.unique(np.array(links, dtype=np.int64))  # sorted (a, b) as a * num + b
    a, b = pairs // num, pairs % num
    ok = (last_seg[a] >= 0) & (first_seg[b] >= 0)
    across = np.stack([last_seg[a[ok]] * n + n - 1, first_seg[b[ok]] * n], -1)
    return np.concatenate([within, chain.reshape(-1, 2), across])


def _neighbour_edges(lanes: tuple[LaneSegment, ...], lane_index: np.ndarray, ctrs: np.ndarray,
                     vecs: np.ndarray, n: int, side: str, config: FeatureConfig) -> np.ndarray:
    """``lane_graph/{side}`` edges ``[E, 2]`` int64, by source lane, then source node.

    Every node ``u`` of a lane whose `side` neighbour lane has nodes is paired with that lane's
    nearest node ``v`` (node centres `ctrs` ``[N, 2]``; the first on ties); the edge is kept
    when the distance is below ``neighbor_max_distance`` and the headings (`vecs` ``[N, 2]``)
    have cosine above ``cos(neighbor_max_angle)``. All (node, candidate) pairs of the scene are
    measured at once, flattened.
    """
    pos = {lane.id: i for i, lane in enumerate(lanes)}
    ids = [getattr(lane, f"{side}_neighbor") for lane in lanes]
    nb = np.array([-1 if j is None else pos.get(j, -1) for j in ids], dtype=np.int64)
    order, start, count = _lane_runs(lane_index, len(lanes))
    nodes = (order[:, None] * n + np.arange(n)).ravel()  # node ids grouped by lane
    start, count = start * n, count * n  # each lane's run in `nodes`
    src_lane = np.flatnonzero(count[:len(lanes)] > 0)
    src_lane = src_lane[nb[src_lane] >= 0]
    src_lane = src_lane[count[nb[src_lane]] > 0]
    if not len(src_lane):
        return np.zeros((0, 2), dtype=np.int64)
    dst_lane = nb[src_lane]
    # one row per source node (its place in `nodes`), one pair per (row, candidate node)
    src = _ranges(start[src_lane], count[src_lane])
    width = np.repeat(count[dst_lane], count[src_lane])  # candidates per row (>= 1)
    cand = _ranges(np.repeat(start[dst_lane], count[src_lane]), width)
    x, y = ctrs[nodes, 0], ctrs[nodes, 1]
    dx = np.repeat(x[src], width) - x[cand]
    dy = np.repeat(y[src], width) - y[cand]
    d = np.sqrt(dx * dx + dy * dy)  # == np.linalg.norm(.., axis=-1) of the [.., 2] differences
    first = np.cumsum(width) - width
    best = np.minimum.reduceat(d, first)
    # the first candidate at the row minimum (a NaN row finds none, and fails the distance test)
    hit = np.where(d == np.repeat(best, width), np.arange(len(d)), len(d))
    close = np.flatnonzero(best < config.neighbor_max_distance)
    u, v = nodes[src[close]], nodes[cand[np.minimum.reduceat(hit, first)[close]]]
    cos = vecs[u, 0] * vecs[v, 0] + vecs[u, 1] * vecs[v, 1]
    keep = cos > np.cos(config.neighbor_max_angle)
    return np.stack([u[keep], v[keep]], -1)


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
