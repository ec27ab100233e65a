"""Multi-seed ensembling by probability-weighted K-means (reference spec, section 8).

The forecasts of M models with K modes each are pooled per agent into P = M*K candidates with
their probabilities p_i, clustered into k groups, and every group becomes one output mode: the
p-weighted mean of its members' full trajectories, with probability sum(p_i in group) / M.

Frames: coordinates may be in any frame that all models share; the prediction store holds the
city frame, and that is what the ensemble is meant to read. Features are centred per agent and
clustered in float64; the merge runs in the input dtype relative to a per-agent anchor point, so
large city coordinates lose no precision beyond the output dtype's own rounding.

Algorithm, all agents at once (tensors [N, P, D], in chunks of agents that keep the largest
temporary near 2^21 elements; agents never interact, so chunking never changes a result):

- **Features** (``features=``): ``"endpoint"`` (the last step, D = 2, the default),
  ``"trajectory"`` (all steps flattened, D = 2T) or a sequence of 0-based step indices (e.g.
  ``(9, 19, 29)``), flattened.
- **Weights**: w_i = p_i. A zero-probability mode takes part with weight 1e-12 * the agent's
  largest probability, so that every cluster has a positive weight and a defined mean; it adds
  nothing to the output probabilities (a cluster of only such modes is kept, with probability 0).
  An agent whose probabilities are all zero is treated as if all its modes were equally likely.
- **Init** (deterministic): ``"kmeans++"`` is the default (measured on synthetic forecasts:
  8-11 % lower weighted inertia than scikit-learn's default KMeans, i.e. one greedy k-means++
  run with ``n_init="auto"``; about 8 % higher than ``n_init=10`` at the median; the
  reference-model init is about 1.7x higher); ``"reference"`` starts from the modes of model
  ``reference_model`` (block ``[r*K, (r+1)*K)`` of the pooled axis; if K > k, its k most probable
  modes, kept in mode order). ``"kmeans++"`` is greedy weighted k-means++ on the agent's points
  sorted lexicographically by (features, weight): the first centre is drawn with probability
  ~ w_i, each next one ~ w_i * D_i^2 (D_i: distance to the nearest centre so far); each centre
  takes ``local_trials`` draws (default 2 + int(ln k), as scikit-learn) at the stratified
  quantiles (l + u_l) / L of the cumulative weights and keeps the draw with the lowest weighted
  potential. The uniforms u come once from ``torch.Generator().manual_seed(seed)`` and are shared
  by every agent, so an agent's result depends only on its own points and the seed: not on
  batching, agent order or model order.
- **Lloyd**: assign every point to its nearest centre (ties: lowest cluster index), repair empty
  clusters, move every centre to the weighted mean of its points. An agent stops when no
  assignment changed, or when no centre moved by more than ``tol`` (Euclidean, feature units;
  with ``tol=0`` only a standstill counts), or after ``max_iter`` assignment steps. Converged
  agents leave the batch (per-agent convergence mask), the others keep iterating.
- **Empty clusters**: after each assignment, while an agent has a cluster with no point, its first
  empty cluster takes one point: among points whose cluster holds at least two points, the one with
  the largest weighted squared distance w_i * ||x_i - c_a(i)||^2 to its assigned centre (the point
  that costs the most inertia); ties go to the larger w_i, then to the lower index. The point is
  reassigned to the empty cluster, whose centre then becomes that point. Since P >= k this always
  terminates with every cluster non-empty; with fewer distinct points than k some clusters are
  duplicates (same centre), which is valid.
- **Merge**: cluster trajectory = sum(w_i T_i) / sum(w_i) over its members; cluster probability
  = sum(p_i) / sum_all(p_i), which is sum(p_i) / M when every model's probabilities sum to 1 (the
  reference definition), and sums to 1 (to rounding) even when they do not.
- **Order**: clusters sorted by probability, descending; ties keep the cluster order (the
  reference model's mode order, or the k-means++ draw order).

An ensemble of one model (M = 1, K = k, reference init) returns that model's modes sorted by
probability; M equal models return the model's modes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["EnsembleInfo", "kmeans_ensemble", "kmeans_ensemble_worlds"]

_CHUNK_ELEMENTS = 1 << 21  # elements of the largest temporary per chunk of agents (16 MiB)
_DIRECT_MAX_DIM = 4  # feature dims up to which distances use explicit differences
_ZERO_WEIGHT = 1e-12  # weight of a zero-probability mode, relative to the agent's largest


@dataclass(frozen=True)
class EnsembleInfo:
    """Diagnostics of one ensemble call (one row per agent, or per scenario for worlds).

    ``inertia [N]``: sum_i p_i ||x_i - c_a(i)||^2 in feature units (m^2) with the given
    probabilities, as scikit-learn's ``inertia_`` with ``sample_weight=probs``;
    ``iterations [N]``: assignment steps run; ``converged [N]``: stopped before ``max_iter``;
    ``labels [N, P]``: output cluster (index after sorting) of every pooled mode.
    """

    inertia: Tensor | np.ndarray
    iterations: Tensor | np.ndarray
    converged: Tensor | np.ndarray
    labels: Tensor | np.ndarray


def kmeans_ensemble(
    trajs: Tensor | np.ndarray,
    probs: Tensor | np.ndarray,
    k: int = 6,
    *,
    num_models: int | None = None,
    features: str | Sequence[int] = "endpoint",
    init: str = "kmeans++",
    reference_model: int = 0,
    seed: int = 0,
    local_trials: int | None = None,
    max_iter: int = 100,
    tol: float = 0.0,
    return_info: bool = False,
):
    """Ensemble pooled forecasts ``trajs [N, M*K, T, 2]`` with ``probs [N, M*K]`` into k modes.

    The pooled axis holds model 0's K modes, then model 1's, and so on. Coordinates in any frame
    shared by all models (the city frame of the prediction store). ``num_models``: M, needed by the
    reference init only (to find model r's block); by default inferred as the per-agent probability
    sum (each model's probabilities sum to 1), which must agree to 1e-3 over the agents with a
    positive sum and divide M*K. ``init``: ``"reference"`` (with ``reference_model``) or
    ``"kmeans++"`` (with ``seed`` and ``local_trials``). The module docstring gives the exact
    algorithm. Returns ``(trajs [N, k, T, 2], probs [N, k])``, sorted by probability (descending),
    plus an :class:`EnsembleInfo` when ``return_info``. Numpy in, numpy out; the outputs keep the
    input dtypes (tensors are processed, and returned, on the CPU).
    """
    t, p, as_numpy = _as_tensors(trajs, probs)
    if t.ndim != 4 or t.shape[-1] != 2 or p.shape != t.shape[:2]:
        raise ValueError(f"expected trajs [N, P, T, 2] and probs [N, P], got {t.shape}, {p.shape}")
    n, num_p, steps, _ = t.shape
    anchor = torch.nan_to_num(t[:, 0, -1].double())  # first mode's endpoint
    x = _features(t, features)
    out, prob, info = _ensemble(
        x, t, anchor, p, k, num_models, init, reference_model, seed, local_trials, max_iter, tol
    )
    out = out.reshape(n, k, steps, 2)
    return _finish(out.to(t.dtype), prob.to(p.dtype), info, as_numpy, return_info)


def kmeans_ensemble_worlds(
    trajs: Tensor | np.ndarray,
    probs: Tensor | np.ndarray,
    scored: Tensor | np.ndarray,
    k: int = 6,
    *,
    num_models: int | None = None,
    features: str | Sequence[int] = "endpoint",
    init: str = "kmeans++",
    reference_model: int = 0,
    seed: int = 0,
    local_trials: int | None = None,
    max_iter: int = 100,
    tol: float = 0.0,
    return_info: bool = False,
):
    """AV2 multi-world ensemble: cluster whole worlds, so every output world is one joint forecast.

    ``trajs [S, A, M*K, T, 2]`` (actor a's trajectory in world i), ``probs [S, M*K]`` (one
    probability per world), ``scored [S, A]`` (bool; the focal and scored actors, False for
    padding). The feature of world i is the concatenation over scored actors of their per-actor
    features (``features=`` as in :func:`kmeans_ensemble`; endpoints by default); other actors are
    masked out (their values, even NaN, never reach the clustering). Each output world is the
    weighted mean, per actor, of its member worlds (unscored actors are averaged too), with
    probability as in :func:`kmeans_ensemble`; the options are those of
    :func:`kmeans_ensemble`. Returns ``(trajs [S, A, k, T, 2], probs [S, k])`` (+ info, whose
    inertia sums over the scored actors).
    """
    t, p, as_numpy = _as_tensors(trajs, probs)
    mask = torch.as_tensor(scored, dtype=torch.bool).cpu()
    if t.ndim != 5 or t.shape[-1] != 2 or p.shape != (t.shape[0], t.shape[2]):
        raise ValueError(f"expected trajs [S, A, P, T, 2], probs [S, P]; got {t.shape}, {p.shape}")
    if mask.shape != t.shape[:2]:
        raise ValueError(f"scored must be [S, A] = {tuple(t.shape[:2])}, got {tuple(mask.shape)}")
    s, a, num_p, steps, _ = t.shape
    feats = _features(t.reshape(s * a, num_p, steps, 2), features)
    feats = torch.where(mask.reshape(s * a, 1, 1), feats, 0.0).reshape(s, a, num_p, -1)
    x = feats.permute(0, 2, 1, 3).reshape(s, num_p, -1)
    first = mask.to(torch.uint8).argmax(1)  # first scored actor (0 if none)
    anchor = torch.nan_to_num(t[torch.arange(s), first, 0, -1].double())
    v = t.permute(0, 2, 1, 3, 4)  # [S, P, A, T, 2], a view; _merge copies it chunk by chunk
    out, prob, info = _ensemble(
        x, v, anchor, p, k, num_models, init, reference_model, seed, local_trials, max_iter, tol
    )
    out = out.reshape(s, k, a, steps, 2).permute(0, 2, 1, 3, 4)
    return _finish(out.to(t.dtype), prob.to(p.dtype), info, as_numpy, return_info)


def _as_tensors(trajs, probs) -> tuple[Tensor, Tensor, bool]:
    t, p = torch.as_tensor(trajs).cpu(), torch.as_tensor(probs).cpu()  # runs on the CPU
    t, p = (v if v.is_floating_point() else v.double() for v in (t, p))
    return t, p, isinstance(trajs, np.ndarray)


def _features(t: Tensor, features: str | Sequence[int]) -> Tensor:
    """Cluster features ``[N, P, D]`` (float64) of trajectories ``[N, P, T, 2]``."""
    n, num_p = t.shape[:2]
    if isinstance(features, str):
        if features == "endpoint":
            return t[:, :, -1, :].double()
        if features == "trajectory":
            return t.reshape(n, num_p, -1).double()
        raise ValueError(f"features must be 'endpoint', 'trajectory' or step indices: {features!r}")
    idx = torch.as_tensor(list(features), dtype=torch.long)
    if idx.numel() == 0 or idx.ndim != 1 or (idx >= t.shape[2]).any() or (idx < -t.shape[2]).any():
        raise ValueError(f"step indices {list(features)} out of range for T = {t.shape[2]}")
    return t[:, :, idx, :].reshape(n, num_p, -1).double()


def _finish(out, prob, info, as_numpy, return_info):
    if as_numpy:
        out, prob = out.numpy(), prob.numpy()
        info = EnsembleInfo(*(v.numpy() for v in vars(info).values()))
    return (out, prob, info) if return_info else (out, prob)


def _ensemble(
    x, values, anchor, p, k, num_models, init, reference_model, seed, local_trials, max_iter, tol
):
    """Cluster features ``x [N, P, D]`` and merge ``values [N, P, ..., 2]`` (``anchor [N, 2]``):
    ``(out [N, k, F], probs [N, k], info)``, sorted by probability."""
    n, num_p, dim = x.shape
    if not 1 <= k <= num_p:
        raise ValueError(f"k must be in [1, P = {num_p}], got {k}")
    if max_iter < 1 or tol < 0:
        raise ValueError(f"need max_iter >= 1 and tol >= 0, got {max_iter}, {tol}")
    if init not in ("reference", "kmeans++"):
        raise ValueError(f"init must be 'reference' or 'kmeans++', got {init!r}")
    p64 = p.double()
    if not torch.isfinite(p64).all() or (p64 < 0).any():
        raise ValueError("probabilities must be finite and non-negative")
    if not torch.isfinite(x).all():
        raise ValueError("cluster features (scored trajectories) must be finite")
    if n == 0:
        z = torch.zeros(0, dtype=torch.long)
        info = EnsembleInfo(z.double(), z, z.bool(), z.reshape(0, num_p))
        return values.new_zeros(0, k, math.prod(values.shape[2:])), p.new_zeros(0, k), info
    if init == "reference" or num_models is not None:  # M: only the reference init needs it
        m = _num_models(p64, num_p, num_models)
    p64 = torch.where((p64.sum(1) > 0)[:, None], p64, 1.0)  # all-zero agents: uniform
    w = p64.clamp_min(_ZERO_WEIGHT * p64.amax(1, keepdim=True))
    x = x - x.mean(1, keepdim=True)  # translation-invariant; keeps float64 sums small

    if init == "reference":
        kk = num_p // m
        if not 0 <= reference_model < m:
            raise ValueError(f"reference_model must be in [0, {m}), got {reference_model}")
        if kk < k:
            raise ValueError(f"reference init needs K = {kk} >= k = {k}; use init='kmeans++'")
        block = p64[:, reference_model * kk : (reference_model + 1) * kk]
        top = torch.sort(block, dim=1, descending=True, stable=True).indices[:, :k]
        ref_idx = torch.sort(top, dim=1).values + reference_model * kk  # [N, k], mode order
    else:
        trials = 2 + int(math.log(k)) if local_trials is None else int(local_trials)
        if trials < 1:
            raise ValueError(f"local_trials must be >= 1, got {local_trials}")
        gen = torch.Generator().manual_seed(int(seed))
        uniforms = torch.rand(k, trials, generator=gen, dtype=torch.float64)

    per = num_p * (k * dim if dim <= _DIRECT_MAX_DIM else dim + k)
    chunk = max(1, _CHUNK_ELEMENTS // per)
    labels = torch.empty(n, num_p, dtype=torch.long)
    centres = torch.empty(n, k, dim, dtype=torch.float64)
    iters = torch.empty(n, dtype=torch.long)
    conv = torch.empty(n, dtype=torch.bool)
    for lo in range(0, n, chunk):
        sl = slice(lo, lo + chunk)
        xc, wc = x[sl], w[sl]
        if init == "reference":
            c0 = xc.gather(1, ref_idx[sl, :, None].expand(-1, -1, dim))
        else:
            c0 = _kmeanspp(xc, wc, k, uniforms)
        labels[sl], centres[sl], iters[sl], conv[sl] = _lloyd(xc, wc, c0, max_iter, tol)

    d2 = (x - centres.gather(1, labels[..., None].expand(-1, -1, dim))).pow(2).sum(2)
    inertia = (p64 * d2).sum(1)
    prob = torch.zeros(n, k, dtype=torch.float64).scatter_add_(1, labels, p64)
    prob = prob / prob.sum(1, keepdim=True)
    out = _merge(values, w, labels, k, anchor)
    prob, order = torch.sort(prob, dim=1, descending=True, stable=True)
    out = out.gather(1, order[..., None].expand(-1, -1, out.shape[2]))
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(k).expand(n, k).contiguous())
    info = EnsembleInfo(inertia, iters, conv, rank.gather(1, labels))
    return out, prob, info


def _num_models(p64: Tensor, num_p: int, num_models: int | None) -> int:
    if num_models is not None:
        m = int(num_models)
        if m < 1 or num_p % m:
            raise ValueError(f"num_models = {num_models} must be >= 1 and divide P = {num_p}")
        return m
    totals = p64.sum(1)
    totals = totals[totals > 0]
    m = round(float(totals.mean())) if totals.numel() else 0
    if m < 1 or num_p % m or not torch.allclose(totals, totals.new_tensor(float(m)), rtol=1e-3):
        raise ValueError(
            "cannot infer the number of models from the probability sums (each model's "
            f"probabilities should sum to 1; P = {num_p}): pass num_models="
        )
    return m


def _sqdist(x: Tensor, c: Tensor) -> Tensor:
    """Squared distances ``[n, P, k]`` between points ``[n, P, D]`` and centres ``[n, k, D]``."""
    dim = x.shape[2]
    if dim <= _DIRECT_MAX_DIM:  # one [n, P, k] pass per dimension: no tiny-axis reduction
        d2 = (x[:, :, None, 0] - c[:, None, :, 0]).square_()
        for j in range(1, dim):
            d2 += (x[:, :, None, j] - c[:, None, :, j]).square_()
        return d2
    cross = torch.bmm(x, c.transpose(1, 2))
    d2 = x.square().sum(2, keepdim=True) - 2.0 * cross + c.square().sum(2)[:, None, :]
    return d2.clamp_min_(0.0)


def _lloyd(x: Tensor, w: Tensor, c: Tensor, max_iter: int, tol: float):
    """Weighted Lloyd iterations from centres ``c`` for all agents, with a convergence mask."""
    n, num_p, _ = x.shape
    k = c.shape[1]
    c = c.clone()
    labels = torch.full((n, num_p), -1, dtype=torch.long)
    iters = torch.zeros(n, dtype=torch.long)
    converged = torch.zeros(n, dtype=torch.bool)
    active = torch.arange(n)
    for _ in range(max_iter):
        if active.numel() == 0:
            break
        xa, wa, ca = x[active], w[active], c[active]
        dmin, la = _sqdist(xa, ca).min(2)  # ties: lowest cluster index
        _fill_empty(la, dmin, wa, k)
        wsum = torch.zeros(len(active), k, dtype=wa.dtype).scatter_add_(1, la, wa)
        sums = torch.zeros_like(ca).scatter_add_(1, la[..., None].expand_as(xa), xa * wa[..., None])
        cn = sums / wsum[..., None]
        changed = (la != labels[active]).any(1)
        moved = (cn - ca).square().sum(2).amax(1) > tol * tol
        labels[active], c[active] = la, cn
        iters[active] += 1
        done = ~changed | ~moved
        converged[active[done]] = True
        active = active[~done]
    return labels, c, iters, converged


def _fill_empty(labels: Tensor, dist: Tensor, w: Tensor, k: int) -> None:
    """Give every empty cluster one point, in place (rule in the module docstring).

    ``dist [n, P]``: squared distance of each point to the centre it was assigned to.
    """
    n = labels.shape[0]
    counts = torch.zeros(n, k, dtype=torch.long).scatter_add_(1, labels, torch.ones_like(labels))
    for _ in range(k - 1):  # each pass fills one empty cluster per agent; at most k - 1 are empty
        rows = (counts == 0).any(1).nonzero().squeeze(1)
        if rows.numel() == 0:
            return
        target = (counts[rows] == 0).to(torch.uint8).argmax(1)  # first empty cluster
        lab = labels[rows]
        donor = counts[rows].gather(1, lab) >= 2
        wr = w[rows]
        score = torch.where(donor, wr * dist[rows], -1.0)
        cand = score == score.amax(1, keepdim=True)
        wc = torch.where(cand, wr, -1.0)
        cand &= wc == wc.amax(1, keepdim=True)
        j = cand.to(torch.uint8).argmax(1)  # first candidate
        old = lab.gather(1, j[:, None]).squeeze(1)
        labels[rows, j] = target
        counts[rows, old] -= 1
        counts[rows, target] += 1


def _kmeanspp(x: Tensor, w: Tensor, k: int, uniforms: Tensor) -> Tensor:
    """Greedy weighted k-means++ centres ``[n, k, D]`` on canonically ordered points.

    ``uniforms [k, L]``: trial l of centre j draws at the quantile ``(l + u[j, l]) / L`` of the
    cumulative weights (stratified), and the trial with the lowest weighted potential wins.
    """
    n, num_p, dim = x.shape
    trials = uniforms.shape[1]
    perm = torch.arange(num_p).expand(n, num_p)
    for key in [w] + [x[:, :, d] for d in reversed(range(dim))]:  # lexicographic, stable
        perm = perm.gather(1, torch.sort(key.gather(1, perm), dim=1, stable=True).indices)
    xs, ws = x.gather(1, perm[..., None].expand(-1, -1, dim)), w.gather(1, perm)
    rows = torch.arange(n)
    quantiles = (torch.arange(trials, dtype=x.dtype) + uniforms) / trials  # [k, L]
    centres = torch.empty(n, k, dim, dtype=x.dtype)
    nearest = torch.full((n, num_p), torch.inf, dtype=x.dtype)
    for j in range(k):
        draw = ws if j == 0 else ws * nearest
        draw = torch.where(draw.sum(1, keepdim=True) > 0, draw, ws)  # all points on centres
        cdf = draw.cumsum(1)
        pick = torch.searchsorted(cdf, quantiles[j] * cdf[:, -1:], right=True)
        cand = xs.gather(1, pick.clamp_(max=num_p - 1)[..., None].expand(-1, -1, dim))
        d2 = _sqdist(cand, xs)  # [n, L, P]
        pot = (ws[:, None, :] * torch.minimum(nearest[:, None, :], d2)).sum(2)
        best = pot.argmin(1)  # ties: the earliest trial
        centres[:, j] = cand[rows, best]
        nearest = torch.minimum(nearest, d2[rows, best])
    return centres


def _merge(values: Tensor, w: Tensor, labels: Tensor, k: int, anchor: Tensor) -> Tensor:
    """Weighted mean per cluster of ``values [N, P, ..., 2]`` -> ``[N, k, F]`` (float32 or 64).

    Points are taken relative to a per-agent ``anchor [N, 2]`` (rounded to the values' dtype,
    so the subtraction is exact for nearby points), which keeps float32 city coordinates at
    float32 precision of the local offsets; the anchor is added back in float64.
    """
    n, num_p = labels.shape
    feat = math.prod(values.shape[2:])
    dt = torch.promote_types(values.dtype, torch.float32)  # half precision: float32
    chunk = max(1, _CHUNK_ELEMENTS // max(1, num_p * feat))
    out = torch.empty(n, k, feat, dtype=dt)
    for lo in range(0, n, chunk):
        sl = slice(lo, lo + chunk)
        a = anchor[sl].to(dt)[:, None, None, :]
        v = (values[sl].reshape(a.shape[0], num_p, -1, 2) - a).reshape(-1, num_p, feat)
        onehot = v.new_zeros(v.shape[0], num_p, k).scatter_(
            2, labels[sl, :, None], w[sl, :, None].to(dt)
        )
        mean = torch.bmm(onehot.transpose(1, 2), v) / onehot.sum(1)[..., None]
        mean = mean.reshape(-1, k, feat // 2, 2).double() + a.double()
        out[sl] = mean.reshape(-1, k, feat).to(dt)
    return out
