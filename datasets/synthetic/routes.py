"""Routes through a `RoadNetwork`: lane sequences turned into 1 m-sampled driving paths.

A route starts on a lane, follows successors (choosing uniformly among the branches at an
intersection, independently of everything else) until the map ends, and may contain one lane
change: a smooth blend between two parallel lanes of the same piece. The resulting `Path`
carries what the longitudinal simulation needs: a curvature speed limit, the first stop line and
where the route enters the intersection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajbench.datasets.synthetic import polylines as pl
from trajbench.datasets.synthetic.network import RoadNetwork

PATH_SPACING = 1.0
MAX_PATH = 600.0


@dataclass
class Path:
    """A driving path (city frame).

    Attributes:
        points: ``[G, 2]`` points every ~1 m; ``cum [G]`` their arc lengths.
        heading: ``[G]`` unwrapped tangent headings (rad).
        curvature: ``[G]`` smoothed signed curvature (1/m).
        lane_ids / lane_enter / lane_origin: ``[K]`` lanes in order, the path arc length where
            each starts being the current lane and the path arc length of that lane's own start.
        stop_s, control, phase: first stop line on the path (inf / "none" if none).
        junction_s: arc length where the first intersection lane starts (inf if none).
        options: number of branches at the intersection entry; turn: the chosen turn.
    """

    points: np.ndarray
    cum: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    lane_ids: np.ndarray
    lane_enter: np.ndarray
    lane_origin: np.ndarray
    stop_s: float = np.inf
    control: str = "none"
    phase: int = 0
    junction_s: float = np.inf
    options: int = 1
    turn: str = "NONE"

    @property
    def length(self) -> float:
        return float(self.cum[-1])

    def speed_limit(self, a_lat: float, decel: float, v_cap: float = 30.0) -> np.ndarray:
        """``[G]`` speed envelope: lateral-acceleration limit, reachable with `decel` braking."""
        v = np.sqrt(a_lat / np.maximum(np.abs(self.curvature), 1e-4))
        v = np.minimum(v, v_cap)
        e = v**2 + 2.0 * decel * self.cum
        env = np.minimum.accumulate(e[::-1])[::-1] - 2.0 * decel * self.cum
        return np.sqrt(np.maximum(env, 0.0))


def vehicle_start_lanes(net: RoadNetwork, lane_type: str = "VEHICLE") -> list[int]:
    """Non-intersection lanes of `lane_type` (where agents may be placed)."""
    return [k for k, v in net.lanes.items() if v.lane_type == lane_type and not v.is_intersection]


def build_path(
    net: RoadNetwork,
    start_lane: int,
    rng: np.random.Generator,
    lane_change_p: float = 0.0,
    max_length: float = MAX_PATH,
) -> Path:
    """Walk the lane graph from `start_lane` and return the sampled `Path`.

    The walk draws from `rng` exactly as it always did; the geometry of a route without a lane
    change depends on its lane sequence only, so it is computed once per network and sequence
    (`RoadNetwork.path_cache`) and shared by the agents that drive the same route.
    """
    lanes = net.lanes
    seq: list[int] = []
    blend: tuple[int, float, float] | None = None  # (index in seq, f0, dur) of a lane change
    total = 0.0
    lane_id: int | None = start_lane
    changed = False
    while lane_id is not None and total < max_length:
        lane = lanes[lane_id]
        length = float(net.lane_cum(lane_id)[-1])
        target = _change_target(net, lane_id, rng, lane_change_p, length) if not changed else None
        seq.append(lane_id)
        if target is not None:
            dur = min(length - 6.0, float(rng.uniform(22.0, 38.0))) / length
            f0 = float(rng.uniform(0.05, max(0.05, 0.95 - dur)))
            blend = (len(seq) - 1, f0, dur)
            seq.append(target)
            lane_id, changed = target, True
            lane = lanes[target]
        total += length
        succ = lane.successors
        lane_id = int(succ[int(rng.integers(len(succ)))]) if succ else None
    if blend is not None:
        return _path_geometry(net, seq, blend)
    key = tuple(seq)
    cache = net.path_cache
    path = cache.get(key)
    if path is None:
        path = cache[key] = _path_geometry(net, seq, None)
    return path


def _path_geometry(
    net: RoadNetwork, seq: list[int], blend: tuple[int, float, float] | None
) -> Path:
    """The `Path` along the lane sequence `seq`; ``blend = (k, f0, dur)``: ``seq[k]`` blends into
    ``seq[k + 1]`` (a lane change within that piece) between fractions ``f0`` and ``f0 + dur``."""
    pieces: list[np.ndarray] = []
    lane_ids: list[int] = []
    enter: list[float] = []
    origin: list[float] = []
    total = 0.0
    stop_s, control, phase = np.inf, "none", 0
    junction_s, options, turn = np.inf, 1, "NONE"
    k = 0
    while k < len(seq):
        lane_id = seq[k]
        lane = net.lanes[lane_id]
        line = lane.centerline
        length = float(net.lane_cum(lane_id)[-1])
        if lane.stop_s is not None and np.isinf(stop_s):
            stop_s, control, phase = total + lane.stop_s, lane.control, lane.phase
        if lane.is_intersection and np.isinf(junction_s):
            junction_s, turn = total, lane.turn_direction
        if blend is not None and blend[0] == k:
            _, f0, dur = blend
            target = seq[k + 1]
            other = net.lanes[target].centerline
            f = pl.linspace(0.0, 1.0, len(line))
            u = np.clip((f - f0) / dur, 0.0, 1.0)
            w = u * u * (3.0 - 2.0 * u)
            line = (1.0 - w)[:, None] * line + w[:, None] * other
            lane_ids += [lane_id, target]
            enter += [total, total + (f0 + 0.5 * dur) * length]
            origin += [total, total]
            lane = net.lanes[target]
            if lane.stop_s is not None and np.isinf(stop_s):
                stop_s, control, phase = total + lane.stop_s, lane.control, lane.phase
            k += 1
        else:
            lane_ids.append(lane_id)
            enter.append(total)
            origin.append(total)
        pieces.append(line if not pieces else line[1:])
        total += length
        succ = lane.successors
        if len(succ) > 1 and np.isinf(junction_s):
            options = len(succ)
        k += 1
    raw = np.concatenate(pieces)
    points = pl.resample(raw, PATH_SPACING)
    cum = pl.arclength(points)
    heading = pl.unwrap(pl.headings(points))
    kappa = pl.moving_average(pl.gradient(heading) / np.maximum(pl.gradient(cum), 1e-6), 5)
    # the resampled path is a little shorter than the sum of lane lengths: rescale arc lengths
    scale = cum[-1] / max(total, 1e-6)
    return Path(
        points=points,
        cum=cum,
        heading=heading,
        curvature=kappa,
        lane_ids=np.array(lane_ids, dtype=np.int64),
        lane_enter=np.array(enter) * scale,
        lane_origin=np.array(origin) * scale,
        stop_s=stop_s * scale,
        control=control,
        phase=phase,
        junction_s=junction_s * scale,
        options=options,
        turn=turn,
    )


def _change_target(
    net: RoadNetwork, lane_id: int, rng: np.random.Generator, p: float, length: float
) -> int | None:
    """A parallel lane to blend into within this lane segment, or None."""
    if p <= 0.0 or length < 30.0:
        return None
    lane = net.lanes[lane_id]
    sides = [x for x in (lane.change_left, lane.change_right) if x is not None]
    if not sides or rng.random() >= p:
        return None
    target = sides[int(rng.integers(len(sides)))]
    if len(net.lanes[target].centerline) != len(lane.centerline):
        return None
    return target
