"""Single-agent K-mode displacement metrics (AV1 evaluator conventions), batched over agents.

Inputs everywhere: ``pred [N, K, T, 2]`` and ``gt [N, T, 2]`` in the same frame (metres),
optional ``prob [N, K]``, optional ``valid [N, T]`` bool (see :mod:`trajbench.metrics.errors`:
ADE over the valid steps, FDE at the last valid step). Every function returns one value per agent,
``[N]``, in the promoted floating dtype of ``pred`` and ``gt``.

Rules (reference section 5.1; :mod:`trajbench.metrics.modes` for the mode selection):

* the kept modes are the top ``min(k, K)`` by probability (stable ties, renormalised unless
  ``renormalize=False``) or, without probabilities, the first ``min(k, K)``;
* the **best mode** is the kept mode with the smallest FDE, the first one in ranked order on ties;
* ``min_fde`` = its FDE; ``min_ade`` = **its** ADE (official convention);
  ``min_ade_independent`` = the smallest ADE over the kept modes (a different mode, possibly);
* ``miss`` = 1.0 when ``min_fde > miss_threshold`` (2.0 m), else 0.0;
* with ``p*`` the (renormalised) probability of the best mode:
  ``brier_min_fde = min_fde + (1 - p*)**2`` (likewise ``brier_min_ade``, no clipping),
  ``p_min_fde = min_fde + min(-ln p*, -ln 0.05)`` (likewise ``p_min_ade``),
  ``p_miss = 1`` if missed else ``1 - p*``.

Agents without any valid ground-truth step get NaN in every metric (``miss`` included);
:class:`trajbench.metrics.MetricAccumulator` leaves NaN values out of its means and counts them.
The probability metrics need ``prob``: the single-metric functions raise without it and
:func:`displacement_metrics` leaves their keys out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from trajbench.metrics.errors import ade_fde_per_mode, check_pred_gt, fde_per_mode
from trajbench.metrics.modes import check_prob

#: AV1's LOW_PROB_THRESHOLD_FOR_METRICS: the log penalty of p-minFDE is clipped at this p.
LOW_PROB_THRESHOLD = 0.05
#: The miss threshold of both Argoverse challenges (m).
MISS_THRESHOLD = 2.0

#: Keys of :func:`displacement_metrics` that need no probabilities.
BASE_KEYS = ("min_ade", "min_fde", "min_ade_independent", "miss")
#: Keys of :func:`displacement_metrics` that exist only with probabilities.
PROB_KEYS = ("brier_min_fde", "brier_min_ade", "p_min_fde", "p_min_ade", "p_miss")


def _ranked_errors(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None,
    kmax: int,
    valid: Tensor | None,
    need_ade: bool,
) -> tuple[Tensor | None, Tensor, Tensor | None]:
    """`_ranked_errors_raw` with non-finite errors of agents that have ground truth set to +inf.

    A NaN or inf prediction then never wins the min-FDE choice (the official evaluator's strict
    ``<`` skips it), and an agent whose kept modes are all broken gets minFDE = inf and a miss
    instead of silently dropping out of the means. Agents without a valid ground-truth step
    stay NaN (excluded, counted as omitted).
    """
    ade, fde, raw = _ranked_errors_raw(pred, gt, prob, kmax, valid, need_ade)
    has_gt = (torch.ones(len(fde), dtype=torch.bool, device=fde.device) if valid is None
              else valid.any(dim=-1))[:, None]
    inf = torch.tensor(float("inf"), dtype=fde.dtype, device=fde.device)
    fde = torch.where(has_gt & ~torch.isfinite(fde), inf, fde)
    if ade is not None:
        ade = torch.where(has_gt & ~torch.isfinite(ade), inf, ade)
    return ade, fde, raw


def _ranked_errors_raw(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None,
    kmax: int,
    valid: Tensor | None,
    need_ade: bool,
) -> tuple[Tensor | None, Tensor, Tensor | None]:
    """ADE / FDE / raw probabilities of the top ``kmax`` modes, columns in ranked order."""
    n, m = pred.shape[:2]
    if prob is None:
        sub = pred if kmax == m else pred[:, :kmax]
        if need_ade:
            ade, fde = ade_fde_per_mode(sub, gt, valid)
        else:
            ade, fde = None, fde_per_mode(sub, gt, valid)
        return ade, fde, None
    _, order = torch.sort(prob, dim=1, descending=True, stable=True)
    order = order[:, :kmax]
    raw = prob.gather(1, order)
    if kmax < m:
        # Gather the kept modes first: the kernel then touches only k of the M modes.
        idx = order[:, :, None, None].expand(-1, -1, pred.shape[2], 2)
        sub = pred.gather(1, idx)
        if need_ade:
            ade, fde = ade_fde_per_mode(sub, gt, valid)
        else:
            ade, fde = None, fde_per_mode(sub, gt, valid)
        return ade, fde, raw
    if need_ade:
        ade, fde = ade_fde_per_mode(pred, gt, valid)
        ade = ade.gather(1, order)
    else:
        ade, fde = None, fde_per_mode(pred, gt, valid)
    return ade, fde.gather(1, order), raw


def _reduce(
    ade: Tensor | None,
    fde: Tensor,
    raw_prob: Tensor | None,
    renormalize: bool,
    miss_threshold: float,
) -> dict[str, Tensor]:
    """Metrics from ranked per-mode errors ``[N, k']`` (first minimum of FDE in ranked order)."""
    best = fde.argmin(dim=1, keepdim=True)
    min_fde = fde.gather(1, best)[:, 0]
    evaluated = ~torch.isnan(min_fde)
    nan = torch.tensor(float("nan"), dtype=fde.dtype, device=fde.device)
    missed = min_fde > miss_threshold
    out: dict[str, Tensor] = {"min_fde": min_fde}
    if ade is not None:
        out["min_ade"] = ade.gather(1, best)[:, 0]
        out["min_ade_independent"] = ade.amin(dim=1)
    out["miss"] = torch.where(evaluated, missed.to(fde.dtype), nan)
    if raw_prob is None:
        return out
    p = raw_prob.to(fde.dtype)
    if renormalize:
        p = p / p.sum(dim=1, keepdim=True)
    p_best = p.gather(1, best)[:, 0]
    brier = (1.0 - p_best).square()
    log_pen = torch.minimum(-torch.log(p_best), p_best.new_tensor(-math.log(LOW_PROB_THRESHOLD)))
    out["brier_min_fde"] = min_fde + brier
    out["p_min_fde"] = min_fde + log_pen
    if ade is not None:
        out["brier_min_ade"] = out["min_ade"] + brier
        out["p_min_ade"] = out["min_ade"] + log_pen
    out["p_miss"] = torch.where(evaluated, torch.where(missed, 1.0, 1.0 - p_best), nan)
    return out


def _prepare(
    pred: Tensor, gt: Tensor, prob: Tensor | None, valid: Tensor | None, renormalize: bool,
    check_values: bool = True,
) -> None:
    check_pred_gt(pred, gt, valid)
    if prob is not None:
        if check_values:
            check_prob(prob, pred.shape[0], pred.shape[1], renormalize)
        elif tuple(prob.shape) != tuple(pred.shape[:2]):
            raise ValueError(f"prob must be [N, K] = {tuple(pred.shape[:2])}, got "
                             f"{tuple(prob.shape)}")


def displacement_metrics(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None = None,
    k: int | Sequence[int] = 6,
    *,
    valid: Tensor | None = None,
    miss_threshold: float = MISS_THRESHOLD,
    renormalize: bool = True,
    check_prob_values: bool = True,
) -> dict[str, Tensor]:
    """Every single-agent metric at once, sharing one pass of the error kernel.

    Args:
        pred: ``[N, K, T, 2]`` predictions, same frame as ``gt``.
        gt: ``[N, T, 2]`` ground truth.
        prob: optional ``[N, K]`` mode probabilities (>= 0; <= 1 unless renormalised).
        k: the mode budget, or several budgets (e.g. ``(6, 1)``) computed from the same errors.
        valid: optional ``[N, T]`` bool ground-truth validity.
        miss_threshold: FDE above which the best mode is a miss (m).
        renormalize: renormalise the kept probabilities (AV1) or use them as given (AV2).
        check_prob_values: check ``prob``'s values (finite, in range: `check_prob`, a host
            sync on a GPU); False leaves that to a caller that reads ``prob`` back anyway
            (`trajbench.engine.validate`), the shapes are still checked.

    Returns:
        ``{name: [N]}`` with the names of :data:`BASE_KEYS` and, given ``prob``,
        :data:`PROB_KEYS`. For a sequence ``k`` every name gets the suffix ``_k{k}``
        (``min_fde_k6``, ``min_fde_k1``, ...).
    """
    _prepare(pred, gt, prob, valid, renormalize, check_prob_values)
    ks = [k] if isinstance(k, int) else list(k)
    if not ks or min(ks) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    m = pred.shape[1]
    kmax = min(max(ks), m)
    ade, fde, raw = _ranked_errors(pred, gt, prob, kmax, valid, need_ade=True)
    if isinstance(k, int):
        return _reduce(ade, fde, raw, renormalize, miss_threshold)
    out: dict[str, Tensor] = {}
    for kk in ks:
        c = min(kk, m)
        part = _reduce(
            None if ade is None else ade[:, :c], fde[:, :c], None if raw is None else raw[:, :c],
            renormalize, miss_threshold,
        )
        out.update({f"{name}_k{kk}": value for name, value in part.items()})
    return out


def _one(
    name: str,
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None,
    k: int,
    valid: Tensor | None,
    renormalize: bool,
    miss_threshold: float = MISS_THRESHOLD,
) -> Tensor:
    _prepare(pred, gt, prob, valid, renormalize)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if name in PROB_KEYS and prob is None:
        raise ValueError(f"{name} needs the mode probabilities (prob)")
    need_ade = name in ("min_ade", "min_ade_independent", "brier_min_ade", "p_min_ade")
    kmax = min(k, pred.shape[1])
    ade, fde, raw = _ranked_errors(pred, gt, prob, kmax, valid, need_ade)
    return _reduce(ade, fde, raw, renormalize, miss_threshold)[name]


def min_fde(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None = None,
    k: int = 6,
    *,
    valid: Tensor | None = None,
) -> Tensor:
    """``[N]`` smallest FDE over the kept modes."""
    return _one("min_fde", pred, gt, prob, k, valid, True)


def min_ade(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None = None,
    k: int = 6,
    *,
    valid: Tensor | None = None,
) -> Tensor:
    """``[N]`` ADE of the min-FDE mode (official Argoverse convention)."""
    return _one("min_ade", pred, gt, prob, k, valid, True)


def min_ade_independent(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None = None,
    k: int = 6,
    *,
    valid: Tensor | None = None,
) -> Tensor:
    """``[N]`` smallest ADE over the kept modes, chosen independently of the FDE."""
    return _one("min_ade_independent", pred, gt, prob, k, valid, True)


def miss_rate(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None = None,
    k: int = 6,
    *,
    valid: Tensor | None = None,
    miss_threshold: float = MISS_THRESHOLD,
) -> Tensor:
    """``[N]`` 1.0 where ``min_fde > miss_threshold``, else 0.0 (NaN without a valid step)."""
    return _one("miss", pred, gt, prob, k, valid, True, miss_threshold)


def brier_min_fde(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None = None,
    k: int = 6,
    *,
    valid: Tensor | None = None,
    renormalize: bool = True,
) -> Tensor:
    """``[N]`` ``min_fde + (1 - p*)**2``; raises ``ValueError`` without ``prob``."""
    return _one("brier_min_fde", pred, gt, prob, k, valid, renormalize)


def brier_min_ade(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None = None,
    k: int = 6,
    *,
    valid: Tensor | None = None,
    renormalize: bool = True,
) -> Tensor:
    """``[N]`` ``min_ade + (1 - p*)**2`` (min-FDE mode); raises without ``prob``."""
    return _one("brier_min_ade", pred, gt, prob, k, valid, renormalize)


def p_min_fde(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None = None,
    k: int = 6,
    *,
    valid: Tensor | None = None,
    renormalize: bool = True,
) -> Tensor:
    """``[N]`` ``min_fde + min(-ln p*, -ln 0.05)``; raises without ``prob``."""
    return _one("p_min_fde", pred, gt, prob, k, valid, renormalize)


def p_min_ade(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None = None,
    k: int = 6,
    *,
    valid: Tensor | None = None,
    renormalize: bool = True,
) -> Tensor:
    """``[N]`` ``min_ade + min(-ln p*, -ln 0.05)`` (min-FDE mode); raises without ``prob``."""
    return _one("p_min_ade", pred, gt, prob, k, valid, renormalize)


def p_miss_rate(
    pred: Tensor,
    gt: Tensor,
    prob: Tensor | None = None,
    k: int = 6,
    *,
    valid: Tensor | None = None,
    miss_threshold: float = MISS_THRESHOLD,
    renormalize: bool = True,
) -> Tensor:
    """``[N]`` 1.0 if missed, else ``1 - p*``; raises without ``prob``."""
    return _one("p_miss", pred, gt, prob, k, valid, renormalize, miss_threshold)


__all__ = [
    "BASE_KEYS",
    "LOW_PROB_THRESHOLD",
    "MISS_THRESHOLD",
    "PROB_KEYS",
    "brier_min_ade",
    "brier_min_fde",
    "displacement_metrics",
    "min_ade",
    "min_ade_independent",
    "min_fde",
    "miss_rate",
    "p_min_ade",
    "p_min_fde",
    "p_miss_rate",
]
