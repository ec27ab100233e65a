"""The reference training losses (section 4.1) as reusable pieces.

All functions take flat agents: predictions ``[N, K, T, 2]`` and targets ``[N, T, 2]`` in each
agent's local frame with validity ``[N, T]``; a padded batch ``[B, A, ...]`` is flattened with its
agent mask first (`flatten_agents`).

* `last_valid_step`: the reference's ``argmax_t (v_t + 0.1 t / T)``; an agent with no valid
  step is unusable.
* `winner_take_all`: per agent, the mode whose position at the last valid step is closest to
  the target (first minimum on ties); returns the distances of every mode too.
* `smooth_l1_regression`: smooth-L1 (beta 1) of the winning mode over valid steps, summed over
  x and y and divided by the number of valid (agent, step) pairs (not by 2x that).
* `max_margin_classification`: on probabilities, for agents whose winner is within ``cls_th``
  and modes farther than ``cls_ignore`` beyond it: mean of ``max(0, margin - (p* - p_k))`` over
  the violating terms.
* `dgfnet_loss`: ``0.7 x final-head regression + 0.1 x classification + 0.2 x first-stage
  regression``, the first stage reusing the final head's winning mode (``wta_head`` can make the
  first stage choose instead); all agents or focal only. `dgfnet_loss_terms` gives the same as
  a `RatioLoss` (numerators and batch-wide counts apart, for DDP's global normalisation).

Rows and steps are excluded by masks, never by boolean indexing: no function here synchronises
a CUDA device with the host.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

EPS = 1e-10


def flatten_agents(mask: torch.Tensor, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Select the real agents of padded ``[B, A, ...]`` tensors: each becomes ``[N, ...]``."""
    return tuple(t[mask] for t in tensors)


def last_valid_step(valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(last [N], usable [N])``: index of the last valid step, and whether any step is valid."""
    t = valid.shape[-1]
    score = valid.float() + 0.1 * torch.arange(t, device=valid.device, dtype=torch.float32) / t
    best, last = score.max(dim=-1)
    return last, best > 1.0


def winner_take_all(
    pred: torch.Tensor, gt: torch.Tensor, last: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(best [N], dist [N, K])``: distances at each agent's step `last` and the closest mode."""
    n = torch.arange(len(pred), device=pred.device)
    at_last = pred[n, :, last]  # [N, K, 2]
    dist = torch.linalg.vector_norm(at_last - gt[n, last][:, None], dim=-1)
    return dist.argmin(dim=-1), dist


def smooth_l1_sum(
    pred: torch.Tensor, best: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(numerator, denominator)`` of `smooth_l1_regression`: the smooth-L1 sum of mode `best`
    over the valid steps and the number of valid steps (integer); masked, no host sync."""
    chosen = pred[torch.arange(len(pred), device=pred.device), best]  # [N, T, 2]
    loss = F.smooth_l1_loss(chosen, gt, reduction="none", beta=1.0)
    return torch.where(valid[..., None], loss, 0.0).sum(), valid.sum()


def smooth_l1_regression(
    pred: torch.Tensor, best: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """Smooth-L1 of mode `best` against `gt` over valid steps / number of valid steps."""
    total, count = smooth_l1_sum(pred, best, gt, valid)
    return total / (count + EPS)


def max_margin_sum(
    prob: torch.Tensor, dist: torch.Tensor, best: torch.Tensor, cls_th: float = 2.0,
    cls_ignore: float = 0.2, margin: float = 0.2, rows: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(numerator, denominator)`` of `max_margin_classification` over the agents `rows`
    (``[N]`` bool, default all): the hinge sum and the number of violating terms."""
    n = torch.arange(len(prob), device=prob.device)
    min_dist = dist[n, best]
    gap = prob[n, best][:, None] - prob  # [N, K]
    considered = (min_dist < cls_th)[:, None] & (dist - min_dist[:, None] > cls_ignore)
    if rows is not None:
        considered = considered & rows[:, None]
    violating = considered & (gap < margin)
    return torch.where(violating, margin - gap, 0.0).sum(), violating.sum()


def max_margin_classification(
    prob: torch.Tensor, dist: torch.Tensor, best: torch.Tensor, cls_th: float = 2.0,
    cls_ignore: float = 0.2, margin: float = 0.2,
) -> torch.Tensor:
    """The reference max-margin loss on probabilities ``[N, K]`` given WTA distances."""
    total, count = max_margin_sum(prob, dist, best, cls_th, cls_ignore, margin)
    return total / (count + EPS)


@dataclass(frozen=True)
class RatioLoss:
    """A loss as named weighted ratios, ``term = coef * numerator / (denominator + EPS)``, and
    their sum ``loss``.

    The DGFNet loss normalises each term by a count over the whole batch (valid steps,
    violating hinge terms). Kept apart, the counts can be summed over the ranks of a DDP run
    before dividing (`combine` with ``denominators``), so that N ranks optimise exactly what
    one process with the global batch would (`trajbench.engine.loop`).
    ``terms``: ``(name, coef, numerator (0-dim float), denominator (0-dim integer))``.
    """

    terms: tuple[tuple[str, float, torch.Tensor, torch.Tensor], ...]

    def denominators(self) -> torch.Tensor:
        """``[n_terms]`` integer counts (detached), e.g. to be summed over ranks."""
        return torch.stack([den.detach().long() for _, _, _, den in self.terms])

    def combine(self, denominators: torch.Tensor | None = None,
                scale: float = 1.0) -> dict[str, torch.Tensor]:
        """``{name: term}`` and ``loss`` (their sum, in the order of ``terms``). `denominators`
        (``[n_terms]``) replace the terms' own; `scale` multiplies every term (DDP: the world
        size, since DDP averages the ranks' gradients)."""
        out: dict[str, torch.Tensor] = {}
        for i, (name, coef, num, den) in enumerate(self.terms):
            count = den if denominators is None else denominators[i]
            term = coef * (num / (count + EPS))
            out[name] = term if scale == 1.0 else term * scale
        total = None
        for name, *_ in self.terms:
            total = out[name] if total is None else total + out[name]
        assert total is not None, "a RatioLoss needs at least one term"
        out["loss"] = total
        return out


@dataclass(frozen=True)
class DGFNetLossConfig:
    """Weights and thresholds of the reference loss (DGF config; paper alpha/beta/lambda)."""

    reg_coef: float = 0.7
    cls_coef: float = 0.1
    first_stage_coef: float = 0.2
    cls_th: float = 2.0
    cls_ignore: float = 0.2
    margin: float = 0.2
    focal_only: bool = False
    #: the head whose endpoints choose the winning mode for both heads ("final": reference)
    wta_head: str = "final"


def dgfnet_loss_terms(
    prob: torch.Tensor,
    traj_final: torch.Tensor,
    traj_first_stage: torch.Tensor | None,
    gt: torch.Tensor,
    valid: torch.Tensor,
    is_focal: torch.Tensor | None = None,
    config: DGFNetLossConfig = DGFNetLossConfig(),
    rows: torch.Tensor | None = None,
) -> RatioLoss:
    """The DGFNet composite loss over flat agents (agent-local frames) as a `RatioLoss`.

    Args:
        prob: ``[N, K]`` final-head probabilities (softmax).
        traj_final: ``[N, K, T, 2]`` final-head trajectories.
        traj_first_stage: ``[N, K, T, 2]`` first-stage trajectories, or None (Agent-Base and
            other single-head models: the term is 0).
        gt: ``[N, T, 2]`` targets; valid: ``[N, T]`` bool.
        is_focal: ``[N]`` bool, required when ``config.focal_only``.
        rows: ``[N]`` bool, the rows that are agents (e.g. the agent mask of a flattened padded
            batch; default: all). Rows are left out by masks, never by indexing, so the loss
            makes no host synchronisation; left-out rows get zero gradients.

    Terms, in this order: ``reg_loss`` (weighted final-head regression), ``reg_loss_final``
    (weighted first-stage regression, the reference's name), ``cls_loss`` (weighted).
    """
    keep = torch.ones(len(gt), dtype=torch.bool, device=gt.device) if rows is None \
        else rows.bool()
    if config.focal_only:
        if is_focal is None:
            raise ValueError("focal_only needs is_focal")
        keep = keep & is_focal.bool()
    last, usable = last_valid_step(valid)
    keep = keep & usable
    valid = valid & keep[:, None]
    if config.wta_head not in ("final", "first_stage"):
        raise ValueError(f"wta_head must be 'final' or 'first_stage', not {config.wta_head!r}")
    if config.wta_head == "final":
        chooser = traj_final
    elif traj_first_stage is None:
        raise ValueError("wta_head='first_stage' needs traj_first_stage")
    else:
        chooser = traj_first_stage
    best, dist = winner_take_all(chooser, gt, last)
    reg = smooth_l1_sum(traj_final, best, gt, valid)
    cls = max_margin_sum(prob, dist, best, config.cls_th, config.cls_ignore, config.margin,
                         rows=keep)
    if traj_first_stage is not None:
        first = smooth_l1_sum(traj_first_stage, best, gt, valid)
    else:
        first = (reg[0].new_zeros(()), reg[1].new_zeros(()))
    return RatioLoss((("reg_loss", config.reg_coef, *reg),
                      ("reg_loss_final", config.first_stage_coef, *first),
                      ("cls_loss", config.cls_coef, *cls)))


def dgfnet_loss(
    prob: torch.Tensor,
    traj_final: torch.Tensor,
    traj_first_stage: torch.Tensor | None,
    gt: torch.Tensor,
    valid: torch.Tensor,
    is_focal: torch.Tensor | None = None,
    config: DGFNetLossConfig = DGFNetLossConfig(),
    rows: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The DGFNet composite loss over flat agents (arguments: `dgfnet_loss_terms`).

    Returns:
        ``reg_loss`` (weighted final-head regression), ``reg_loss_final`` (weighted first-stage
        regression, the reference's name), ``cls_loss`` (weighted) and their sum ``loss``.
    """
    return dgfnet_loss_terms(prob, traj_final, traj_first_stage, gt, valid, is_focal, config,
                             rows).combine()
