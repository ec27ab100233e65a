"""Per-agent difficulty measures and difficulty bins, for breakdowns of the metrics.

Two measures, both ``[N]`` (NaN where undefined):

* :func:`endpoint_spread` -- DGFNet's first-stage spread: the mean distance of the K endpoints of
  the first-stage ("fe") predictions ``[N, K, T, 2]`` from their mean endpoint. It depends on the
  model (a model-relative difficulty).
* :func:`constant_velocity_error` -- model-free: the FDE of a constant-velocity extrapolation of the
  observed history (velocity from the last two valid observed positions).

Bins (:func:`difficulty_bins`) use either **fixed edges** or **quantiles** of the given values.
Bin ``b`` is the half-open interval ``[edge[b-1], edge[b])``: bin 0 is below the first edge and
the last bin is at or above the last edge; NaN values get bin -1. Quantile edges come from the
values passed in, so two shards would get different edges: for breakdowns that are merged across
shards or compared across models, compute the edges once (on the full split, or fixed) and pass
them as ``edges``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from trajbench.metrics.errors import fde_per_mode, last_valid_index


def endpoint_spread(pred: Tensor) -> Tensor:
    """``[N]`` mean distance of the K endpoints ``pred[:, :, -1]`` from their mean endpoint.

    Args:
        pred: ``[N, K, T, 2]`` first-stage predictions (any frame: the spread is frame-invariant).
    """
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"pred must be [N, K, T, 2], got {tuple(pred.shape)}")
    end = pred[:, :, -1]
    centre = end.mean(dim=1, keepdim=True)
    return torch.linalg.vector_norm(end - centre, dim=-1).mean(dim=1)


def last_observed_velocity(
    history: Tensor, history_valid: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-step velocity from the last two valid steps of ``history [N, H, 2]``.

    Returns ``(velocity [N, 2], last position [N, 2], last index [N], has_last [N])``: the
    velocity is ``(p_j - p_i) / (j - i)`` for the last two valid steps ``i < j`` (0 with a single
    valid step); rows without a valid step have ``has_last`` False.
    """
    n, h, _ = history.shape
    steps = torch.arange(h, device=history.device)
    j, has_j = last_valid_index(history_valid)
    i, has_i = last_valid_index(history_valid & (steps != j[:, None]))
    rows = torch.arange(n, device=history.device)
    p_j, p_i = history[rows, j], history[rows, i]
    gap = (j - i).clamp_min(1).to(history.dtype)[:, None]
    vel = torch.where(has_i[:, None], (p_j - p_i) / gap, torch.zeros_like(p_j))
    return vel, p_j, j, has_j


def constant_velocity_extrapolation(
    history: Tensor, horizon: int, history_valid: Tensor | None = None
) -> Tensor:
    """``[N, horizon, 2]`` constant-velocity continuation of ``history [N, H, 2]``.

    The velocity (per step) is ``(p_j - p_i) / (j - i)`` for the last two valid observed steps
    ``i < j``; future step ``f`` (0-based, right after observed step ``H - 1``) is placed at
    ``p_j + v * (H - j + f)``. With a single valid observed step the velocity is 0; agents with
    none get NaN.
    """
    if history.ndim != 3 or history.shape[-1] != 2:
        raise ValueError(f"history must be [N, H, 2], got {tuple(history.shape)}")
    n, h, _ = history.shape
    dtype = history.dtype if history.dtype.is_floating_point else torch.get_default_dtype()
    history = history.to(dtype)
    if history_valid is None:
        history_valid = torch.ones((n, h), dtype=torch.bool, device=history.device)
    if tuple(history_valid.shape) != (n, h):
        raise ValueError(f"history_valid must be [N, H] = {(n, h)}")
    vel, p_j, j, has_j = last_observed_velocity(history, history_valid)
    offsets = (h - j)[:, None].to(dtype) + torch.arange(horizon, device=history.device, dtype=dtype)
    out = p_j[:, None] + vel[:, None] * offsets[..., None]
    nan = torch.tensor(float("nan"), dtype=dtype, device=history.device)
    return torch.where(has_j[:, None, None], out, nan)


def constant_velocity_error(
    history: Tensor,
    gt: Tensor,
    *,
    history_valid: Tensor | None = None,
    valid: Tensor | None = None,
) -> Tensor:
    """``[N]`` FDE of the constant-velocity extrapolation against ``gt [N, T, 2]``.

    ``history [N, H, 2]`` and ``gt`` share a frame; the FDE is taken at the last valid future
    step (``valid [N, T]``). NaN without a valid observed or future step.
    """
    cv = constant_velocity_extrapolation(history, gt.shape[1], history_valid)
    return fde_per_mode(cv[:, None], gt.to(cv.dtype), valid)[:, 0]


def difficulty_bins(
    values: Tensor,
    *,
    edges: Sequence[float] | Tensor | None = None,
    quantiles: int | Sequence[float] | None = None,
) -> tuple[Tensor, Tensor]:
    """Bin index ``[N]`` (long, -1 for NaN) and the float64 edges used.

    Args:
        values: ``[N]`` difficulty values.
        edges: increasing bin edges (B edges give B + 1 bins); or
        quantiles: the number of equal-count bins, or the quantile levels in ``(0, 1)``
            (linear interpolation, ``torch.quantile``'s default) of the finite values.
    """
    if (edges is None) == (quantiles is None):
        raise ValueError("give exactly one of edges or quantiles")
    vals = values.detach().to(torch.float64).reshape(-1)
    if edges is not None:
        e = torch.as_tensor(edges, dtype=torch.float64).reshape(-1).to(vals.device)
    else:
        if isinstance(quantiles, int):
            if quantiles < 1:
                raise ValueError("quantiles must be >= 1")
            levels = torch.arange(1, quantiles, dtype=torch.float64) / quantiles
        else:
            levels = torch.as_tensor(quantiles, dtype=torch.float64).reshape(-1)
        if bool(((levels <= 0) | (levels >= 1)).any()):
            raise ValueError("quantile levels must lie in (0, 1)")
        finite = vals[torch.isfinite(vals)]
        if finite.numel() == 0:
            raise ValueError("no finite values to take quantiles of")
        e = torch.quantile(finite, levels.to(vals.device))
    if e.numel() > 1 and bool((e[1:] < e[:-1]).any()):
        raise ValueError("edges must be non-decreasing")
    bins = torch.bucketize(vals, e, right=True)
    bins = torch.where(torch.isnan(vals), -1, bins)
    return bins, e


def bin_names(edges: Tensor | Sequence[float], fmt: str = "{:.3g}") -> list[str]:
    """Readable names of the ``len(edges) + 1`` bins, e.g. ``["<1", "[1, 2)", ">=2"]``."""
    e = [float(x) for x in torch.as_tensor(edges).reshape(-1).tolist()]
    if not e:
        return ["all"]
    names = ["<" + fmt.format(e[0])]
    names += [f"[{fmt.format(a)}, {fmt.format(b)})" for a, b in zip(e[:-1], e[1:], strict=True)]
    names.append(">=" + fmt.format(e[-1]))
    return names


def bin_labels(bins: Tensor, edges: Tensor | Sequence[float], fmt: str = "{:.3g}") -> np.ndarray:
    """``[N]`` string label of each agent's bin (``"nan"`` for bin -1), for accumulator groups.

    The labels start with the zero-padded bin index (``"0:<1"``, ``"1:[1, 2)"``) so that they
    sort in bin order.
    """
    names = bin_names(edges, fmt)
    width = len(str(len(names) - 1))
    table = np.array([f"{i:0{width}d}:{name}" for i, name in enumerate(names)] + ["nan"])
    idx = bins.detach().cpu().numpy().astype(np.int64)
    return table[np.where(idx < 0, len(names), idx)]
