"""Who is in a scene: road users on paths, pedestrians, parked vehicles and static objects.

`populate` draws every candidate object of one scene and moves it over the simulation times,
returning clean (noise-free) city-frame trajectories over the scenario window. Filtering
(collisions, visibility from the ego vehicle) and track categories are decided later, in
`scenes`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajbench.datasets.synthetic import motion
from trajbench.datasets.synthetic import polylines as pl
from trajbench.datasets.synthetic.draws import Choice
from trajbench.datasets.synthetic.network import Corridor, RoadNetwork
from trajbench.datasets.synthetic.routes import Path, build_path, vehicle_start_lanes

# object type -> (length, width, desired speed range m/s, a_max range, lateral accel range)
ROAD_USERS = {
    "vehicle": (4.6, 1.9, (7.0, 16.0), (1.0, 2.5), (1.8, 3.2)),
    "bus": (12.0, 2.5, (6.0, 11.0), (0.7, 1.3), (1.2, 2.0)),
    "motorcyclist": (2.2, 0.8, (9.0, 18.0), (1.8, 3.5), (2.5, 3.5)),
    "cyclist": (1.8, 0.7, (3.0, 7.0), (0.6, 1.5), (1.5, 2.5)),
}
STATIC_TYPES = ("static", "background", "construction", "riderless_bicycle")
STATIC_P = (0.5, 0.25, 0.15, 0.1)
STATIC_KIND = Choice(STATIC_TYPES, STATIC_P)
CYCLISTS = Choice([0, 1, 2, 3], [0.3, 0.35, 0.2, 0.15])
VEHICLE_KIND = Choice(["vehicle", "bus", "motorcyclist"], [0.92, 0.04, 0.04])
PED_MODE = Choice(["cross", "walk", "stand"], [0.45, 0.35, 0.2])


@dataclass
class Candidates:
    """Clean trajectories of ``M`` candidate objects over the ``T`` window steps (city frame).

    ``positions [M, T, 2]``; ``tangent [M, T]`` heading to use when (nearly) stationary;
    ``present [M, T]`` inside the map; ``kinds [M]`` "road" / "ped" / "parked" / "static";
    ``types [M]`` AV2 object types; ``length``/``width [M]`` (m) for collision checks;
    ``s [M, T]`` path arc length (NaN for non-road objects) with ``junction_s``, ``options``
    ``[M]`` from the agent's `Path` (inf / 1 when not applicable).
    """

    positions: np.ndarray
    tangent: np.ndarray
    present: np.ndarray
    kinds: list[str]
    types: list[str]
    length: np.ndarray
    width: np.ndarray
    s: np.ndarray
    junction_s: np.ndarray
    options: np.ndarray


def populate(
    rng: np.random.Generator, net: RoadNetwork, times: np.ndarray, warmup: int, bikes: bool
) -> Candidates:
    """Draw and move every candidate of a scene; ``times [S]`` (s) include `warmup` leading
    steps that are simulated but not returned."""
    return motion.run(populate_steps(rng, net, times, warmup, bikes))


def populate_steps(
    rng: np.random.Generator, net: RoadNetwork, times: np.ndarray, warmup: int, bikes: bool
) -> motion.Steps[Candidates]:
    """`populate` as `motion.Steps`: yields the road users' simulation, returns the
    candidates (so that `motion.run_many` can simulate several scenes together)."""
    window = times[warmup:]
    road = yield from _road_users(rng, net, times, warmup, bikes)
    drawn = [
        road,
        _pedestrians(rng, net, window),
        _parked(rng, net, len(window)),
        _static(rng, net, len(window)),
    ]
    parts = [p for p in drawn if p is not None]
    return Candidates(
        positions=np.concatenate([p.positions for p in parts]),
        tangent=np.concatenate([p.tangent for p in parts]),
        present=np.concatenate([p.present for p in parts]),
        kinds=[k for p in parts for k in p.kinds],
        types=[k for p in parts for k in p.types],
        length=np.concatenate([p.length for p in parts]),
        width=np.concatenate([p.width for p in parts]),
        s=np.concatenate([p.s for p in parts]),
        junction_s=np.concatenate([p.junction_s for p in parts]),
        options=np.concatenate([p.options for p in parts]),
    )


def _pack(
    kind: str, types: list[str], pos: list, tan: list, present: list, dims: list
) -> Candidates | None:
    """Stack per-object ``[T, ...]`` lists of non-road objects into `Candidates` (None if empty)."""
    if not types:
        return None
    m, t = len(types), len(pos[0])
    return Candidates(
        positions=np.stack(pos),
        tangent=np.stack(tan),
        present=np.stack(present),
        kinds=[kind] * m,
        types=types,
        length=np.array([d[0] for d in dims]),
        width=np.array([d[1] for d in dims]),
        s=np.full((m, t), np.nan),
        junction_s=np.full(m, np.inf),
        options=np.ones(m, dtype=np.int64),
    )


def _road_users(
    rng: np.random.Generator, net: RoadNetwork, times: np.ndarray, warmup: int, bikes: bool
) -> motion.Steps[Candidates]:
    """Vehicles and cyclists on paths, placed apart from each other and moved with IDM (the
    simulation is yielded; no random draws follow it)."""
    veh_lanes = vehicle_start_lanes(net)
    bike_lanes = vehicle_start_lanes(net, "BIKE") if bikes else []
    outer = [k for k in veh_lanes if net.lanes[k].right_neighbor is None]
    lane_len = {k: float(net.lane_cum(k)[-1]) for k in net.lanes}
    total = sum(lane_len[k] for k in veh_lanes)
    n_target = int(np.clip(rng.poisson(total / 30.0), 10, 42))
    # without bike lanes, cyclists hold up the traffic behind them in a vehicle lane: keep them rare
    n_cyc = CYCLISTS(rng) if bike_lanes else int(rng.random() < 0.2)
    weights = np.array([lane_len[k] for k in veh_lanes])
    weights /= weights.sum()
    lane_choice = Choice(veh_lanes, weights)
    paths: list[Path] = []
    types: list[str] = []
    s0: list[float] = []
    placed: list[np.ndarray] = []
    for _ in range(3 * (n_target + n_cyc)):
        if len(paths) >= n_target + n_cyc:
            break
        if len(paths) < n_cyc:
            kind = "cyclist"
            pool = bike_lanes or outer
            lane = int(pool[int(rng.integers(len(pool)))])
        else:
            kind = VEHICLE_KIND(rng)
            lane = int(lane_choice(rng))
        entry = not net.lanes[lane].predecessors and rng.random() < 0.35
        start = -float(rng.uniform(5.0, 140.0)) if entry else float(rng.uniform(0, lane_len[lane]))
        line = net.lanes[lane].centerline
        p0, p1 = pl.at_distance(line, net.lane_cum(lane), np.array([start, start + 1.0]))
        if placed:  # keep clear of others in the same lane (longitudinal / lateral offsets)
            d = np.array(placed) - p0
            fwd = (p1 - p0) / np.hypot(*(p1 - p0))
            lon, lat = d @ fwd, d @ np.array([-fwd[1], fwd[0]])
            if np.any((np.abs(lon) < ROAD_USERS[kind][0] + 4.0) & (np.abs(lat) < 2.0)):
                continue
        lc_p = 0.2 if kind in ("vehicle", "motorcyclist") else 0.0
        path = build_path(net, lane, rng, lane_change_p=lc_p)
        paths.append(path)
        types.append(kind)
        s0.append(start)
        placed.append(p0)
    n, steps = len(paths), len(times)
    lo_v = np.array([ROAD_USERS[k][2][0] for k in types])
    hi_v = np.array([ROAD_USERS[k][2][1] for k in types])
    road_factor = 1.15 if net.kind in ("straight", "curved") else 1.0
    v_des = rng.uniform(lo_v, hi_v) * road_factor
    v_des_t = np.repeat(v_des[:, None], steps, axis=1)
    change = rng.random(n) < 0.2
    t_change = rng.integers(0, steps, n)
    factor = rng.uniform(0.6, 1.35, n)
    late = np.arange(steps)[None, :] >= t_change[:, None]
    v_des_t = np.where(change[:, None] & late, v_des_t * factor[:, None], v_des_t)
    a_rng = np.array([ROAD_USERS[k][3] for k in types]).reshape(n, 2)
    lat = np.array([ROAD_USERS[k][4] for k in types]).reshape(n, 2)
    # traffic lights: group g0 green until t_switch, then all red 2 s, then group 1 - g0 green
    g0 = int(rng.integers(2))
    t_switch = float(rng.integers(-20, steps + 60))
    phase = np.array([p.phase for p in paths], dtype=np.int64)
    big = 1e9
    red_from = np.where(phase == g0, t_switch, -big)
    red_until = np.where(phase == g0, big, t_switch + 20.0)
    drv = motion.Drivers(
        v_des=v_des_t,
        a_max=rng.uniform(a_rng[:, 0], a_rng[:, 1]),
        b_comf=rng.uniform(1.5, 3.0, n),
        headway=rng.uniform(0.9, 1.8, n),
        gap_min=rng.uniform(1.5, 3.0, n),
        length=np.array([ROAD_USERS[k][0] for k in types]),
        s0=np.array(s0),
        v0=v_des
        * np.where(rng.random(n) < 0.8, rng.uniform(0.9, 1.0, n), rng.uniform(0.3, 0.9, n)),
        red_from=red_from,
        red_until=red_until,
        stop_wait=rng.uniform(8, 30, n),
        a_noise=motion.smooth_noise(rng, (n, steps), 0.08, 15),
        a_lat=rng.uniform(lat[:, 0], lat[:, 1]),
    )
    s = (yield (paths, drv, times))[:, warmup:]
    pos = np.stack([pl.at_distance(p.points, p.cum, s[i]) for i, p in enumerate(paths)])
    tan = np.stack([np.interp(s[i], p.cum, p.heading) for i, p in enumerate(paths)])
    length = np.array([p.length for p in paths])
    present = (s >= 0.0) & (s <= length[:, None] - 0.5)
    return Candidates(
        positions=pos,
        tangent=tan,
        present=present,
        kinds=["road"] * n,
        types=types,
        length=drv.length,
        width=np.array([ROAD_USERS[k][1] for k in types]),
        s=s,
        junction_s=np.array([p.junction_s for p in paths]),
        options=np.array([p.options for p in paths], dtype=np.int64),
    )


def _sidewalk(cor: Corridor, side: int, rng: np.random.Generator) -> np.ndarray:
    """Sidewalk polyline ``[P, 2]`` along the corridor reference, `side` +1 left / -1 right."""
    edge = cor.left_edge if side > 0 else cor.right_edge
    points, _, normals = cor.sampled()
    return points + float(side * (edge + cor.shoulder + rng.uniform(1.0, 3.0))) * normals


def _pedestrians(
    rng: np.random.Generator, net: RoadNetwork, window: np.ndarray
) -> Candidates | None:
    """0-14 pedestrians: crossing at a crossing (maybe waiting at the kerb), walking along a
    sidewalk, or standing."""
    n_ped = int(rng.integers(0, 15))
    types, pos, tan, present, dims = [], [], [], [], []
    t = len(window)
    # (corridor, arc length of its crossing) of the corridors that have one
    with_crossing = [(c, c.crossing_s) for c in net.corridors if c.crossing_s is not None]
    for _ in range(n_ped):
        mode = PED_MODE(rng)
        if mode == "cross" and with_crossing:
            cor, crossing_s = with_crossing[int(rng.integers(len(with_crossing)))]
            side = int(rng.choice([-1, 1]))
            a, b = _sidewalk(cor, side, rng), _sidewalk(cor, -side, rng)
            i_c = int(np.searchsorted(cor.sampled()[1], crossing_s))
            d1, d2 = int(rng.integers(5, 40)), int(rng.integers(5, 40))
            leg1 = a[np.arange(min(len(a) - 1, i_c + d1), i_c, -1)]
            if rng.random() < 0.5:
                leg3 = b[np.arange(i_c + 1, min(len(b), i_c + d2))]
            else:
                leg3 = b[np.arange(i_c - 1, max(-1, i_c - d2), -1)]
            if len(leg1) < 2 or len(leg3) < 2:
                continue
            path = np.concatenate([leg1, pl.resample(np.stack([a[i_c], b[i_c]]), 1.0), leg3])
            kerb = float(pl.arclength(leg1)[-1])
            speed = float(rng.uniform(0.9, 1.6))
            s0 = float(rng.uniform(0.0, kerb + 4.0))
            pause = float(rng.uniform(1.0, 6.0)) if rng.random() < 0.5 else 0.0
            s = motion.walk(path, window, speed, s0, rng, pause_at=kerb, pause=pause)
        elif mode in ("walk", "cross"):
            cor = net.corridors[int(rng.integers(len(net.corridors)))]
            path = _sidewalk(cor, int(rng.choice([-1, 1])), rng)
            if rng.random() < 0.5:
                path = path[::-1]
            speed = float(rng.uniform(0.8, 1.6))
            s0 = float(rng.uniform(0.0, pl.arclength(path)[-1]))
            s = motion.walk(path, window, speed, s0, rng)
        else:
            cor = net.corridors[int(rng.integers(len(net.corridors)))]
            path = _sidewalk(cor, int(rng.choice([-1, 1])), rng)
            s = np.full(t, float(rng.uniform(0.0, pl.arclength(path)[-1])))
        cum = pl.arclength(path)
        xy = pl.at_distance(path, cum, s)
        h = np.interp(s, cum, pl.unwrap(pl.headings(path)))
        if mode == "stand":
            h = np.full(t, float(rng.uniform(-np.pi, np.pi)))
        types.append("pedestrian")
        pos.append(xy)
        tan.append(h)
        present.append((s >= 0) & (s <= cum[-1]))
        dims.append((0.7, 0.7))
    return _pack("ped", types, pos, tan, present, dims)


def _parked(rng: np.random.Generator, net: RoadNetwork, t: int) -> Candidates | None:
    """Parked cars on the parking shoulders, at least 7 m apart, facing the traffic direction."""
    types, pos, tan, present, dims = [], [], [], [], []
    for line in net.parking:
        if len(line) < 2 or rng.random() < 0.3:
            continue
        cum = pl.arclength(line)
        k = int(rng.integers(0, max(1, int(cum[-1] / 25.0))))
        spots: list[float] = []
        for x in np.sort(rng.uniform(0, cum[-1], k)):
            if not spots or x - spots[-1] > 7.0:
                spots.append(float(x))
        if not spots:
            continue
        heads = np.interp(spots, cum, pl.unwrap(pl.headings(line)))
        for s, h in zip(spots, heads, strict=True):
            xy = pl.at_distance(line, cum, np.array([s]))[0]
            types.append("vehicle")
            pos.append(np.repeat(xy[None], t, axis=0))
            tan.append(np.full(t, h + rng.normal(0, 0.04)))
            present.append(np.ones(t, dtype=bool))
            dims.append((4.6, 1.9))
    return _pack("parked", types, pos, tan, present, dims)


def _static(rng: np.random.Generator, net: RoadNetwork, t: int) -> Candidates | None:
    """0-6 static objects: cones at the carriageway edge, the others beyond the kerb."""
    n = int(rng.integers(0, 7))
    types, pos, tan, present, dims = [], [], [], [], []
    for _ in range(n):
        cor = net.corridors[int(rng.integers(len(net.corridors)))]
        kind = STATIC_KIND(rng)
        side = int(rng.choice([-1, 1]))
        edge = cor.left_edge if side > 0 else cor.right_edge
        d = edge + (
            rng.uniform(0.2, 0.5)
            if kind == "construction"
            else cor.shoulder + rng.uniform(0.8, 4.0)
        )
        ref, cum, normals = cor.sampled()
        s = float(rng.uniform(0, cum[-1]))
        xy = pl.at_distance(ref + float(side * d) * normals, cum, np.array([s]))[0]
        types.append(kind)
        pos.append(np.repeat(xy[None], t, axis=0))
        tan.append(np.full(t, float(rng.uniform(-np.pi, np.pi))))
        present.append(np.ones(t, dtype=bool))
        dims.append((0.8, 0.8))
    return _pack("static", types, pos, tan, present, dims)
