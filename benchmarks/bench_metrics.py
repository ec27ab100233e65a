"""Benchmark the metric core against a Python loop over av2's per-track metric functions.

Usage::

    python benchmarks/bench_metrics.py [--agents 100000] [--loop-agents 2000] [--scenarios 10000]

Measures, in one run so that the ratios are comparable:

* **single-agent**: every single-agent metric (minADE, minFDE, independent minADE, MR,
  brier-minFDE / -minADE, p-minFDE / -minADE, p-MR) for K = 6 and K = 1 on ``--agents`` agents x
  ``--modes`` modes x ``--steps`` steps (float32, random softmax probabilities), with
  ``trajbench.metrics.displacement_metrics``; and the same metrics through a Python loop over
  av2's per-track functions (``compute_fde``, ``compute_ade``, ``compute_is_missed_prediction``,
  ``compute_brier_fde``, ``compute_brier_ade``, plus numpy for the mode ranking and the log
  penalty). The loop is timed on the first ``--loop-agents`` agents and **extrapolated linearly**
  to ``--agents``; its results are checked against ours on those agents.
* **multi-world**: ``trajbench.metrics.world_metrics`` on ``--scenarios`` scenarios x ``--actors``
  scored actors, against a loop over av2's ``compute_world_*`` functions on ``--loop-scenarios``
  scenarios (also extrapolated linearly).
* **reduction**: ``MetricAccumulator.update`` of the K = 6 metrics with three groupings.

Times are medians over ``--repeats`` runs, with the fastest run beside them (the loops run
once). On a shared machine the fastest run is the better estimate: torch's OpenMP threads stall
when another process takes a core. Threads: torch's default unless ``--threads`` is given.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from av2.datasets.motion_forecasting.eval import metrics as av2m

from trajbench.metrics import MetricAccumulator, displacement_metrics, world_metrics


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float, object]:
    """(median seconds, fastest seconds, last result) of ``repeats`` runs after one warm-up."""
    out = fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), out


def av2_single_agent_loop(pred, gt, prob, ks=(6, 1), thr=2.0) -> dict[str, np.ndarray]:
    """Every single-agent metric, agent by agent, with av2's per-track functions."""
    rows: dict[str, list[float]] = {}
    low = -np.log(0.05)
    for i in range(len(pred)):
        for k in ks:
            order = np.argsort(-prob[i], kind="stable")[:k]
            traj, p = pred[i][order], prob[i][order]
            fde = av2m.compute_fde(traj, gt[i])
            ade = av2m.compute_ade(traj, gt[i])
            b = int(np.argmin(fde))
            pn = p / p.sum()
            penalty = min(-np.log(pn[b]), low)
            missed = bool(av2m.compute_is_missed_prediction(traj, gt[i], thr)[b])
            values = {
                "min_fde": fde[b],
                "min_ade": ade[b],
                "min_ade_independent": ade.min(),
                "miss": float(missed),
                "brier_min_fde": av2m.compute_brier_fde(traj, gt[i], p, normalize=True)[b],
                "brier_min_ade": av2m.compute_brier_ade(traj, gt[i], p, normalize=True)[b],
                "p_min_fde": fde[b] + penalty,
                "p_min_ade": ade[b] + penalty,
                "p_miss": 1.0 if missed else 1.0 - pn[b],
            }
            for name, value in values.items():
                rows.setdefault(f"{name}_k{k}", []).append(float(value))
    return {name: np.array(v) for name, v in rows.items()}


def av2_world_loop(pred, gt, prob) -> dict[str, np.ndarray]:
    """The multi-world metrics, scenario by scenario, with av2's compute_world_* functions."""
    rows: dict[str, list[float]] = {}
    for i in range(len(pred)):
        world_fde = av2m.compute_world_fde(pred[i], gt[i])
        b = int(np.argmin(world_fde))
        values = {
            "avg_min_fde": world_fde[b],
            "avg_min_ade": av2m.compute_world_ade(pred[i], gt[i])[b],
            "actor_mr": av2m.compute_world_misses(pred[i], gt[i])[:, b].mean(),
            "avg_brier_min_fde": av2m.compute_world_brier_fde(pred[i], gt[i], prob[i])[b],
            "actor_collision_rate": av2m.compute_world_collisions(pred[i])[:, b].mean(),
        }
        for name, value in values.items():
            rows.setdefault(name, []).append(float(value))
    return {name: np.array(v) for name, v in rows.items()}


def max_diff(ours: dict[str, torch.Tensor], ref: dict[str, np.ndarray], n: int) -> float:
    return max(float(np.max(np.abs(ours[key][:n].double().numpy() - ref[key]))) for key in ref)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=100_000)
    ap.add_argument("--modes", type=int, default=6)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--loop-agents", type=int, default=2_000)
    ap.add_argument("--scenarios", type=int, default=10_000)
    ap.add_argument("--actors", type=int, default=8)
    ap.add_argument("--loop-scenarios", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(args.seed)
    n, k, t = args.agents, args.modes, args.steps
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")

    # ---- single-agent -----------------------------------------------------------------------
    gt = torch.cumsum(torch.randn(n, t, 2, generator=g) * 0.5, dim=1)
    pred = gt[:, None] + torch.cumsum(torch.randn(n, k, t, 2, generator=g) * 0.2, dim=2)
    prob = torch.softmax(torch.randn(n, k, generator=g), dim=1)
    t_ours, b_ours, ours = timed(
        lambda: displacement_metrics(pred, gt, prob, k=(6, 1)), args.repeats
    )
    t_k6, b_k6, _ = timed(lambda: displacement_metrics(pred, gt, prob, k=6), args.repeats)
    m = min(args.loop_agents, n)
    sub = [x[:m].numpy() for x in (pred, gt, prob)]
    t0 = time.perf_counter()
    ref = av2_single_agent_loop(*sub)
    t_loop = (time.perf_counter() - t0) * n / m
    print(f"\nsingle-agent metrics, {n:,} agents x {k} modes x {t} steps, K = 6 and K = 1")
    print(
        f"  trajbench (vectorised, float32)   {t_ours * 1e3:9.1f} ms (fastest {b_ours * 1e3:.1f})"
    )
    print(f"    K = 6 only                      {t_k6 * 1e3:9.1f} ms (fastest {b_k6 * 1e3:.1f})")
    print(f"  av2 per-track loop (extrapolated from {m:,} agents) {t_loop:9.2f} s")
    print(
        f"  speed-up                          {t_loop / t_ours:9.0f}x (fastest run: "
        f"{t_loop / b_ours:.0f}x)"
    )
    print(f"  max |difference| on the loop agents: {max_diff(ours, ref, m):.2e} (float32)")

    # ---- multi-world ------------------------------------------------------------------------
    s, a = args.scenarios, args.actors
    wgt = torch.cumsum(torch.randn(s, a, t, 2, generator=g) * 0.5, dim=2)
    wgt += torch.rand(s, a, 1, 2, generator=g) * 30.0
    wpred = wgt[:, :, None] + torch.cumsum(torch.randn(s, a, k, t, 2, generator=g) * 0.2, dim=3)
    wprob = torch.softmax(torch.randn(s, k, generator=g), dim=1)
    scored = torch.ones(s, a, dtype=torch.bool)
    t_world, b_world, wours = timed(lambda: world_metrics(wpred, wgt, wprob, scored), args.repeats)
    ms = min(args.loop_scenarios, s)
    wsub = [x[:ms].double().numpy() for x in (wpred, wgt, wprob)]
    t0 = time.perf_counter()
    wref = av2_world_loop(*wsub)
    t_wloop = (time.perf_counter() - t0) * s / ms
    print(f"\nmulti-world metrics, {s:,} scenarios x {a} actors x {k} worlds x {t} steps")
    print(
        f"  trajbench world_metrics (float32) {t_world * 1e3:9.1f} ms (fastest {b_world * 1e3:.1f})"
    )
    print(f"  av2 compute_world_* loop (extrapolated from {ms:,} scenarios) {t_wloop:9.2f} s")
    print(
        f"  speed-up                          {t_wloop / t_world:9.0f}x (fastest run: "
        f"{t_wloop / b_world:.0f}x)"
    )
    print(f"  max |difference| on the loop scenarios: {max_diff(wours, wref, ms):.2e} (float32)")

    # ---- reduction --------------------------------------------------------------------------
    per_agent = {key[: -len("_k6")]: v for key, v in ours.items() if key.endswith("_k6")}
    groups = {
        "object_type": np.array(["vehicle", "pedestrian", "cyclist", "bus"])[np.arange(n) % 4],
        "category": np.array(["focal", "scored"])[np.arange(n) % 2],
        "difficulty": np.arange(n) % 5,
    }
    t_acc, _, _ = timed(lambda: MetricAccumulator().update(per_agent, groups), args.repeats)
    print(f"\nMetricAccumulator.update, {n:,} agents x {len(per_agent)} metrics x 3 groupings")
    print(f"  {t_acc * 1e3:9.1f} ms (exact sums)")


if __name__ == "__main__":
    main()
