"""AV2 multi-world metrics, batched over scenarios (reference section 5.2).

Shapes: ``pred [S, A, K, T, 2]`` (S scenarios, A actor slots, K worlds, T steps),
``gt [S, A, T, 2]`` in the same frame, ``prob [S, K]`` (one probability per world and scenario),
``scored [S, A]`` bool (True for the actors that are evaluated: AV2's SCORED and FOCAL tracks;
padded slots are False), optional ``valid [S, A, T]`` bool (ground-truth validity, same rules as
:mod:`trajbench.metrics.errors`; AV2's scored tracks are complete, so it is normally omitted).

World k is mode k of every scored actor. Per scenario, with av2's definitions
(``compute_world_fde``, ``compute_world_ade``, ``compute_world_misses``,
``compute_world_brier_fde``, ``compute_world_collisions``) restricted to the scored actors:

* world FDE_k = mean over scored actors of their FDE in world k; the **best world** k* is the
  first argmin. **Assumption** (the maintainers name k* only for avgMinFDE, actorMR and actorCR):
  the same k* is used for every metric, avgMinADE and avgBrierMinFDE included;
* ``avg_min_fde`` = world FDE_{k*}; ``avg_min_ade`` = world ADE_{k*};
* ``actor_mr`` = fraction of scored actors whose FDE in world k* exceeds ``miss_threshold``;
* ``avg_brier_min_fde`` = mean over scored actors of ``FDE_{k*} + (1 - p_{k*})**2``
  (probabilities as given, av2's ``normalize=False`` default; ``renormalize=True`` divides by
  the per-scenario sum first);
* ``actor_collision_rate`` = fraction of scored actors that, in world k*, come closer than
  ``collision_threshold`` (1.0 m, strict ``<``) to any *other scored* actor's prediction *at the
  same step*, over all T predicted steps (ground truth plays no part).

Extra keys: ``best_world`` (long ``[S]``) and ``num_scored`` (``[S]``, so that actorMR can also be
pooled over actors: ``sum(actor_mr * num_scored) / sum(num_scored)``). Scenarios without a scored
actor get NaN metrics and ``best_world`` 0.
"""

from __future__ import annotations

import torch
from torch import Tensor

from trajbench.metrics.errors import _common_float, ade_fde_per_mode
from trajbench.metrics.modes import check_prob

#: av2's collision threshold (m).
COLLISION_THRESHOLD = 1.0
#: Pairwise distances evaluated per chunk in :func:`world_collisions`.
_CHUNK_PAIRS = 1 << 21


def _check(pred: Tensor, gt: Tensor, scored: Tensor, valid: Tensor | None) -> None:
    if pred.ndim != 5 or pred.shape[-1] != 2:
        raise ValueError(f"pred must be [S, A, K, T, 2], got {tuple(pred.shape)}")
    s, a, _, t, _ = pred.shape
    if tuple(gt.shape) != (s, a, t, 2):
        raise ValueError(f"gt must be [S, A, T, 2] = {(s, a, t, 2)}, got {tuple(gt.shape)}")
    if tuple(scored.shape) != (s, a) or scored.dtype != torch.bool:
        raise ValueError(f"scored must be a bool [S, A] = {(s, a)} tensor")
    if valid is not None and (tuple(valid.shape) != (s, a, t) or valid.dtype != torch.bool):
        raise ValueError(f"valid must be a bool [S, A, T] = {(s, a, t)} tensor")


@torch.no_grad()
def world_collisions(
    pred: Tensor, scored: Tensor, collision_threshold: float = COLLISION_THRESHOLD
) -> Tensor:
    """``[S, A, K]`` bool: actor a collides with another scored actor in world k.

    Args:
        pred: ``[S, A, K, T, 2]`` predictions.
        scored: ``[S, A]`` bool; only scored actors collide, and only with each other.
        collision_threshold: distance (m) below which two predictions at the same step collide.

    Returns:
        False for unscored slots. For the scored actors of one scenario this equals av2's
        ``compute_world_collisions`` on those actors (which returns ``[M, K]``).
    """
    s, a, k, t, _ = pred.shape
    out = torch.zeros((s, a, k), dtype=torch.bool, device=pred.device)
    if s == 0 or a < 2:
        return out
    # Each unordered pair once (the distance is symmetric); a pair marks both of its actors.
    first, second = torch.triu_indices(a, a, 1, device=pred.device)
    num_pairs = first.numel()
    pair_ok = scored[:, first] & scored[:, second]  # [S, P]
    dtype = pred.dtype if pred.dtype.is_floating_point else torch.get_default_dtype()
    incidence = torch.zeros((num_pairs, a), dtype=dtype, device=pred.device)
    rows_p = torch.arange(num_pairs, device=pred.device)
    incidence[rows_p, first] = 1.0
    incidence[rows_p, second] = 1.0
    rows = max(1, _CHUNK_PAIRS // (num_pairs * k * t))
    for start in range(0, s, rows):
        stop = min(s, start + rows)
        p = pred[start:stop].to(dtype).transpose(1, 2)  # [s, K, A, T, 2]
        diff = p[:, :, first] - p[:, :, second]  # [s, K, P, T, 2]
        diff.square_()
        dist = (diff[..., 0] + diff[..., 1]).sqrt_()
        close = (dist < collision_threshold).any(dim=-1)  # [s, K, P]
        close &= pair_ok[start:stop, None]
        hits = close.to(dtype) @ incidence  # [s, K, A]: colliding pairs per actor
        out[start:stop] = (hits > 0).transpose(1, 2)
    return out


@torch.no_grad()
def world_metrics(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor,
    scored: Tensor,
    *,
    valid: Tensor | None = None,
    miss_threshold: float = 2.0,
    collision_threshold: float = COLLISION_THRESHOLD,
    renormalize: bool = False,
) -> dict[str, Tensor]:
    """Per-scenario multi-world metrics ``[S]``; see the module docstring for the definitions.

    Returns:
        ``avg_min_ade``, ``avg_min_fde``, ``actor_mr``, ``avg_brier_min_fde``,
        ``actor_collision_rate`` (floating ``[S]``), ``best_world`` (long ``[S]``) and
        ``num_scored`` (floating ``[S]``).
    """
    _check(pred, gt, scored, valid)
    s, a, k, t, _ = pred.shape
    check_prob(prob, s, k, renormalize)
    dtype = _common_float(pred, gt)
    flat_valid = None if valid is None else valid.reshape(s * a, t)
    ade, fde = ade_fde_per_mode(pred.reshape(s * a, k, t, 2), gt.reshape(s * a, t, 2), flat_valid)
    ade, fde = ade.reshape(s, a, k), fde.reshape(s, a, k)
    if valid is not None:  # a scored actor without any valid ground-truth step is left out
        scored = scored & valid.any(dim=-1)
    # a NaN / inf prediction of a scored actor makes its world infinitely bad, so it never wins
    inf = torch.tensor(float("inf"), dtype=fde.dtype, device=fde.device)
    fde = torch.where(~torch.isfinite(fde), inf, fde)
    ade = torch.where(~torch.isfinite(ade), inf, ade)
    zero = ade.new_zeros(())
    mask = scored[:, :, None]
    ade = torch.where(mask, ade, zero)
    fde = torch.where(mask, fde, zero)
    num = scored.sum(dim=1).to(dtype)
    has_actor = num > 0
    world_fde = fde.sum(dim=1) / num[:, None]  # [S, K]
    world_ade = ade.sum(dim=1) / num[:, None]
    best = torch.where(has_actor, world_fde.argmin(dim=1), 0)
    best_col = best[:, None]

    fde_best = fde.gather(2, best_col[:, None].expand(s, a, 1))[..., 0]  # [S, A]
    missed = (fde_best > miss_threshold) & scored
    p = prob.to(dtype)
    if renormalize:
        p = p / p.sum(dim=1, keepdim=True)
    p_best = p.gather(1, best_col)  # [S, 1]
    brier = torch.where(scored, fde_best + (1.0 - p_best).square(), zero)

    idx = best[:, None, None, None, None].expand(s, a, 1, t, 2)
    collided = world_collisions(pred.gather(2, idx), scored, collision_threshold)[..., 0]

    nan = torch.tensor(float("nan"), dtype=dtype, device=pred.device)
    out = {
        "avg_min_ade": world_ade.gather(1, best_col)[:, 0],
        "avg_min_fde": world_fde.gather(1, best_col)[:, 0],
        "actor_mr": missed.sum(dim=1).to(dtype) / num,
        "avg_brier_min_fde": brier.sum(dim=1) / num,
        "actor_collision_rate": (collided & scored).sum(dim=1).to(dtype) / num,
    }
    out = {key: torch.where(has_actor, value, nan) for key, value in out.items()}
    out["best_world"] = best
    out["num_scored"] = num
    return out


def world_probabilities(
    agent_prob: Tensor, scored: Tensor, focal_index: Tensor | None = None
) -> Tensor:
    """One probability per world ``[S, K]`` from per-actor mode probabilities ``[S, A, K]``.

    Our choice for predictors that score modes per actor (DGFNet, SIMPL): with ``focal_index
    [S]`` the focal actor's probabilities; otherwise the mean over the scored actors (which sums
    to 1 when every actor's probabilities do). Scenarios without a scored actor get NaN.
    """
    if focal_index is not None:
        rows = torch.arange(agent_prob.shape[0], device=agent_prob.device)
        return agent_prob[rows, focal_index]
    w = scored.to(agent_prob.dtype)[:, :, None]
    return (agent_prob * w).sum(dim=1) / w.sum(dim=1)
