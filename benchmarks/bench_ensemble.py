"""Benchmark of the K-means ensemble: ``python benchmarks/bench_ensemble.py --agents 40000``.

Synthetic multi-seed forecasts (``--models`` x ``--modes`` per agent, ``--steps`` future steps,
city-frame coordinates, float32) are ensembled into k = 6 modes by
``trajbench.ensemble.kmeans_ensemble`` (batched, endpoint features; the timing covers the whole
call: clustering and merging the full trajectories) with both inits, and by scikit-learn's
``KMeans`` run agent by agent on the endpoints with ``sample_weight=probs`` (clustering only):

- ``same init``: ``init=`` the reference endpoints of ours (model 0), ``n_init=1``: the same Lloyd
  problem, compared with ours ``init="reference"``;
- ``default``: scikit-learn's defaults (greedy k-means++, ``n_init="auto"``, i.e. one run,
  ``random_state=0``), compared with ours ``init="kmeans++"``.

scikit-learn runs on the first ``--sklearn-agents`` agents only and its time is extrapolated
linearly to all agents (per-agent calls are independent, so the cost is linear). Both sides
report the best of ``--repeats`` runs (shared machines are noisy). Inertia is
sum_i p_i ||endpoint_i - centre||^2 per agent, averaged over the same subset for both. Targets:
speed ratio >= 20x, mean inertia of ours <= scikit-learn's x 1.01.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from trajbench.ensemble import kmeans_ensemble


def synth_forecasts(agents: int, models: int, modes: int, steps: int, seed: int = 0):
    """Pooled forecasts ``[N, M*K, T, 2]`` and probabilities ``[N, M*K]`` (float32, city frame).

    Each agent has 10 candidate manoeuvres (constant speed and yaw rate from its own heading);
    each model predicts ``modes`` of them, the likelier ones more often, with its own noise
    growing along the horizon, and softmax probabilities that favour the likely manoeuvres.
    """
    rng = np.random.default_rng(seed)
    n_cand = 10
    origin = rng.uniform(0.0, 5000.0, (agents, 1, 1, 2))
    heading = rng.uniform(-np.pi, np.pi, (agents, 1, 1))
    speed = rng.uniform(2.0, 15.0, (agents, n_cand, 1)) * rng.uniform(0.7, 1.3, (agents, 1, 1))
    yaw_rate = rng.normal(0.0, 0.15, (agents, n_cand, 1))
    likelihood = rng.dirichlet(np.full(n_cand, 0.7), agents)  # [N, C]
    dt = 0.1 * np.arange(1, steps + 1)  # [T]
    yaw = heading + yaw_rate * dt
    step = np.stack([np.cos(yaw), np.sin(yaw)], -1) * (speed * 0.1)[..., None]
    cand = np.cumsum(step, axis=2)  # [N, C, T, 2] relative to the agent

    # Each model draws `modes` distinct candidates by likelihood (Gumbel top-k).
    gumbel = rng.gumbel(size=(agents, models, n_cand)) + np.log(likelihood + 1e-9)[:, None]
    picks = np.argsort(-gumbel, axis=2)[:, :, :modes]  # [N, M, K]
    rows = np.arange(agents)[:, None, None]
    trajs = cand[rows, picks]  # [N, M, K, T, 2]
    noise = rng.normal(0.0, 0.4, (agents, models, modes, 1, 2)) * np.sqrt(dt / dt[-1])[:, None]
    noise += rng.normal(0.0, 0.6, (agents, models, modes, 1, 2)) * (dt / dt[-1])[:, None]
    trajs = trajs + noise + origin[:, None]
    logits = np.log(likelihood[rows, picks] + 1e-3) + rng.normal(0.0, 0.5, picks.shape)
    probs = np.exp(logits - logits.max(2, keepdims=True))
    probs /= probs.sum(2, keepdims=True)
    p = models * modes
    return (
        torch.from_numpy(trajs.reshape(agents, p, steps, 2).astype(np.float32)),
        torch.from_numpy(probs.reshape(agents, p).astype(np.float32)),
    )


def sklearn_per_agent(points: np.ndarray, weights: np.ndarray, k: int, init: np.ndarray | None):
    """scikit-learn ``KMeans`` agent by agent: (seconds, inertia [n])."""
    from sklearn.cluster import KMeans

    inertia = np.empty(len(points))
    t0 = time.perf_counter()
    for i in range(len(points)):
        if init is None:
            km = KMeans(n_clusters=k, random_state=0)
        else:
            km = KMeans(n_clusters=k, init=init[i], n_init=1)
        km.fit(points[i], sample_weight=weights[i])
        inertia[i] = km.inertia_
    return time.perf_counter() - t0, inertia


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=40_000)
    parser.add_argument("--models", type=int, default=5)
    parser.add_argument("--modes", type=int, default=6)
    parser.add_argument("--steps", type=int, default=30, help="30 (AV1) or 60 (AV2)")
    parser.add_argument("--sklearn-agents", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    k = 6

    trajs, probs = synth_forecasts(args.agents, args.models, args.modes, args.steps, args.seed)
    print(
        f"{args.agents} agents x {args.models} models x {args.modes} modes, T = {args.steps}, "
        f"k = {k}; torch {torch.__version__} with {torch.get_num_threads()} thread(s) on "
        f"{os.cpu_count()} CPU(s)"
    )
    ours = {}
    for init in ("reference", "kmeans++"):
        best = float("inf")
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            _, _, info = kmeans_ensemble(
                trajs, probs, k, num_models=args.models, init=init, return_info=True
            )
            best = min(best, time.perf_counter() - t0)
        ours[init] = (best, info)
        iters = info.iterations.double()
        print(
            f"ours, init={init}: {best:.3f} s for {args.agents} agents "
            f"({1e6 * best / args.agents:.1f} us/agent); iterations "
            f"mean {iters.mean():.2f}, max {int(iters.max())}; all converged: "
            f"{bool(info.converged.all())}; mean inertia {info.inertia.mean():.4f}"
        )

    n = min(args.sklearn_agents, args.agents)
    points = trajs[:n, :, -1, :].double().numpy()
    weights = probs[:n].double().numpy()
    # ours' reference init: model 0's endpoints (its k most probable if K > k; here K = k).
    settings = [("default (greedy k-means++, n_init='auto')", None, "kmeans++")]
    if args.modes == k:
        settings.insert(0, ("same init as ours, n_init=1", points[:, :k], "reference"))
    for name, init_points, ours_init in settings:
        runs = [sklearn_per_agent(points, weights, k, init_points) for _ in range(args.repeats)]
        secs, inertia = min(r[0] for r in runs), runs[0][1]
        extrapolated = secs * args.agents / n
        ours_s, info = ours[ours_init]
        mine = info.inertia[:n].numpy()
        tie = np.abs(mine - inertia) <= 1e-9 * np.maximum(1.0, inertia)
        print(
            f"sklearn {name}: {secs:.2f} s for {n} agents, {extrapolated:.1f} s extrapolated "
            f"linearly to {args.agents}; against ours init={ours_init}: speed ratio "
            f"{extrapolated / ours_s:.0f}x, mean inertia ours {mine.mean():.4f} vs sklearn "
            f"{inertia.mean():.4f} (ours / sklearn = {mine.mean() / inertia.mean():.4f}); "
            f"ours lower / equal / higher on {(~tie & (mine < inertia)).sum()} / {tie.sum()} / "
            f"{(~tie & (mine > inertia)).sum()} agents"
        )


if __name__ == "__main__":
    main()
