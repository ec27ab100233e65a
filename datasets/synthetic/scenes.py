"""One synthetic scenario: candidates → collision-free set → focal / ego → visible tracks.

`make_scene` turns a `RoadNetwork` into a `SynthScene` (format-neutral arrays in the city frame)
that the AV2 and AV1 writers serialise. Steps:

1. `population.populate` draws and moves all candidate objects (with a 3 s warm-up so that queues
   and speeds have settled when the window starts);
2. overlapping objects are removed greedily (moving road users first, then parked vehicles,
   pedestrians and static objects), so no two kept objects ever intersect;
3. the focal agent is picked among vehicles inside the map for the whole window: in most
   intersection scenes one that is still before the junction at the last observed step, has
   several branches and enters the junction during the future (its branch was drawn uniformly,
   independently of its history), otherwise any moving vehicle; the ego ("AV") is a nearby
   vehicle that is also inside the map for the whole window;
4. other tracks are kept where they are inside the map and within the ego's sensor range
   (longest contiguous run, sometimes shortened further, as by occlusion);
5. measurement noise (temporally correlated) is added to positions, headings and velocities.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from trajbench.datasets.synthetic import motion
from trajbench.datasets.synthetic import polylines as pl
from trajbench.datasets.synthetic.draws import Choice
from trajbench.datasets.synthetic.network import RoadNetwork
from trajbench.datasets.synthetic.population import Candidates, populate_steps

WARMUP = 30
DYNAMIC = ("vehicle", "pedestrian", "motorcyclist", "cyclist", "bus")
POS_SIGMA = {
    "vehicle": 0.03,
    "bus": 0.04,
    "motorcyclist": 0.03,
    "cyclist": 0.04,
    "pedestrian": 0.05,
}
HEAD_SIGMA = {
    "vehicle": 0.005,
    "bus": 0.004,
    "motorcyclist": 0.01,
    "cyclist": 0.02,
    "pedestrian": 0.08,
}


@dataclass(frozen=True)
class SceneSpec:
    """Time grid and conventions of a format: ``num_steps`` (T) of which ``obs_steps`` are
    observed, step ``dt`` (s) with optional Gaussian ``dt_jitter`` (s), the shortest track kept
    (steps) and whether networks get bike lanes."""

    num_steps: int
    obs_steps: int
    dt: float = 0.1
    dt_jitter: float = 0.0
    min_track_steps: int = 10
    bikes: bool = True


@dataclass
class SynthScene:
    """A finished scenario (city frame), tracks ordered by ``numbers`` with the ego last.

    ``times [T]`` (s from the first step); ``positions [N, T, 2]``, ``headings [N, T]``,
    ``velocities [N, T, 2]`` (0 where not valid); ``valid [N, T]``; ``object_types [N]``;
    ``categories [N]`` AV2 track categories; ``numbers [N]`` numeric track ids (-1 for the ego);
    ``focal`` / ``av`` indices; ``focal_mode`` one of `FOCAL_MODES` or "free" (see `_pick_focal`).
    """

    network: RoadNetwork
    times: np.ndarray
    positions: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray
    object_types: list[str]
    categories: np.ndarray
    numbers: np.ndarray
    focal: int
    av: int
    focal_mode: str

    def truncated(self, num_steps: int) -> SynthScene:
        """The first `num_steps` steps; tracks without a valid step there are dropped."""
        keep = self.valid[:, :num_steps].any(axis=1)
        idx = np.flatnonzero(keep)
        remap = -np.ones(len(self.valid), dtype=np.int64)
        remap[idx] = np.arange(len(idx))
        return replace(
            self,
            times=self.times[:num_steps],
            positions=self.positions[idx, :num_steps],
            headings=self.headings[idx, :num_steps],
            velocities=self.velocities[idx, :num_steps],
            valid=self.valid[idx, :num_steps],
            object_types=[self.object_types[i] for i in idx],
            categories=self.categories[idx],
            numbers=self.numbers[idx],
            focal=int(remap[self.focal]),
            av=int(remap[self.av]),
        )


def make_scene(
    rng: np.random.Generator, net: RoadNetwork, spec: SceneSpec, attempts: int = 4
) -> SynthScene | None:
    """Draw a scenario on `net`; None when no valid focal / ego pair came up in `attempts`."""
    return motion.run(make_scene_steps(rng, net, spec, attempts))


def make_scene_steps(
    rng: np.random.Generator, net: RoadNetwork, spec: SceneSpec, attempts: int = 4
) -> motion.Steps[SynthScene | None]:
    """`make_scene` as `motion.Steps` (see `population.populate_steps`)."""
    for _ in range(attempts):
        scene = yield from _attempt(rng, net, spec)
        if scene is not None:
            return scene
    return None


def _sim_times(rng: np.random.Generator, spec: SceneSpec) -> np.ndarray:
    steps = WARMUP + spec.num_steps
    dt = np.full(steps - 1, spec.dt)
    if spec.dt_jitter > 0:
        dt = dt + np.clip(rng.normal(0, spec.dt_jitter, steps - 1), -0.1 * spec.dt, 0.1 * spec.dt)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return t - t[WARMUP]


def _attempt(
    rng: np.random.Generator, net: RoadNetwork, spec: SceneSpec
) -> motion.Steps[SynthScene | None]:
    times = _sim_times(rng, spec)
    cand = yield from populate_steps(rng, net, times, WARMUP, spec.bikes)
    cand = _subset(cand, _collision_free(rng, cand))
    window = times[WARMUP:]
    focal, mode = _pick_focal(rng, cand, net, spec)
    if focal is None:
        return None
    av = _pick_av(rng, cand, focal, spec)
    if av is None:
        return None
    valid = _visibility(rng, cand, focal, av, spec)
    keep = valid.sum(axis=1) >= spec.min_track_steps
    keep[[focal, av]] = True
    idx = np.flatnonzero(keep)
    cand, valid = _subset(cand, keep), valid[idx]
    focal, av = int(np.searchsorted(idx, focal)), int(np.searchsorted(idx, av))
    categories = _categories(rng, cand, valid, focal, av)
    pos, head, vel = _measure(rng, cand, window)
    numbers = _numbers(rng, valid, av)
    order = np.argsort(np.where(numbers < 0, np.iinfo(np.int64).max, numbers), kind="stable")
    inv = np.argsort(order)
    zero = ~valid[order]
    return SynthScene(
        network=net,
        times=window,
        positions=np.where(zero[..., None], 0.0, pos[order]),
        headings=np.where(zero, 0.0, head[order]),
        velocities=np.where(zero[..., None], 0.0, vel[order]),
        valid=valid[order],
        object_types=[cand.types[i] for i in order],
        categories=categories[order],
        numbers=numbers[order],
        focal=int(inv[focal]),
        av=int(inv[av]),
        focal_mode=mode,
    )


def _subset(c: Candidates, keep: np.ndarray) -> Candidates:
    idx = np.flatnonzero(keep)
    return Candidates(
        positions=c.positions[idx],
        tangent=c.tangent[idx],
        present=c.present[idx],
        kinds=[c.kinds[i] for i in idx],
        types=[c.types[i] for i in idx],
        length=c.length[idx],
        width=c.width[idx],
        s=c.s[idx],
        junction_s=c.junction_s[idx],
        options=c.options[idx],
    )


def _collisions(c: Candidates) -> np.ndarray:
    """Bool ``[M, M]``: which pairs of objects ever overlap (footprints as rows of circles).

    Two objects overlap at a step where both are present, their centres are closer than half
    their lengths summed + 0.3 m, and two of their circles (``ceil(length / width)`` circles of
    diameter ``width`` along the heading) intersect by more than 0.1 m. Only pairs whose
    bounding boxes (over their present steps) come within that reach + 1 m can be close; the
    distances of those pairs and of their circles are computed for all of them at once.
    """
    m = len(c.types)
    collide = np.zeros((m, m), dtype=bool)
    if m < 2:
        return collide
    x, y, pres = c.positions[..., 0], c.positions[..., 1], c.present
    reach = 0.5 * (c.length[:, None] + c.length[None, :]) + 0.3
    xmin, xmax = np.where(pres, x, np.inf).min(axis=1), np.where(pres, x, -np.inf).max(axis=1)
    ymin, ymax = np.where(pres, y, np.inf).min(axis=1), np.where(pres, y, -np.inf).max(axis=1)
    gap_x = np.maximum(xmin[None, :] - xmax[:, None], xmin[:, None] - xmax[None, :])
    gap_y = np.maximum(ymin[None, :] - ymax[:, None], ymin[:, None] - ymax[None, :])
    pa, pb = np.nonzero(np.triu((gap_x < reach + 1.0) & (gap_y < reach + 1.0), 1))
    if len(pa):
        d = np.hypot(x[pb] - x[pa], y[pb] - y[pa])
        close = (d < reach[pa, pb][:, None]) & pres[pa] & pres[pb]
        near = close.any(axis=1)
        pa, pb, close = pa[near], pb[near], close[near]
    if not len(pa):
        return collide
    # circle centres [M, K, T] (K: the most circles of any object; unused slots masked below)
    k = np.maximum(1, np.ceil(c.length / c.width).astype(np.int64))
    k_max = int(k.max())
    offs = np.zeros((m, k_max))
    offs[:, 0] = -(c.length - c.width) / 2  # objects of one circle: linspace's single point
    for i in np.flatnonzero(k > 1):
        length, width = float(c.length[i]), float(c.width[i])
        offs[i, : k[i]] = pl.linspace(-(length - width) / 2, (length - width) / 2, int(k[i]))
    cx = x[:, None, :] + offs[:, :, None] * np.cos(c.tangent)[:, None, :]
    cy = y[:, None, :] + offs[:, :, None] * np.sin(c.tangent)[:, None, :]
    pair, ts = np.nonzero(close)  # every (close pair, step)
    ea, eb = pa[pair], pb[pair]
    ax, ay, bx, by = cx[ea, :, ts], cy[ea, :, ts], cx[eb, :, ts], cy[eb, :, ts]  # [E, K]
    dist = np.hypot(ax[:, :, None] - bx[:, None, :], ay[:, :, None] - by[:, None, :])
    radius = 0.5 * c.width
    slot = np.arange(k_max)
    used = (slot[None, :, None] < k[ea][:, None, None]) & (
        slot[None, None, :] < k[eb][:, None, None]
    )
    hit = ((dist < (radius[ea] + radius[eb] - 0.1)[:, None, None]) & used).any(axis=(1, 2))
    overlap = np.zeros(len(pa), dtype=bool)
    overlap[pair[hit]] = True
    collide[pa[overlap], pb[overlap]] = True
    collide[pb[overlap], pa[overlap]] = True
    return collide


def _collision_free(rng: np.random.Generator, c: Candidates) -> np.ndarray:
    """Bool ``[M]``: a greedy maximal set of objects whose footprints never overlap."""
    m = len(c.types)
    collide = _collisions(c)
    rank = {"road": 0, "parked": 1, "ped": 2, "static": 3}
    order = np.lexsort((rng.random(m), np.array([rank[k] for k in c.kinds], dtype=np.int64)))
    others = [np.flatnonzero(row).tolist() for row in collide]
    keep = [False] * m
    for i in order.tolist():
        if not any(keep[j] for j in others[i]):
            keep[i] = True
    return np.array(keep, dtype=bool)


def _speeds(c: Candidates, window: np.ndarray) -> np.ndarray:
    """Mean speed ``[M]`` (m/s) over the window."""
    step = np.hypot(*np.diff(c.positions, axis=1).transpose(2, 0, 1))
    return (
        step.sum(axis=1) / max(window[-1] - window[0], 1e-6)
        if step.size
        else np.zeros(len(c.types))
    )


#: how often each focal manoeuvre is asked for, the way AV1 mined its sequences for what the focal
#: agent does (turns at junctions, lane changes, stops and starts, dense traffic) rather than
#: taking any vehicle; a mode with no candidate in a scene drops out and the others are
#: renormalised. "branch" is the multi-modal junction approach (see `maneuvers`).
FOCAL_MODES = {
    "turn": 0.70,
    "branch": 0.12,
    "speed": 0.07,
    "lane_change": 0.06,
    "dense": 0.03,
    "cruise": 0.02,
}
TURN_RAD = 0.6  # heading change over the future that counts as a turn (about 34 degrees)
LANE_CHANGE_M = 2.0  # lateral offset from the last observed heading line, without a turn
SPEED_CHANGE = 3.0  # m/s between the last observed step and the end (brake / accelerate)
DENSE_RADIUS, DENSE_COUNT = 25.0, 5  # other road users within this radius at the last step
#: chance that a scene is kept, by the most sought-after manoeuvre that some vehicle in it does
#: ("other": none of these); the rest are redrawn, as a miner passes over them
KEEP_SCENE = {"turn": 1.0, "branch": 1.0, "lane_change": 0.3, "speed": 0.2, "other": 0.05}


def maneuvers(c: Candidates, net: RoadNetwork, spec: SceneSpec) -> dict[str, np.ndarray]:
    """Bool ``[M]`` per focal mode: which fully present road vehicles do that manoeuvre.

    Computed on the clean trajectories (city frame) of the whole window, as AV1's mining used
    the whole sequence: "turn" (heading changes by more than `TURN_RAD` over the future),
    "lane_change" (no turn, but the future leaves the last observed heading line by more than
    `LANE_CHANGE_M`), "speed" (stops, starts, or brakes / accelerates by `SPEED_CHANGE`),
    "dense" (at least `DENSE_COUNT` other road users within `DENSE_RADIUS` at the last observed
    step), "branch" (before a junction with several branches at the last observed step, far
    enough not to have slowed for a turn yet, entering it in the future) and "cruise" (moving,
    no junction in the window: the easy case, kept rare).
    """
    types = np.array(c.types)
    road = np.array([k == "road" for k in c.kinds])
    vehicle = c.present.all(axis=1) & road & (types == "vehicle")
    t_obs = spec.obs_steps - 1
    step = np.hypot(*np.diff(c.positions, axis=1).transpose(2, 0, 1)) / spec.dt  # [M, T-1]
    v_obs = step[:, t_obs - 1] if step.size else np.zeros(len(types))
    future_v = step[:, t_obs:]
    turn_angle = np.abs(np.angle(np.exp(1j * (c.tangent[:, -1] - c.tangent[:, t_obs]))))
    h = c.tangent[:, t_obs]
    rel = c.positions[:, t_obs:] - c.positions[:, t_obs : t_obs + 1]  # [M, F, 2]
    lateral = np.abs(np.cos(h)[:, None] * rel[..., 1] - np.sin(h)[:, None] * rel[..., 0])
    lane_change = (turn_angle < 0.25) & (lateral.max(axis=1) > LANE_CHANGE_M)
    stops = (v_obs > 2.0) & (future_v.min(axis=1) < 0.5)
    starts = (v_obs < 1.0) & (future_v[:, -1] > 3.0)
    speed = stops | starts | (np.abs(future_v[:, -1] - v_obs) > SPEED_CHANGE)
    others = road & c.present[:, t_obs]
    gap = np.hypot(*(c.positions[:, None, t_obs] - c.positions[None, :, t_obs]).transpose(2, 0, 1))
    dense = ((gap < DENSE_RADIUS) & others[None, :]).sum(axis=1) - 1 >= DENSE_COUNT
    s = np.nan_to_num(c.s, nan=-np.inf)
    # far enough from the junction that slowing down for a turn has not begun in the history
    ahead = c.junction_s > s[:, t_obs] + 1.0 + 2.0 * v_obs
    junction = net.kind in ("crossroads", "tjunction")
    branch = (c.options >= 2) & ahead & (s[:, -1] > c.junction_s + 3.0) & junction
    no_junction = np.isinf(c.junction_s) | (s[:, 0] > c.junction_s + 40.0)
    return {
        "turn": vehicle & (turn_angle > TURN_RAD) & (v_obs > 4.0),
        "branch": vehicle & branch,
        "speed": vehicle & speed,
        "lane_change": vehicle & lane_change & (v_obs > 3.0),
        "dense": vehicle & dense & (v_obs > 1.0),
        "cruise": vehicle & (v_obs > 3.0) & no_junction,
    }


def _pick_focal(
    rng: np.random.Generator, c: Candidates, net: RoadNetwork, spec: SceneSpec
) -> tuple[int | None, str]:
    """Focal index and mode: a manoeuvre of `FOCAL_MODES` drawn by its weight among those some
    vehicle of the scene does (`maneuvers`), a moving non-vehicle road user in 5 % of scenes, and
    "free" (any vehicle, moving first) when no vehicle does any of them. A scene is kept with the
    probability `KEEP_SCENE` gives its most sought-after manoeuvre (else None: the caller
    draws another)."""
    types = np.array(c.types)
    road = np.array([k == "road" for k in c.kinds])
    full = c.present.all(axis=1) & road
    vehicle = full & (types == "vehicle")
    moving = _speeds(c, np.arange(spec.num_steps) * spec.dt) > 1.0
    if rng.random() < 0.05:
        pool = np.flatnonzero(full & moving & (types != "vehicle"))
        if len(pool):
            return int(pool[int(rng.integers(len(pool)))]), "free"
    pools = maneuvers(c, net, spec)
    names = [m for m in FOCAL_MODES if pools[m].any()]
    keep = max([KEEP_SCENE[m] for m in names if m in KEEP_SCENE] or [KEEP_SCENE["other"]])
    if rng.random() >= keep:
        return None, "passed over"
    if names:
        weights = np.array([FOCAL_MODES[m] for m in names])
        mode = names[int(rng.choice(len(names), p=weights / weights.sum()))]
        idx = np.flatnonzero(pools[mode])
        return int(idx[int(rng.integers(len(idx)))]), mode
    for pool in (vehicle & moving, vehicle):
        idx = np.flatnonzero(pool)
        if len(idx):
            return int(idx[int(rng.integers(len(idx)))]), "free"
    return None, "none"


def _pick_av(rng: np.random.Generator, c: Candidates, focal: int, spec: SceneSpec) -> int | None:
    types = np.array(c.types)
    road = np.array([k == "road" for k in c.kinds])
    pool = np.flatnonzero(c.present.all(axis=1) & road & (types == "vehicle"))
    pool = pool[pool != focal]
    if not len(pool):
        return None
    t = spec.obs_steps - 1
    d = np.hypot(*(c.positions[pool, t] - c.positions[focal, t]).T)
    near = pool[np.argsort(d)][:3]
    near = near[np.hypot(*(c.positions[near, t] - c.positions[focal, t]).T) < 70.0]
    return int(near[int(rng.integers(len(near)))]) if len(near) else None


def _visibility(
    rng: np.random.Generator, c: Candidates, focal: int, av: int, spec: SceneSpec
) -> np.ndarray:
    """Valid ``[M, T]``: one contiguous run per track inside the map and the ego's range."""
    radius = float(rng.uniform(60.0, 110.0))
    d = np.hypot(*(c.positions - c.positions[av][None]).transpose(2, 0, 1))
    vis = c.present & (d <= radius)
    m, t = vis.shape
    valid = np.zeros_like(vis)
    lo_len = spec.min_track_steps
    # every run of visible steps [start, end) of every track, in row-major order
    edges = np.diff(np.pad(vis.astype(np.int8), ((0, 0), (1, 1))), axis=1)
    rows, starts = np.nonzero(edges == 1)
    ends = np.nonzero(edges == -1)[1]
    # each track's longest run, the first one of that length (by row, length down, start up)
    order = np.lexsort((starts, starts - ends, rows))
    first = order[np.flatnonzero(np.diff(rows[order], prepend=-1))]
    runs = zip(starts[first].tolist(), ends[first].tolist(), strict=True)
    longest = dict(zip(rows[first].tolist(), runs, strict=True))
    for i in range(m):
        if i in (focal, av):
            valid[i] = True
            continue
        if i not in longest:
            continue
        a, b = longest[i]
        if b - a > lo_len + 5 and rng.random() < 0.15:  # occlusion: keep a random sub-window
            n = int(rng.integers(lo_len, b - a))
            a = a + int(rng.integers(0, b - a - n + 1))
            b = a + n
        valid[i, a:b] = True
    return valid


#: how many dynamic fully observed tracks (besides the focal one) are scored
_SCORED = Choice(range(6), [0.25, 0.25, 0.2, 0.15, 0.1, 0.05])


def _categories(
    rng: np.random.Generator, c: Candidates, valid: np.ndarray, focal: int, av: int
) -> np.ndarray:
    full = valid.all(axis=1)
    cat = np.where(full, 1, 0).astype(np.int64)
    dyn = np.array([t in DYNAMIC for t in c.types]) & full
    dyn[[focal, av]] = False
    pool = np.flatnonzero(dyn)
    k = min(len(pool), _SCORED(rng))
    if k:
        moving = np.array([kind == "road" or kind == "ped" for kind in c.kinds])[pool]
        w = np.where(moving, 3.0, 1.0)
        cat[rng.choice(pool, size=k, replace=False, p=w / w.sum())] = 2
    cat[focal], cat[av] = 3, 1
    return cat


def _measure(
    rng: np.random.Generator, c: Candidates, window: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noisy positions ``[M, T, 2]``, headings ``[M, T]`` and velocities ``[M, T, 2]``."""
    static = np.array([k in ("parked", "static") for k in c.kinds])
    pos_sig = np.array(
        [0.015 if st else POS_SIGMA.get(t, 0.03) for st, t in zip(static, c.types, strict=True)]
    )
    head_sig = np.array(
        [0.005 if st else HEAD_SIGMA.get(t, 0.02) for st, t in zip(static, c.types, strict=True)]
    )
    vel, head = motion.kinematics(c.positions, window, c.tangent)
    m, t = len(c.types), len(window)
    pos = c.positions + motion.smooth_noise(rng, (m, t, 2), pos_sig, 7)
    head = head + motion.smooth_noise(rng, (m, t), head_sig, 9)
    vel = vel + motion.smooth_noise(rng, (m, t, 2), np.where(static, 0.02, 0.12), 9)
    return pos, np.angle(np.exp(1j * head)), vel


def _numbers(rng: np.random.Generator, valid: np.ndarray, av: int) -> np.ndarray:
    """Numeric track ids in order of first appearance (same digit count); -1 for the ego."""
    m = len(valid)
    first = np.argmax(valid, axis=1)
    order = np.lexsort((rng.random(m), first))
    order = order[order != av]
    base = int(rng.integers(10000, 99000 - 25 * m))
    numbers = np.full(m, -1, dtype=np.int64)
    numbers[order] = base + np.cumsum(rng.integers(1, 25, len(order)))
    return numbers
