"""Figures (matplotlib, headless Agg canvas): scenes with predictions, training curves and the
paper's params-vs-accuracy plot.

Every function writes one PNG and returns its path; nothing is shown on screen and no global
pyplot state is touched (figures are `matplotlib.figure.Figure` objects on an Agg canvas).

* `plot_scene`: one scenario's map, tracks and ground truth with the K trajectories of one or
  more prediction stores side by side (`trajbench.plots.scene`);
* `plot_curves`: a training run's loss, validation metrics and learning rate, and
  `plot_val_comparison`: one validation metric of several runs against a floor
  (`trajbench.plots.curves`);
* `params_vs_accuracy` / `plot_efficiency_table`: parameters against accuracy
  (`trajbench.plots.efficiency`).
"""

from __future__ import annotations

from trajbench.plots.curves import plot_curves, plot_val_comparison, read_run_log
from trajbench.plots.efficiency import params_vs_accuracy, plot_efficiency_table
from trajbench.plots.scene import (
    ScenarioNotFoundError,
    load_scenario,
    oracle_store,
    plot_scene,
)

__all__ = [
    "ScenarioNotFoundError",
    "load_scenario",
    "oracle_store",
    "params_vs_accuracy",
    "plot_curves",
    "plot_efficiency_table",
    "plot_scene",
    "plot_val_comparison",
    "read_run_log",
]
