"""Closed-loop metrics of one rollout, and their exact aggregation over scenarios.

All over the agents' future steps (after the start step), city frame:

* ``ade`` / ``fde``: mean / final distance to the logged positions (m), mean over agents;
  ``focal_ade`` / ``focal_fde`` for the focal agent alone.
* ``collision_rate``: share of agents in at least one **induced** collision: box overlap (default
  sizes per object type, `trajbench.sim.safety`) with any present track at a step where the log
  has no such overlap of the same pair; ``collision_rate_distance`` the same with centres closer
  than 1 m; ``log_collision_rate`` the log's own (box) collisions, for reference.
* ``offroad_rate``: share of agents off drivable ground at some step where the log is on it
  (AV2 drivable-area polygons, AV1 raster; None without a map); ``log_offroad_rate`` the log's.
* ``jsd``: Jensen-Shannon divergence (base 2) between the simulated and the logged histograms of
  speed, acceleration, jerk and yaw rate (`trajbench.sim.kinematics.BINS`).

A log replay scores 0 on every induced rate and every divergence. Aggregates are agent-weighted
(sums over scenarios, then ratios); divergences use the pooled histograms.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from trajbench.scene import Scene
from trajbench.sim.kinematics import BINS, KINEMATIC_CONTEXT, histogram, jensen_shannon, kinematics
from trajbench.sim.safety import box_sizes, collisions, drivable


@dataclass
class Rollout:
    """One finished closed-loop episode (city frame).

    ``positions [N, T, 2]`` / ``headings [N, T]`` simulated (log for background tracks),
    ``log_headings [N, T]`` the log's under the same heading rule, ``controlled [M]`` the agents'
    track indices (focal first), ``start`` the start step.
    """

    scene: Scene
    positions: np.ndarray
    headings: np.ndarray
    log_headings: np.ndarray
    controlled: np.ndarray
    start: int
    replans: int = 0
    seconds: float = 0.0


def score_rollout(r: Rollout) -> dict[str, Any]:
    """The metrics of one rollout (module docstring), with the sums `aggregate` needs."""
    scene, tr, idx = r.scene, r.scene.tracks, r.controlled
    fut = slice(r.start + 1, scene.num_steps)
    steps = scene.num_steps - r.start - 1
    sim, log = r.positions, tr.positions
    if not np.all(np.isfinite(sim[idx, fut])):
        raise ValueError(f"{scene.meta.source or scene.meta.scenario_id}: the rollout did not "
                         f"reach the end of the horizon")
    err = np.linalg.norm(sim[idx, fut] - log[idx, fut], axis=-1)  # [M, F]
    present = tr.valid[:, fut]
    sizes = box_sizes(tr.object_types)
    collided = {}
    for method, heads in (("box", (r.headings, r.log_headings)), ("distance", (None, None))):
        h_sim = heads[0][:, fut] if heads[0] is not None else np.zeros(present.shape)
        h_log = heads[1][:, fut] if heads[1] is not None else np.zeros(present.shape)
        c_sim = collisions(idx, sim[:, fut], h_sim, present, sizes, method)
        c_log = collisions(idx, log[:, fut], h_log, present, sizes, method)
        collided[method] = (c_sim & ~c_log).any(axis=(1, 2))
        collided[f"log_{method}"] = c_log.any(axis=(1, 2))
    on_sim = drivable(sim[idx, fut], scene.map)
    on_log = drivable(log[idx, fut], scene.map)  # None (no map) exactly when on_sim is
    offroad = log_offroad = None
    if on_sim is not None and on_log is not None:
        offroad = (~on_sim & on_log).any(axis=1)
        log_offroad = (~on_log).any(axis=1)
    seg = slice(r.start - KINEMATIC_CONTEXT, scene.num_steps)
    ts = scene.timestamps[seg]
    kin_sim = kinematics(sim[idx, seg], r.headings[idx, seg], ts, steps)
    kin_log = kinematics(log[idx, seg], r.log_headings[idx, seg], ts, steps)
    hist = {"sim": {k: histogram(v, k).tolist() for k, v in kin_sim.items()},
            "log": {k: histogram(v, k).tolist() for k, v in kin_log.items()}}
    m = len(idx)
    counts = {
        "agents": m, "ade_sum": float(err.mean(1).sum()), "fde_sum": float(err[:, -1].sum()),
        "collided": int(collided["box"].sum()), "collided_distance":
        int(collided["distance"].sum()), "log_collided": int(collided["log_box"].sum()),
        "map_agents": m if offroad is not None else 0,
        "offroad": int(offroad.sum()) if offroad is not None else 0,
        "log_offroad": int(log_offroad.sum()) if log_offroad is not None else 0,
    }
    out = {
        "scenario_id": scene.meta.scenario_id, "city": scene.meta.city,
        "agents": [tr.ids[i] for i in idx],
        "focal_ade": float(err[0].mean()), "focal_fde": float(err[0, -1]),
        **_rates(counts),
        "jsd": {k: jensen_shannon(hist["sim"][k], hist["log"][k]) for k in BINS},
        "replans": r.replans, "seconds": r.seconds,
        "counts": counts, "histograms": hist,
    }
    return out


def _rates(c: dict[str, float]) -> dict[str, float | None]:
    n, with_map = c["agents"], c["map_agents"]
    return {
        "num_agents": n,
        "ade": c["ade_sum"] / n, "fde": c["fde_sum"] / n,
        "collision_rate": c["collided"] / n,
        "collision_rate_distance": c["collided_distance"] / n,
        "log_collision_rate": c["log_collided"] / n,
        "offroad_rate": c["offroad"] / with_map if with_map else None,
        "log_offroad_rate": c["log_offroad"] / with_map if with_map else None,
    }


def aggregate(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Agent-weighted totals of per-scenario `score_rollout` results; pooled divergences."""
    if not results:
        return {"num_scenarios": 0}
    keys = results[0]["counts"].keys()
    counts = {k: sum(r["counts"][k] for r in results) for k in keys}
    pooled = {side: {k: np.sum([r["histograms"][side][k] for r in results], axis=0)
                     for k in BINS} for side in ("sim", "log")}
    return {
        "num_scenarios": len(results),
        **_rates(counts),
        "focal_ade": float(np.mean([r["focal_ade"] for r in results])),
        "focal_fde": float(np.mean([r["focal_fde"] for r in results])),
        "jsd": {k: jensen_shannon(pooled["sim"][k], pooled["log"][k]) for k in BINS},
        "counts": counts,
    }
