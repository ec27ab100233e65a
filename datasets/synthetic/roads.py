"""Procedural road networks: two-way roads (straight or curved) and 3- or 4-arm intersections.

A network is built in a local frame around the origin and then moved into the city frame with
`RoadNetwork.transformed`. Traffic keeps to the right. Every road is cut into *pieces* along its
reference line (the centre line between the two directions); each piece of each lane is one lane
segment, so parallel lanes of a piece are neighbours and consecutive pieces are
predecessor/successor. Intersections join the inner ends of their arms with connector segments
(``is_intersection``, turn direction LEFT / RIGHT / NONE). Lane ids that a lane refers to always
exist in the same network; lanes simply have no successor (predecessor) where a road leaves
(enters) the map at its outer end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajbench.datasets.synthetic import polylines as pl
from trajbench.datasets.synthetic.draws import Choice
from trajbench.datasets.synthetic.network import Corridor, Crossing, IdSource, Lane, RoadNetwork

BIKE_WIDTH = 1.6
CENTRE_MARKS = ("DOUBLE_SOLID_YELLOW", "DASHED_YELLOW", "SOLID_YELLOW", "DOUBLE_DASH_YELLOW")
CENTRE_MARK_P = (0.75, 0.1, 0.1, 0.05)
SAMPLE_SPACING = 2.0  # metres between centerline / boundary points
KINDS = ("crossroads", "tjunction", "straight", "curved")
KIND_P = (0.45, 0.25, 0.15, 0.15)
# the weighted draws (`draws.Choice`: the same draws as rng.choice(items, p=p), faster)
_KIND = Choice(KINDS, KIND_P)
_CENTRE_MARK = Choice(CENTRE_MARKS, CENTRE_MARK_P)
_ROAD_LANES = Choice([1, 2, 3], [0.35, 0.45, 0.2])
_MAIN_LANES = Choice([1, 2, 3], [0.4, 0.4, 0.2])
_SIDE_LANES = Choice([1, 2], [0.6, 0.4])
_CONTROL = Choice(["light", "stop", "none"], [0.6, 0.25, 0.15])
_ARM_BEND = Choice([-1, 0, 1], [0.2, 0.6, 0.2])


@dataclass
class _Road:
    """Lane ids of one road: ``fwd[piece][i]`` / ``bwd[piece][i]`` with pieces along the
    reference line (bwd lanes travel against it); ``bike_*[piece]`` or None."""

    fwd: list[list[int]]
    bwd: list[list[int]]
    bike_fwd: list[int] | None
    bike_bwd: list[int] | None
    corridor: Corridor


def build_network(
    rng: np.random.Generator, ids: IdSource, bikes: bool = True, reach: float = 150.0
) -> RoadNetwork:
    """Draw a random network in a local frame around the origin.

    Every drivable point lies within about `reach` metres (+ 3 %) of the origin; `bikes` allows
    bike lanes (AV2 only: AV1 maps have vehicle lanes only).
    """
    kind = _KIND(rng)
    width = float(rng.uniform(3.2, 3.8))
    bike = bikes and rng.random() < 0.25
    net = RoadNetwork(kind, {}, [], [], [], [], np.zeros(2))
    if kind in ("straight", "curved"):
        _two_way_road(net, rng, ids, width, bike, kind == "curved", reach)
    else:
        _intersection(net, rng, ids, width, bike, 4 if kind == "crossroads" else 3, reach)
    return net


def _two_way_road(
    net: RoadNetwork,
    rng: np.random.Generator,
    ids: IdSource,
    w: float,
    bike: bool,
    curved: bool,
    reach: float,
) -> None:
    length = float(rng.uniform(1.5, 1.95) * reach)
    if curved:
        split = float(rng.uniform(0.3, 0.7)) * length
        k1 = float(rng.choice([-1, 1]) * rng.uniform(1 / 400, 1 / 110))
        k2 = float(rng.choice([-1, 0, 1]) * rng.uniform(1 / 400, 1 / 140))
        ref = pl.curve(np.zeros(2), 0.0, [(split, k1), (length - split, k2)])
    else:
        ref = pl.curve(np.zeros(2), 0.0, [(length, 0.0)])
    ref = ref - 0.5 * (ref.min(axis=0) + ref.max(axis=0))
    n_fwd = _ROAD_LANES(rng)
    n_bwd = n_fwd if rng.random() < 0.8 else int(rng.integers(1, 4))
    breaks = _breaks(rng, length, 25.0, 60.0)
    crossing = None
    if rng.random() < 0.3:
        crossing = float(rng.uniform(0.3, 0.7) * length)
    road = _road(net, rng, ids, ref, n_fwd, n_bwd, w, breaks, bike, parking=rng.random() < 0.5)
    road.corridor.crossing_s = crossing
    if crossing is not None:
        _add_crossing(net, ids, road.corridor, crossing - 2.0, crossing + 2.0)


def _intersection(
    net: RoadNetwork,
    rng: np.random.Generator,
    ids: IdSource,
    w: float,
    bike: bool,
    n_arms: int,
    reach: float,
) -> None:
    angles = np.deg2rad(np.array([0.0, 90.0, 180.0, 270.0]) + rng.normal(0, 6.0, 4))
    pattern = np.arange(4)  # arms 0/2 form the main road, 1/3 the side road
    if n_arms == 3:
        drop = int(rng.integers(4))
        angles, pattern = np.delete(angles, drop), np.delete(pattern, drop)
    main_lanes = _MAIN_LANES(rng)
    side_lanes = _SIDE_LANES(rng) if rng.random() < 0.6 else main_lanes
    bike_w = BIKE_WIDTH if bike else 0.0
    lanes_per_arm = []
    for a in range(len(angles)):
        n = main_lanes if pattern[a] % 2 == 0 else side_lanes
        lanes_per_arm.append((n, n if rng.random() < 0.85 else max(1, n - 1)))  # (n_in, n_out)
    half = max(max(ni, no) * w + bike_w + 0.5 for ni, no in lanes_per_arm)
    r0 = 1.4 * half + 3.0
    control = _CONTROL(rng)
    groups = pattern % 2
    roads: list[_Road] = []
    for a, theta in enumerate(angles):
        n_in, n_out = lanes_per_arm[a]
        length = float(rng.uniform(0.65, 0.98) * reach - r0)
        straight = float(rng.uniform(25, 45))
        kappa = float(_ARM_BEND(rng) * rng.uniform(1 / 600, 1 / 250))
        start = r0 * np.array([np.cos(theta), np.sin(theta)])
        ref = pl.curve(start, float(theta), [(straight, 0.0), (length - straight, kappa)])
        first = float(rng.uniform(22, 35))
        breaks = np.concatenate([[0.0], first + _breaks(rng, length - first, 25.0, 55.0)])
        road = _road(net, rng, ids, ref, n_out, n_in, w, breaks, bike, rng.random() < 0.4, True)
        far = 1.0
        if rng.random() < (0.85 if control == "light" else 0.5):
            cw = float(rng.uniform(3.0, 4.5))
            road.corridor.crossing_s = 1.0 + 0.5 * cw
            _add_crossing(net, ids, road.corridor, 1.0, 1.0 + cw)
            far = 1.0 + cw
        # stop lines on the inbound lanes of the piece touching the junction (bwd lanes, piece 0)
        for lane_id in road.bwd[0] + (road.bike_bwd[:1] if road.bike_bwd else []):
            lane = net.lanes[lane_id]
            lane.stop_s = float(pl.arclength(lane.centerline)[-1] - far - 1.0)
            lane.control, lane.phase = control, int(groups[a])
            lane.has_traffic_control = control != "none"
        for lane_id in road.bwd[0] + road.fwd[0]:  # no lane changes next to the junction
            lane = net.lanes[lane_id]
            lane.change_left = lane.change_right = None
            lane.left_mark = "SOLID_WHITE" if lane.left_mark == "DASHED_WHITE" else lane.left_mark
            lane.right_mark = (
                "SOLID_WHITE" if lane.right_mark == "DASHED_WHITE" else lane.right_mark
            )
        roads.append(road)
    _connect(net, rng, ids, roads, angles, control)
    mouths = []
    for road in roads:
        ref, cor = road.corridor.ref, road.corridor
        n = pl.offset(ref[:2], 1.0)[0] - ref[0]
        mouths += [ref[0] - n * (cor.right_edge + 0.5), ref[0] + n * (cor.left_edge + 0.5)]
    pts = np.array(mouths)
    order = np.argsort(np.arctan2(pts[:, 1], pts[:, 0]))
    net.drivable.append(pts[order])


def _breaks(rng: np.random.Generator, length: float, lo: float, hi: float) -> np.ndarray:
    """Piece boundaries ``[K+1]`` from 0 to `length` with piece lengths in about [lo, hi]."""
    cuts = [0.0]
    while length - cuts[-1] > hi:
        cuts.append(cuts[-1] + float(rng.uniform(lo, hi)))
    if length - cuts[-1] < lo and len(cuts) > 1:
        cuts.pop()
    return np.array([*cuts, length])


def _road(
    net: RoadNetwork,
    rng: np.random.Generator,
    ids: IdSource,
    ref: np.ndarray,
    n_fwd: int,
    n_bwd: int,
    w: float,
    breaks: np.ndarray,
    bike: bool,
    parking: bool,
    mouth: bool = False,
) -> _Road:
    """Add the lanes, drivable polygon, corridor and parking lines of one two-way road
    (`mouth`: the reference line starts at a junction rather than at the map edge)."""
    cum = pl.arclength(ref)
    ref_heading = pl.unwrap(pl.headings(ref))
    centre_mark = _CENTRE_MARK(rng)
    bike_w = BIKE_WIDTH if bike else 0.0
    shoulder = 2.4 if parking else 0.6
    fwd: list[list[int]] = []
    bwd: list[list[int]] = []
    bike_fwd: list[int] = []  # one bike lane per piece and side, when the road has them
    bike_bwd: list[int] = []
    for a, b in zip(breaks[:-1], breaks[1:], strict=True):
        n_pts = max(2, int(np.ceil((b - a) / SAMPLE_SPACING)) + 1)
        s_sub = pl.linspace(a, b, n_pts)
        h = np.interp(s_sub, cum, ref_heading)
        # points and left normals of the reference, shared by the pieces on both sides of a cut
        sub = (pl.at_distance(ref, cum, s_sub), np.stack([-np.sin(h), np.cos(h)], axis=-1))
        f_ids = [_lane(net, ids, sub, -i * w, -(i + 1) * w) for i in range(n_fwd)]
        b_ids = [_lane(net, ids, sub, i * w, (i + 1) * w) for i in range(n_bwd)]
        bf = _lane(net, ids, sub, -n_fwd * w, -n_fwd * w - bike_w, "BIKE") if bike else None
        bb = _lane(net, ids, sub, n_bwd * w, n_bwd * w + bike_w, "BIKE") if bike else None
        for same, other, bk in ((f_ids, b_ids, bf), (b_ids, f_ids, bb)):
            for i, lid in enumerate(same):
                lane = net.lanes[lid]
                lane.left_neighbor = same[i - 1] if i > 0 else (other[0] if other else None)
                lane.right_neighbor = same[i + 1] if i + 1 < len(same) else bk
                lane.change_left = same[i - 1] if i > 0 else None
                lane.change_right = same[i + 1] if i + 1 < len(same) else None
                lane.left_mark = "DASHED_WHITE" if i > 0 else centre_mark
                lane.right_mark = "DASHED_WHITE" if i + 1 < len(same) else "SOLID_WHITE"
            if bk is not None:
                net.lanes[bk].left_neighbor = same[-1]
                net.lanes[bk].left_mark, net.lanes[bk].right_mark = "SOLID_WHITE", "NONE"
        fwd.append(f_ids)
        bwd.append(b_ids)
        if bf is not None and bb is not None:
            bike_fwd.append(bf)
            bike_bwd.append(bb)
    # chain consecutive pieces: fwd along the reference, bwd against it
    for k in range(len(fwd) - 1):
        columns = [(fwd[k], fwd[k + 1]), (bwd[k + 1], bwd[k])]
        if bike:
            columns += [([bike_fwd[k]], [bike_fwd[k + 1]]), ([bike_bwd[k + 1]], [bike_bwd[k]])]
        for col_a, col_b in columns:
            for x, y in zip(col_a, col_b, strict=True):
                _link(net, x, y)
    right_edge = n_fwd * w + bike_w + shoulder
    left_edge = n_bwd * w + bike_w + shoulder
    # the drivable area runs 2 m past the map-edge ends, so that lane ends lie inside it
    s_a, s_b = (0.0 if mouth else -2.0), cum[-1] + 2.0
    coarse = pl.at_distance(ref, cum, pl.linspace(s_a, s_b, int(np.ceil((s_b - s_a) / 5.0)) + 1))
    net.drivable.append(
        np.concatenate([pl.offset(coarse, -right_edge), pl.offset(coarse, left_edge)[::-1]])
    )
    corridor = Corridor(ref, left_edge - shoulder, right_edge - shoulder, shoulder)
    net.corridors.append(corridor)
    if parking:
        park = cum > 20.0
        off = bike_w + 1.15
        net.parking.append(pl.offset(ref[park], -(n_fwd * w + off)))
        net.parking.append(pl.offset(ref[park], n_bwd * w + off)[::-1])
    return _Road(fwd, bwd, bike_fwd if bike else None, bike_bwd if bike else None, corridor)


def _lane(
    net: RoadNetwork,
    ids: IdSource,
    sub: tuple[np.ndarray, np.ndarray],
    d_in: float,
    d_out: float,
    kind: str = "VEHICLE",
) -> int:
    """Lane between offsets `d_in` (inner) and `d_out` (outer) of the reference piece
    ``sub = (points [P, 2], left normals [P, 2])``; negative offsets are right of the reference
    (travelling along it), positive ones left (travelling against it)."""
    pts, normal = sub
    inner, outer = pts + d_in * normal, pts + d_out * normal
    centre = 0.5 * (inner + outer)
    if d_out < 0:  # along the reference: inner line is the lane's left boundary
        left, right = inner, outer
    else:  # against it: reverse; the inner line is again on the left
        left, right, centre = inner[::-1], outer[::-1], centre[::-1]
    lane_id = ids()
    net.lanes[lane_id] = Lane(lane_id, centre, left, right, lane_type=kind)
    return lane_id


def _link(net: RoadNetwork, a: int, b: int) -> None:
    if b not in net.lanes[a].successors:
        net.lanes[a].successors.append(b)
        net.lanes[b].predecessors.append(a)


def _add_crossing(net: RoadNetwork, ids: IdSource, cor: Corridor, s1: float, s2: float) -> None:
    cum = pl.arclength(cor.ref)
    pts = pl.at_distance(cor.ref, cum, np.array([s1, s1 + 0.5, s2, s2 + 0.5]))
    edges = []
    for p, q in ((pts[0], pts[1]), (pts[2], pts[3])):
        t = (q - p) / np.hypot(*(q - p))
        n = np.array([-t[1], t[0]])
        edges.append(np.stack([p + n * cor.left_edge, p - n * cor.right_edge]))
    net.crossings.append(Crossing(ids(), edges[0], edges[1]))


def _connect(
    net: RoadNetwork,
    rng: np.random.Generator,
    ids: IdSource,
    roads: list[_Road],
    angles: np.ndarray,
    control: str,
) -> None:
    """Connector lanes from every inbound lane to the allowed outbound lanes of other arms."""
    for a, ra in enumerate(roads):
        inbound = ra.bwd[0]  # travel order: inner lane first
        n_in = len(inbound)
        moves: dict[str, int] = {}
        for b in range(len(roads)):
            if b == a:
                continue
            turn = np.angle(np.exp(1j * (angles[b] - (angles[a] + np.pi))))
            kind = "NONE" if abs(turn) < np.deg2rad(35) else ("LEFT" if turn > 0 else "RIGHT")
            moves[kind] = b
        left_only = n_in >= 2 and "NONE" in moves and "LEFT" in moves and rng.random() < 0.5
        for i, lane_id in enumerate(inbound):
            allowed = []
            if "NONE" in moves and not (left_only and i == 0):
                allowed.append("NONE")
            if "LEFT" in moves and (i == 0 or ("NONE" not in moves and i < n_in / 2)):
                allowed.append("LEFT")
            if "RIGHT" in moves and (i == n_in - 1 or ("NONE" not in moves and i >= n_in / 2)):
                allowed.append("RIGHT")
            if not allowed:  # never leave an inbound lane without a way through
                allowed.append(next(iter(moves)))
            for kind in allowed:
                out = roads[moves[kind]].fwd[0]
                if kind in ("NONE", "LEFT"):  # keep the lane index from the inside
                    j = min(i, len(out) - 1)
                else:  # right turns keep the lane index from the outside
                    j = max(0, len(out) - n_in + i)
                _connector(net, ids, lane_id, out[j], kind, control, "VEHICLE")
        if ra.bike_bwd is not None:
            for kind in ("NONE", "RIGHT"):
                if kind not in moves:
                    continue
                target = roads[moves[kind]].bike_fwd
                if target is not None:
                    _connector(net, ids, ra.bike_bwd[0], target[0], kind, control, "BIKE")


def _connector(
    net: RoadNetwork, ids: IdSource, a: int, b: int, turn: str, control: str, kind: str
) -> None:
    la, lb = net.lanes[a], net.lanes[b]
    p0, p1 = la.centerline[-1], lb.centerline[0]
    d0 = pl.tangents(la.centerline[-2:])[-1]
    d1 = pl.tangents(lb.centerline[:2])[0]
    centre = pl.bezier(p0, d0, p1, d1, spacing=1.0)
    half = 0.5 * float(np.hypot(*(la.left_boundary[-1] - la.right_boundary[-1])))
    lane_id = ids()
    net.lanes[lane_id] = Lane(
        lane_id,
        centre,
        pl.offset(centre, half),
        pl.offset(centre, -half),
        lane_type=kind,
        is_intersection=True,
        turn_direction=turn,
        has_traffic_control=control != "none",
    )
    _link(net, a, lane_id)
    _link(net, lane_id, b)
