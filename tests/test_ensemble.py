"""Tests of the K-means ensemble (trajbench.ensemble): planted clusters, invariances, degenerate
inputs, the empty-cluster rule, the multi-world variant and inertia against scikit-learn."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajbench import ensemble
from trajbench.ensemble import kmeans_ensemble, kmeans_ensemble_worlds

INITS = ("reference", "kmeans++")


def arcs(endpoints: torch.Tensor, steps: int) -> torch.Tensor:
    """Curved trajectories ``[..., T, 2]`` from the origin to ``endpoints [..., 2]``."""
    s = torch.linspace(0.0, 1.0, steps + 1, dtype=endpoints.dtype)[1:, None]
    bend = torch.stack([-endpoints[..., 1], endpoints[..., 0]], -1)[..., None, :] * 0.1
    return endpoints[..., None, :] * s + bend * (s * (1 - s))


def forecasts(agents: int, models: int = 5, modes: int = 6, steps: int = 30, seed: int = 0):
    """Realistic pooled forecasts: each model predicts ``modes`` of 10 candidate manoeuvres with
    its own noise and softmax probabilities. float64, ``[N, M*K, T, 2]`` and ``[N, M*K]``."""
    g = torch.Generator().manual_seed(seed)
    cand = torch.randn(agents, 10, 2, generator=g, dtype=torch.float64) * 15.0
    picks = torch.rand(agents, models, 10, generator=g).argsort(2)[..., :modes]
    ends = cand[torch.arange(agents)[:, None, None], picks]
    ends = ends + 0.8 * torch.randn(ends.shape, generator=g, dtype=torch.float64)
    logits = torch.randn(agents, models, modes, generator=g, dtype=torch.float64)
    p = models * modes
    trajs = arcs(ends, steps).reshape(agents, p, steps, 2)
    return trajs, torch.softmax(logits, -1).reshape(agents, p)


def planted(agents: int = 40, models: int = 5, sigma: float = 0.05, steps: int = 30, seed: int = 1):
    """Every model predicts noisy versions of the same 6 modes (shuffled), with the planted
    weights as probabilities. Returns trajs, probs, true trajectories [N, 6, T, 2], weights."""
    g = torch.Generator().manual_seed(seed)
    angles = torch.arange(6, dtype=torch.float64) * (torch.pi / 3) + torch.rand(
        agents, 1, generator=g
    )
    radius = 20.0 + 10.0 * torch.rand(agents, 6, generator=g, dtype=torch.float64)
    true_ends = torch.stack([radius * angles.cos(), radius * angles.sin()], -1)
    true = arcs(true_ends, steps) + 1000.0 * torch.randn(agents, 1, 1, 2, generator=g).double()
    weights = torch.softmax(torch.randn(agents, 6, generator=g, dtype=torch.float64) * 0.8, -1)
    order = torch.rand(agents, models, 6, generator=g).argsort(2)  # each model shuffles its modes
    rows = torch.arange(agents)[:, None, None]
    noise = sigma * torch.randn(agents, models, 6, steps, 2, generator=g, dtype=torch.float64)
    trajs = (true[rows, order] + noise).reshape(agents, models * 6, steps, 2)
    probs = weights[rows, order].reshape(agents, models * 6)
    return trajs, probs, true, weights


def match(out: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """For each output mode, the index of the nearest true mode (by endpoint)."""
    return torch.cdist(out[..., -1, :], true[..., -1, :]).argmin(-1)


@pytest.mark.parametrize("init", INITS)
@pytest.mark.parametrize("features", ["endpoint", "trajectory", (9, 19, 29)])
def test_recovers_planted_clusters(init, features):
    trajs, probs, true, weights = planted()
    out, p, info = kmeans_ensemble(trajs, probs, init=init, features=features, return_info=True)
    idx = match(out, true)
    assert (idx.sort(1).values == torch.arange(6)).all()  # every planted mode exactly once
    rows = torch.arange(len(idx))[:, None]
    # Mean of 5 noisy copies (sigma = 0.05 per coordinate): within 8 standard errors everywhere.
    assert (out - true[rows, idx]).abs().max() < 8 * 0.05 / 5**0.5
    torch.testing.assert_close(p, weights[rows, idx], rtol=0, atol=1e-12)
    torch.testing.assert_close(p, weights.sort(1, descending=True).values, rtol=0, atol=1e-12)
    assert info.converged.all() and (info.iterations <= 3).all()


@pytest.mark.parametrize("init", INITS)
def test_invariant_to_model_order(init):
    trajs, probs = forecasts(60, seed=3)
    perm = torch.tensor([3, 0, 4, 1, 2])  # new block b holds old model perm[b]
    pooled = (perm[:, None] * 6 + torch.arange(6)).reshape(-1)
    ref_new = int((perm == 2).nonzero())  # the reference model (old index 2) after permuting
    a = kmeans_ensemble(trajs, probs, init=init, reference_model=2, return_info=True)
    b = kmeans_ensemble(
        trajs[:, pooled], probs[:, pooled], init=init, reference_model=ref_new, return_info=True
    )
    torch.testing.assert_close(b[0], a[0], rtol=0, atol=1e-9)
    torch.testing.assert_close(b[1], a[1], rtol=0, atol=1e-12)
    assert torch.equal(b[2].labels, a[2].labels[:, pooled])
    torch.testing.assert_close(b[2].inertia, a[2].inertia)


@pytest.mark.parametrize("init", INITS)
def test_probabilities_sum_to_one_sorted_and_consistent(init):
    trajs, probs = forecasts(200, seed=4)
    probs = probs.clone()
    probs[:50, 3] = 0.0  # zero-probability modes; the model's others renormalised
    probs[:50, :6] /= probs[:50, :6].sum(1, keepdim=True)
    out, p, info = kmeans_ensemble(trajs.float(), probs.float(), init=init, return_info=True)
    assert out.shape == (200, 6, 30, 2) and p.shape == (200, 6) and p.dtype == torch.float32
    torch.testing.assert_close(p.sum(1), torch.ones(200), rtol=0, atol=1e-6)
    assert (p[:, :-1] >= p[:, 1:]).all()
    # Probability = summed weight / M; trajectory = weighted mean of the members.
    onehot = torch.nn.functional.one_hot(info.labels, 6).double() * probs[..., None]
    torch.testing.assert_close(p.double(), onehot.sum(1) / 5, rtol=0, atol=1e-6)
    total = onehot.sum(1)
    mean = torch.einsum("npk,nptd->nktd", onehot, trajs) / total[..., None, None].clamp_min(1e-300)
    has = total > 0  # clusters of zero-probability modes only: their (equal-weight) mean
    torch.testing.assert_close(out.double()[has], mean[has], rtol=0, atol=1e-4)


@pytest.mark.parametrize("init", INITS)
@pytest.mark.parametrize("models", [1, 3])
def test_equal_models_ensemble_to_themselves(init, models):
    g = torch.Generator().manual_seed(5)
    one = arcs(torch.randn(30, 6, 2, generator=g, dtype=torch.float64) * 20.0, 30)
    one = one + 3000.0  # city-frame magnitudes
    one_p = torch.softmax(torch.randn(30, 6, generator=g, dtype=torch.float64), -1)
    if init == "reference":  # ties keep the mode order (k-means++: the draw order)
        one_p[0] = torch.tensor([0.3, 0.1, 0.3, 0.1, 0.1, 0.1], dtype=torch.float64)
    out, p = kmeans_ensemble(one.repeat(1, models, 1, 1), one_p.repeat(1, models), init=init)
    order = torch.sort(one_p, dim=1, descending=True, stable=True).indices
    torch.testing.assert_close(p, one_p.gather(1, order), rtol=0, atol=1e-15)
    torch.testing.assert_close(out, one[torch.arange(30)[:, None], order], rtol=0, atol=1e-9)


def test_single_model_float32_keeps_modes():
    trajs, probs = forecasts(50, models=1, seed=6)
    t32 = (trajs + 4000.0).float()
    out, p = kmeans_ensemble(t32, probs.float())
    order = torch.sort(probs.float(), dim=1, descending=True, stable=True).indices
    torch.testing.assert_close(out, t32[torch.arange(50)[:, None], order], rtol=0, atol=1e-3)
    torch.testing.assert_close(p, probs.float().gather(1, order), rtol=0, atol=1e-7)


@pytest.mark.parametrize("init", INITS)
@pytest.mark.parametrize("features", ["endpoint", "trajectory"])
def test_batched_equals_agent_by_agent(init, features, monkeypatch):
    trajs, probs = forecasts(25, seed=7)
    kw = dict(init=init, features=features, return_info=True)
    batched = kmeans_ensemble(trajs, probs, **kw)
    monkeypatch.setattr(ensemble, "_CHUNK_ELEMENTS", 1)  # one agent per chunk, everywhere
    chunked = kmeans_ensemble(trajs, probs, **kw)
    monkeypatch.undo()
    singles = [kmeans_ensemble(trajs[i : i + 1], probs[i : i + 1], **kw) for i in range(25)]
    for other in (
        chunked,
        [torch.cat(parts) for parts in zip(*[s[:2] for s in singles], strict=True)],
    ):
        torch.testing.assert_close(other[0], batched[0], rtol=0, atol=1e-9)
        torch.testing.assert_close(other[1], batched[1], rtol=0, atol=1e-12)
    labels = torch.cat([s[2].labels for s in singles])
    assert torch.equal(labels, batched[2].labels) and torch.equal(chunked[2].labels, labels)
    iters = torch.cat([s[2].iterations for s in singles])
    assert torch.equal(iters, batched[2].iterations)


def test_fill_empty_rule():
    # Cluster 1 is empty; cluster 0 has points 0-2, cluster 2 has 3-4, cluster 3 holds point 5.
    labels = torch.tensor([[0, 0, 0, 2, 2, 3]])
    dist = torch.tensor([[1.0, 4.0, 2.0, 9.0, 0.5, 100.0]])
    w = torch.tensor([[0.3, 0.2, 0.4, 0.05, 0.9, 1.0]])
    # w * d: 0.3, 0.8, 0.8, 0.45, 0.45, (100: alone in its cluster, not a donor).
    # Tie 0.8 between points 1 and 2 -> larger weight: point 2.
    ensemble._fill_empty(labels, dist, w, 4)
    assert labels.tolist() == [[0, 0, 1, 2, 2, 3]]
    # Two empty clusters (1 and 3): filled in order with the best, then the next best donor.
    labels = torch.tensor([[0, 0, 0, 2, 2, 2]])
    dist = torch.tensor([[1.0, 5.0, 2.0, 3.0, 0.0, 1.0]])
    w = torch.ones(1, 6)
    ensemble._fill_empty(labels, dist, w, 4)
    assert labels.tolist() == [[0, 1, 0, 3, 2, 2]]


def test_empty_cluster_reseeded_with_costliest_point():
    # Reference model 0 predicts one endpoint twice, so its second centre starts empty. Model 1
    # agrees on four modes and adds a far outlier F (p = 0.3) and a nearer point G (p = 0.35).
    ref = torch.tensor([[0, 0], [0, 0], [10, 0], [0, 10], [-10, 0], [0, -10]], dtype=torch.float64)
    other = ref.clone()
    other[0] = torch.tensor([40.0, 40.0])  # F: weighted cost 0.3 * ~3200
    other[1] = torch.tensor([3.0, 0.0])  # G: weighted cost 0.35 * ~9
    ends = torch.cat([ref, other])[None]
    probs = torch.tensor([[0.2, 0.1, 0.2, 0.2, 0.2, 0.1, 0.3, 0.35, 0.1, 0.1, 0.1, 0.05]])
    out, p, info = kmeans_ensemble(arcs(ends, 30), probs, return_info=True)
    by_end = {
        tuple(e.round(decimals=6).tolist()): float(q)
        for e, q in zip(out[0, :, -1], p[0], strict=True)
    }
    assert by_end[(40.0, 40.0)] == pytest.approx(0.3 / 2)  # F re-seeded the empty cluster
    assert info.labels[0, 6] not in info.labels[0, [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11]]
    assert p.sum().item() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("init", INITS)
def test_fewer_distinct_points_than_k(init):
    trajs = arcs(torch.tensor([[[5.0, 1.0]] * 15 + [[-3.0, 2.0]] * 15], dtype=torch.float64), 30)
    probs = torch.full((1, 30), 1 / 6, dtype=torch.float64)
    out, p = kmeans_ensemble(trajs, probs, init=init)
    assert out.shape == (1, 6, 30, 2) and torch.isfinite(out).all()
    assert p.sum().item() == pytest.approx(1.0, abs=1e-12) and (p > 0).all()
    ends = {tuple(e.tolist()) for e in out[0, :, -1].round(decimals=9)}
    assert ends == {(5.0, 1.0), (-3.0, 2.0)}


def test_zero_probability_modes():
    trajs, probs = forecasts(1, models=1, seed=8)
    probs = torch.tensor([[0.5, 0.0, 0.2, 0.0, 0.3, 0.0]], dtype=torch.float64)
    out, p = kmeans_ensemble(trajs, probs)
    torch.testing.assert_close(p[0], torch.tensor([0.5, 0.3, 0.2, 0, 0, 0]).double())
    torch.testing.assert_close(out[0], trajs[0, [0, 4, 2, 1, 3, 5]])
    # An all-zero agent is treated as uniform (each mode 1/6), M given explicitly.
    out, p = kmeans_ensemble(trajs, torch.zeros(1, 6), num_models=1)
    torch.testing.assert_close(p, torch.full((1, 6), 1 / 6))


def test_reference_model_with_more_modes_than_k():
    # K = 8 modes per model, k = 6: the reference init uses model 1's 6 most probable modes.
    trajs, probs = forecasts(20, models=2, modes=8, seed=13)
    out, p, info = kmeans_ensemble(trajs, probs, init="reference", reference_model=1,
                                   return_info=True)
    assert out.shape == (20, 6, 30, 2) and info.converged.all()
    torch.testing.assert_close(p.sum(1), torch.ones(20, dtype=torch.float64))
    _, _, one = kmeans_ensemble(trajs, probs, init="reference", reference_model=1, max_iter=1,
                                return_info=True)
    seeds = probs[:, 8:].argsort(1)[:, 2:] + 8  # model 1's 6 most probable modes
    # After one step, each seed sits in its own cluster (the seeds are distinct points).
    assert (one.labels.gather(1, seeds).sort(1).values == torch.arange(6)).all()


def test_translation_and_numpy():
    trajs, probs = forecasts(30, seed=9)
    out, p = kmeans_ensemble(trajs, probs, init="reference")
    shifted = (trajs + torch.tensor([4521.25, -1875.5], dtype=torch.float64)).numpy()
    out_s, p_s = kmeans_ensemble(shifted, probs.numpy(), init="reference")
    assert isinstance(out_s, np.ndarray) and out_s.dtype == np.float64
    np.testing.assert_allclose(out_s - [4521.25, -1875.5], out.numpy(), atol=1e-9)
    np.testing.assert_allclose(p_s, p.numpy(), atol=1e-12)


def test_iteration_limit_and_tolerance():
    trajs, probs = forecasts(100, seed=10)
    _, _, full = kmeans_ensemble(trajs, probs, init="kmeans++", return_info=True)
    assert full.converged.all() and full.iterations.max() > 1
    _, _, one = kmeans_ensemble(trajs, probs, init="kmeans++", max_iter=1, return_info=True)
    assert (one.iterations == 1).all()
    assert torch.equal(one.converged, full.iterations == 1)
    _, _, loose = kmeans_ensemble(trajs, probs, init="kmeans++", tol=1e6, return_info=True)
    assert (loose.iterations == 1).all() and loose.converged.all()


def test_input_errors():
    trajs, probs = forecasts(3)
    with pytest.raises(ValueError, match="expected"):
        kmeans_ensemble(trajs[:, :, :, 0], probs)
    with pytest.raises(ValueError, match="non-negative"):
        kmeans_ensemble(trajs, -probs)
    with pytest.raises(ValueError, match="k must be"):
        kmeans_ensemble(trajs, probs, k=31)
    with pytest.raises(ValueError, match="cannot infer"):
        kmeans_ensemble(trajs, probs * 0.9, init="reference")
    with pytest.raises(ValueError, match="K = 6 >= k = 7"):
        kmeans_ensemble(trajs, probs, init="reference", k=7)
    with pytest.raises(ValueError, match="reference_model"):
        kmeans_ensemble(trajs, probs, init="reference", reference_model=5)
    with pytest.raises(ValueError, match="features must be"):
        kmeans_ensemble(trajs, probs, features="endpoints")
    with pytest.raises(ValueError, match="out of range"):
        kmeans_ensemble(trajs, probs, features=(30,))
    with pytest.raises(ValueError, match="finite"):
        kmeans_ensemble(trajs.index_fill(3, torch.tensor([0]), float("nan")), probs)
    out, p = kmeans_ensemble(trajs[:0], probs[:0])
    assert out.shape == (0, 6, 30, 2) and p.shape == (0, 6)
    with pytest.raises(ValueError, match="num_models = 4"):
        kmeans_ensemble(trajs, probs, num_models=4, init="kmeans++")
    # k-means++ needs no M: probabilities that do not sum to M are renormalised.
    out, p = kmeans_ensemble(trajs, probs * 0.9, k=7, init="kmeans++")
    assert p.shape == (3, 7) and p.sum(1).allclose(torch.ones(3).double())


def worlds_case(scenarios: int = 20, models: int = 5, sigma: float = 0.1, seed: int = 11):
    """Six joint worlds of two scored actors whose per-actor endpoints repeat (3 values each,
    paired so that all six pairs differ), plus an unscored padded actor full of NaN."""
    g = torch.Generator().manual_seed(seed)
    xs = torch.tensor([0, 0, 1, 1, 2, 2]) * 12.0
    ys = torch.tensor([0, 1, 1, 2, 2, 0]) * 12.0
    a0 = torch.stack([xs, torch.full((6,), 30.0)], -1).double()  # actor 0: 3 distinct endpoints
    a1 = torch.stack([torch.full((6,), -30.0), ys], -1).double()  # actor 1: 3 distinct endpoints
    true = torch.stack([a0, a1])  # [A=2, 6, 2]
    weights = torch.softmax(torch.randn(scenarios, 6, generator=g, dtype=torch.float64), -1)
    order = torch.rand(scenarios, models, 6, generator=g).argsort(2).reshape(scenarios, -1)
    ends = true[:, order].permute(1, 0, 2, 3)  # [S, 2, P, 2]
    ends = ends + sigma * torch.randn(ends.shape, generator=g, dtype=torch.float64)
    trajs = torch.cat([arcs(ends, 60), torch.full((scenarios, 1, models * 6, 60, 2), torch.nan)], 1)
    scored = torch.tensor([[True, True, False]]).repeat(scenarios, 1)
    probs = weights.gather(1, order)
    return trajs, probs, scored, true, weights


def test_worlds_keep_joint_consistency():
    trajs, probs, scored, true, weights = worlds_case()
    out, p = kmeans_ensemble_worlds(trajs, probs, scored)
    assert out.shape == (20, 3, 6, 60, 2) and p.shape == (20, 6)
    joint = out[:, :2, :, -1].permute(0, 2, 1, 3).reshape(20, 6, 4)  # [S, k, actor0 xy + actor1 xy]
    planted_joint = true.permute(1, 0, 2).reshape(6, 4)
    dist = torch.cdist(joint, planted_joint[None].expand(20, -1, -1))
    idx = dist.argmin(2)
    assert (idx.sort(1).values == torch.arange(6)).all()  # each planted world exactly once
    assert dist.min(2).values.max() < 0.3  # mean of 5 noisy copies, sigma 0.1 per coordinate
    torch.testing.assert_close(p, weights.gather(1, idx), rtol=0, atol=1e-12)
    assert torch.isnan(out[:, 2]).all()  # the padded actor is averaged (NaN in, NaN out)

    # Per-agent clustering then pairing modes by rank mixes the worlds.
    mixed = 0
    for s in range(20):
        per_actor = [
            kmeans_ensemble(trajs[s, a][None], probs[s][None])[0][0, :, -1] for a in (0, 1)
        ]
        pairs = torch.cat(per_actor, -1)  # [6, 4]
        mixed += int((torch.cdist(pairs, planted_joint).min(1).values > 1.0).any())
    assert mixed >= 10


def test_worlds_ignore_unscored_actors_and_match_single_actor():
    trajs, probs, scored, _, _ = worlds_case(scenarios=8)
    a = kmeans_ensemble_worlds(trajs, probs, scored, init="kmeans++", return_info=True)
    b = kmeans_ensemble_worlds(
        trajs[:, :2], probs, scored[:, :2], init="kmeans++", return_info=True
    )
    torch.testing.assert_close(a[0][:, :2], b[0])
    assert torch.equal(a[2].labels, b[2].labels)
    # One scored actor: the same result as the per-agent function.
    one = scored.clone()
    one[:, 1] = False
    w_out, w_p = kmeans_ensemble_worlds(trajs, probs, one)
    s_out, s_p = kmeans_ensemble(trajs[:, 0], probs)
    torch.testing.assert_close(w_out[:, 0], s_out)
    torch.testing.assert_close(w_p, s_p)


def test_inertia_against_sklearn():
    cluster = pytest.importorskip("sklearn.cluster")
    trajs, probs = forecasts(300, seed=12)
    ends, w = trajs[:, :, -1].numpy(), probs.numpy()
    _, _, ref = kmeans_ensemble(trajs, probs, init="reference", return_info=True)
    _, _, pp = kmeans_ensemble(trajs, probs, init="kmeans++", return_info=True)
    same_init = np.empty(300)
    default = np.empty(300)
    for i in range(300):
        km = cluster.KMeans(6, init=ends[i, :6], n_init=1).fit(ends[i], sample_weight=w[i])
        same_init[i] = km.inertia_
        default[i] = cluster.KMeans(6, random_state=0).fit(ends[i], sample_weight=w[i]).inertia_
    # The same Lloyd problem as scikit-learn from the same start.
    assert ref.inertia.mean().item() <= same_init.mean() * 1.01
    np.testing.assert_allclose(ref.inertia.numpy(), same_init, rtol=1e-6, atol=1e-9)
    # Greedy k-means++ against scikit-learn's default (greedy k-means++, one run).
    assert pp.inertia.mean().item() <= default.mean() * 1.01
