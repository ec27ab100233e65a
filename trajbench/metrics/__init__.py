"""Trajectory-forecasting metrics, exact to the official Argoverse evaluators.

Vectorised torch, batched over agents (no per-agent Python loops). Shapes: ``pred [N, K, T, 2]``
in the same frame as ``gt [N, T, 2]``, ``prob [N, K]``, ``valid [N, T]``; every per-agent metric
returns ``[N]``. Modules, one job each:

* :mod:`~trajbench.metrics.errors` -- per-mode ADE / FDE ``[N, K]`` (validity-mask rules);
* :mod:`~trajbench.metrics.modes` -- which modes count (top-K by probability, stable ties,
  renormalised or not);
* :mod:`~trajbench.metrics.displacement` -- minADE / minFDE / MR / brier / p-metrics (AV1
  conventions, also the AV2 single-agent ones);
* :mod:`~trajbench.metrics.world` -- AV2 multi-world metrics per scenario ``[S]``;
* :mod:`~trajbench.metrics.dac` -- drivable-area compliance (AV1 raster; polygons, ours, AV2);
* :mod:`~trajbench.metrics.exact` and :mod:`~trajbench.metrics.reduce` -- exact, mergeable
  accumulators with breakdowns by group;
* :mod:`~trajbench.metrics.difficulty` -- difficulty measures and bins;
* :mod:`~trajbench.metrics.hardest` -- the top-k % hardest-scenes protocol.
"""

from trajbench.metrics.dac import dac_polygons, dac_raster, points_in_polygons, raster_drivable
from trajbench.metrics.difficulty import (
    bin_labels,
    bin_names,
    constant_velocity_error,
    constant_velocity_extrapolation,
    difficulty_bins,
    endpoint_spread,
)
from trajbench.metrics.displacement import (
    BASE_KEYS,
    LOW_PROB_THRESHOLD,
    MISS_THRESHOLD,
    PROB_KEYS,
    brier_min_ade,
    brier_min_fde,
    displacement_metrics,
    min_ade,
    min_ade_independent,
    min_fde,
    miss_rate,
    p_min_ade,
    p_min_fde,
    p_miss_rate,
)
from trajbench.metrics.errors import ade_fde_per_mode, ade_per_mode, fde_per_mode
from trajbench.metrics.exact import ExactSum
from trajbench.metrics.hardest import (
    hardest_order,
    hardest_subset_report,
    hardest_subsets,
    subset_size,
)
from trajbench.metrics.modes import select_modes
from trajbench.metrics.reduce import MetricAccumulator, mean_over, track_category_labels
from trajbench.metrics.world import (
    COLLISION_THRESHOLD,
    world_collisions,
    world_metrics,
    world_probabilities,
)

__all__ = [
    "BASE_KEYS",
    "COLLISION_THRESHOLD",
    "LOW_PROB_THRESHOLD",
    "MISS_THRESHOLD",
    "PROB_KEYS",
    "ExactSum",
    "MetricAccumulator",
    "ade_fde_per_mode",
    "ade_per_mode",
    "bin_labels",
    "bin_names",
    "brier_min_ade",
    "brier_min_fde",
    "constant_velocity_error",
    "constant_velocity_extrapolation",
    "dac_polygons",
    "dac_raster",
    "difficulty_bins",
    "displacement_metrics",
    "endpoint_spread",
    "fde_per_mode",
    "hardest_order",
    "hardest_subset_report",
    "hardest_subsets",
    "mean_over",
    "min_ade",
    "min_ade_independent",
    "min_fde",
    "miss_rate",
    "p_min_ade",
    "p_min_fde",
    "p_miss_rate",
    "points_in_polygons",
    "raster_drivable",
    "select_modes",
    "subset_size",
    "track_category_labels",
    "world_collisions",
    "world_metrics",
    "world_probabilities",
]
