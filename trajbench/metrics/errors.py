"""Per-mode displacement errors: the one kernel every other metric reads from.

Shapes: ``pred [N, K, T, 2]`` (K modes of N agents over T future steps), ``gt [N, T, 2]`` in the
same frame and units as ``pred`` (metres; any frame works, the errors are frame-invariant only
when both share it), optional ``valid [N, T]`` bool (True where the ground truth exists).

Rules with a validity mask:

* ADE averages the per-step errors over the valid steps only;
* FDE is the error at each agent's **last valid step** (not at ``T - 1``);
* an agent with no valid step gets NaN in both, so that reductions can leave it out.

Without a mask every step counts and FDE is taken at ``T - 1``, exactly as av2's
``compute_ade`` / ``compute_fde``. The per-step error is ``sqrt(dx**2 + dy**2)``, the formula of
``np.linalg.norm`` along the last axis.

The kernel works through the agents in chunks of about two million coordinates with in-place
operations, which is several times faster on a CPU than one big ``vector_norm`` (the reduction over
the size-2 axis and the full-size temporaries dominate otherwise). Metrics carry no gradient.
"""

from __future__ import annotations

import torch
from torch import Tensor

#: Coordinates processed per chunk (about 8 MB of float32 temporaries).
CHUNK_COORDS = 1 << 21


def check_pred_gt(pred: Tensor, gt: Tensor, valid: Tensor | None = None) -> None:
    """Raise ``ValueError`` unless ``pred [N, K, T, 2]``, ``gt [N, T, 2]``, ``valid [N, T]`` fit."""
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"pred must be [N, K, T, 2], got {tuple(pred.shape)}")
    n, _, t, _ = pred.shape
    if tuple(gt.shape) != (n, t, 2):
        raise ValueError(f"gt must be [N, T, 2] = {(n, t, 2)}, got {tuple(gt.shape)}")
    if valid is not None and tuple(valid.shape) != (n, t):
        raise ValueError(f"valid must be [N, T] = {(n, t)}, got {tuple(valid.shape)}")
    if valid is not None and valid.dtype != torch.bool:
        raise ValueError(f"valid must be a bool tensor, got {valid.dtype}")
    if t == 0 or pred.shape[1] == 0:
        raise ValueError("pred needs at least one mode and one time step")


def last_valid_index(valid: Tensor) -> tuple[Tensor, Tensor]:
    """``(index [N] long, has_any [N] bool)``: the last True step per row of ``valid [N, T]``.

    Rows without a True step get index 0 and ``has_any`` False.
    """
    t = valid.shape[-1]
    steps = torch.arange(1, t + 1, device=valid.device)
    last = (valid * steps).amax(dim=-1) - 1
    has_any = last >= 0
    return last.clamp_min(0), has_any


def _common_float(pred: Tensor, gt: Tensor) -> torch.dtype:
    dtype = torch.promote_types(pred.dtype, gt.dtype)
    return dtype if dtype.is_floating_point else torch.get_default_dtype()


@torch.no_grad()
def ade_fde_per_mode(
    pred: Tensor, gt: Tensor, valid: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """ADE and FDE of every mode: ``(ade [N, K], fde [N, K])``.

    Args:
        pred: ``[N, K, T, 2]`` predictions, same frame as ``gt``.
        gt: ``[N, T, 2]`` ground truth.
        valid: optional ``[N, T]`` bool; see the module docstring for the masked rules.

    Returns:
        Tensors in the promoted floating dtype of ``pred`` and ``gt``; NaN rows for agents without
        a valid step.
    """
    check_pred_gt(pred, gt, valid)
    dtype = _common_float(pred, gt)
    pred, gt = pred.to(dtype), gt.to(dtype)
    n, k, t, _ = pred.shape
    ade = torch.empty((n, k), dtype=dtype, device=pred.device)
    fde = torch.empty((n, k), dtype=dtype, device=pred.device)
    if n == 0:
        return ade, fde
    if valid is not None:
        last, has_any = last_valid_index(valid)
        count = valid.sum(dim=-1).to(dtype)
    rows = max(1, CHUNK_COORDS // (k * t * 2))
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        diff = torch.sub(pred[start:stop], gt[start:stop, None])
        diff.square_()
        err = diff[..., 0] + diff[..., 1]
        err.sqrt_()
        if valid is None:
            torch.sum(err, dim=-1, out=ade[start:stop])
            fde[start:stop] = err[..., -1]
        else:
            err = torch.where(valid[start:stop, None], err, err.new_zeros(()))
            torch.sum(err, dim=-1, out=ade[start:stop])
            idx = last[start:stop, None, None].expand(-1, k, 1)
            fde[start:stop] = err.gather(-1, idx)[..., 0]
    if valid is None:
        ade.div_(t)
    else:
        ade.div_(count[:, None])
        nan = torch.tensor(float("nan"), dtype=dtype, device=pred.device)
        ade = torch.where(has_any[:, None], ade, nan)
        fde = torch.where(has_any[:, None], fde, nan)
    return ade, fde


def ade_per_mode(pred: Tensor, gt: Tensor, valid: Tensor | None = None) -> Tensor:
    """``[N, K]`` average displacement error of each mode (mean over the valid steps)."""
    return ade_fde_per_mode(pred, gt, valid)[0]


def fde_per_mode(pred: Tensor, gt: Tensor, valid: Tensor | None = None) -> Tensor:
    """``[N, K]`` final displacement error of each mode (at the last valid step)."""
    check_pred_gt(pred, gt, valid)
    if valid is None:
        # Only the last step is needed: skip the full kernel.
        dtype = _common_float(pred, gt)
        diff = pred[:, :, -1].to(dtype) - gt[:, None, -1].to(dtype)
        return (diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]).sqrt()
    return ade_fde_per_mode(pred, gt, valid)[1]
