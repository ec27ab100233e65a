"""Top-k % hardest scenes (reference section 9, the paper's "high-difficulty samples" table).

The rule: sort the N scenes by a **selector** model's per-scene minFDE (K = 6), descending, and
break ties by scene id, ascending (ids compare in their own type: integers numerically, as AV1's
sequence ids, strings lexicographically). The subset ``S_k`` is the first ``ceil(k * N / 100)``
scenes, so the subsets are nested. For the AV1 val split (N = 39,472) this gives 395, 790, 1,185,
1,579 and 1,974 scenes for k = 1..5. The paper does not state its rounding; this is our choice.

**Selection bias.** The subsets are the scenes where the selector model did worst, so its own
mean over them is inflated by its own noise, and any other model looks better there by
regression to the mean. Report subsets chosen by each model's own error, or by a model-free
measure (:func:`trajbench.metrics.constant_velocity_error`), next to the selector's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from fractions import Fraction
from typing import Any

import numpy as np
import torch
from torch import Tensor

DEFAULT_PERCENTS = (1, 2, 3, 4, 5)


def subset_size(n: int, percent: float) -> int:
    """``ceil(percent * n / 100)``, computed exactly (a float percent is read as its decimal)."""
    if not 0 <= percent <= 100:
        raise ValueError(f"percent must be in [0, 100], got {percent}")
    p = Fraction(percent) if isinstance(percent, int) else Fraction(repr(float(percent)))
    return math.ceil(p * n / 100)


def hardest_order(min_fde: Tensor | np.ndarray, scene_ids: Sequence) -> np.ndarray:
    """Scene indices ``[N]`` from hardest to easiest: minFDE descending, then scene id ascending."""
    values = np.asarray(
        min_fde.detach().cpu().numpy() if isinstance(min_fde, Tensor) else min_fde, np.float64
    ).reshape(-1)
    ids = np.asarray(scene_ids)
    if ids.shape != values.shape:
        raise ValueError(f"{len(ids)} scene ids for {len(values)} values")
    if not np.all(np.isfinite(values)):
        raise ValueError("min_fde contains NaN or inf")
    if ids.dtype == object:
        raise ValueError("scene ids must all be integers or all be strings")
    return np.lexsort((ids, -values))


def hardest_subsets(
    min_fde: Tensor | np.ndarray,
    scene_ids: Sequence,
    percents: Sequence[float] = DEFAULT_PERCENTS,
) -> dict[float, Tensor]:
    """``{k: long indices}`` of the top-k % hardest scenes by ``min_fde [N]`` (nested subsets)."""
    order = hardest_order(min_fde, scene_ids)
    n = len(order)
    return {p: torch.from_numpy(order[: subset_size(n, p)].copy()) for p in percents}


def hardest_subset_report(
    selector_min_fde: Tensor | np.ndarray,
    methods: Mapping[str, Tensor | np.ndarray],
    scene_ids: Sequence,
    percents: Sequence[float] = DEFAULT_PERCENTS,
    reference: str | None = None,
) -> dict[str, Any]:
    """Mean minFDE of several methods over the selector's hardest subsets and over all scenes.

    Args:
        selector_min_fde: ``[N]`` per-scene minFDE of the model that picks the subsets.
        methods: ``{name: [N] per-scene minFDE}``, aligned with ``scene_ids``.
        scene_ids: ``[N]`` scene ids (tie-break).
        percents: the k values (in %).
        reference: a method name; adds each method's relative change vs it (``m / ref - 1``,
            negative = lower error).

    Returns:
        ``{"sizes": {"top_k%": n}, "mean": {method: {"all": x, "top_k%": x}},
        "change_vs_reference": {method: {...}}}`` (the last only with ``reference``).
    """
    subsets = hardest_subsets(selector_min_fde, scene_ids, percents)
    n = len(scene_ids)
    keys = {p: f"top_{p:g}%" for p in percents}
    means: dict[str, dict[str, float]] = {}
    for name, values in methods.items():
        v = torch.as_tensor(values).detach().to(torch.float64).reshape(-1).cpu()
        if len(v) != n:
            raise ValueError(f"method {name!r} has {len(v)} values for {n} scenes")
        row = {"all": float(v.mean())}
        row.update({keys[p]: float(v[idx].mean()) for p, idx in subsets.items()})
        means[name] = row
    report: dict[str, Any] = {
        "sizes": {keys[p]: len(idx) for p, idx in subsets.items()},
        "mean": means,
    }
    if reference is not None:
        if reference not in means:
            raise ValueError(f"reference {reference!r} is not among the methods")
        ref = means[reference]
        report["change_vs_reference"] = {
            name: {key: row[key] / ref[key] - 1.0 for key in row} for name, row in means.items()
        }
    return report
