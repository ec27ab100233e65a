"""Which modes count for a K-mode metric, and with which probabilities.

* **With probabilities** ``prob [N, M]``: the modes are ranked by descending probability with a
  *stable* sort (equal probabilities keep the earlier index first) and the first ``min(k, M)``
  are kept. ``renormalize=True`` (the AV1 evaluator, and SIMPL / DGFNet's local AV2 evaluation)
  divides the kept probabilities by their sum; ``renormalize=False`` (av2's ``compute_brier_fde``
  default) keeps them as given. Kept probabilities that sum to 0 renormalise to NaN.
* **Without probabilities**: the first ``min(k, M)`` modes in the given order.

``k = 1`` therefore means the most probable mode (or the first one without probabilities). The
kept modes are returned *in ranked order*, and every later "first minimum" (strict ``<``) is
taken in that order, as the AV1 evaluator does: between two modes with the same FDE the more
probable one wins.
"""

from __future__ import annotations

import torch
from torch import Tensor


def check_prob(prob: Tensor, n: int, m: int, renormalize: bool) -> None:
    """Raise ``ValueError`` unless ``prob`` is a finite ``[N, M]`` tensor with values in range.

    Values must be ``>= 0``; without renormalisation also ``<= 1`` (av2 raises the same way).
    """
    if tuple(prob.shape) != (n, m):
        raise ValueError(f"prob must be [N, K] = {(n, m)}, got {tuple(prob.shape)}")
    if not prob.dtype.is_floating_point:
        raise ValueError(f"prob must be a floating tensor, got {prob.dtype}")
    if prob.numel() == 0:
        return
    if not bool(torch.isfinite(prob).all()):
        raise ValueError("prob contains NaN or inf")
    if bool((prob < 0).any()):
        raise ValueError("prob contains negative values")
    if not renormalize and bool((prob > 1).any()):
        raise ValueError("prob contains values above 1 (probabilities used as given "
                         "must lie in [0, 1]; renormalise them first)")


def select_modes(
    num_modes: int,
    k: int,
    prob: Tensor | None = None,
    *,
    renormalize: bool = True,
    n: int | None = None,
    device: torch.device | None = None,
) -> tuple[Tensor, Tensor | None]:
    """Indices ``[N, k']`` of the kept modes (ranked) and their probabilities ``[N, k'] | None``.

    Args:
        num_modes: M, the number of predicted modes.
        k: how many modes the metric may use; ``k' = min(k, M)``.
        prob: optional ``[N, M]`` mode probabilities.
        renormalize: divide the kept probabilities by their sum (see the module docstring).
        n: number of agents, needed only when ``prob`` is None.
        device: device of the index tensor when ``prob`` is None.

    Returns:
        ``(indices, kept_prob)``; without probabilities the indices are ``0 .. k'-1`` for every
        agent (an expanded view) and ``kept_prob`` is None.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    kk = min(k, num_modes)
    if prob is None:
        if n is None:
            raise ValueError("select_modes needs n when prob is None")
        idx = torch.arange(kk, device=device).expand(n, kk)
        return idx, None
    check_prob(prob, prob.shape[0], num_modes, renormalize)
    _, order = torch.sort(prob, dim=1, descending=True, stable=True)
    idx = order[:, :kk]
    kept = prob.gather(1, idx)
    if renormalize:
        kept = kept / kept.sum(dim=1, keepdim=True)
    return idx, kept
