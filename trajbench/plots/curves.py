"""Training curves of a run folder (``trajbench train --out RUN``) from its ``log.jsonl``.

The log holds one JSON object per line: ``{"kind": "step", "epoch", "step", "lr", <loss
terms>}`` per optimiser step and ``{"kind": "epoch", "epoch", "lr", "steps", "train_loss",
"train": {...}, "val": {metric: value}, "best_epoch", ...}`` per epoch (``val`` only on
validation epochs). Epochs are numbered as logged (from 0). A resumed run re-logs the epochs
after its last checkpoint; the last record of each step / epoch wins, and lines torn by a kill
are skipped.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.ticker import FuncFormatter

from trajbench.plots._canvas import new_figure, save_png

#: validation metrics drawn by default (those present in the log)
DEFAULT_METRICS = ("brier_min_fde_k6", "min_fde_k6", "min_ade_k6")
_NOT_TERMS = {"kind", "epoch", "step", "lr"}


@dataclass(frozen=True)
class RunLog:
    """A run's log: ``steps`` and ``epochs`` records sorted (one per step / epoch), the best
    epoch (-1 when none), the run's config (``config.json``, {} if absent), lines skipped."""

    path: Path
    steps: list[dict[str, Any]]
    epochs: list[dict[str, Any]]
    best_epoch: int
    config: dict[str, Any]
    skipped: int

    def loss_terms(self) -> list[str]:
        """Names of the numeric per-step values besides epoch / step / lr (``loss`` first)."""
        names = sorted({k for r in self.steps for k, v in r.items()
                        if k not in _NOT_TERMS and isinstance(v, int | float)})
        return sorted(names, key=lambda n: n != "loss")

    def val_metrics(self) -> list[str]:
        return sorted({k for r in self.epochs for k in (r.get("val") or {}) if k != "n"})


def read_run_log(run_dir: str | Path) -> RunLog:
    """Parse ``RUN_DIR/log.jsonl`` (or a log file given directly) into a `RunLog`.

    Raises ``FileNotFoundError`` without a log and ``ValueError`` (naming the file) when it has
    no step or epoch record.
    """
    path = Path(run_dir)
    log = path / "log.jsonl" if path.is_dir() else path
    if not log.is_file():
        raise FileNotFoundError(f"{log}: no training log (expected a run folder written by "
                                f"trajbench train --out)")
    steps: dict[int, dict] = {}
    epochs: dict[int, dict] = {}
    skipped = 0
    for line in log.read_text().splitlines():
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            skipped += 1
            continue
        kind = record.get("kind") if isinstance(record, dict) else None
        if kind == "step" and isinstance(record.get("step"), int):
            steps[record["step"]] = record
        elif kind == "epoch" and isinstance(record.get("epoch"), int):
            epochs[record["epoch"]] = record
        else:
            skipped += 1
    if not steps and not epochs:
        raise ValueError(f"{log}: no step or epoch records ({skipped} unreadable lines)")
    best = _best_epoch(list(epochs.values()), log.parent / "metrics.json")
    config_path = log.parent / "config.json"
    config = json.loads(config_path.read_text()) if config_path.is_file() else {}
    return RunLog(log, [steps[k] for k in sorted(steps)], [epochs[k] for k in sorted(epochs)],
                  best, config, skipped)


def _best_epoch(epochs: list[dict], metrics_path: Path) -> int:
    if epochs and isinstance(epochs[-1].get("best_epoch"), int):
        return int(epochs[-1]["best_epoch"])
    if metrics_path.is_file():
        best = json.loads(metrics_path.read_text()).get("best_epoch")
        if isinstance(best, int):
            return best
    return -1


def ema(values: np.ndarray, weight: float) -> np.ndarray:
    """Debiased exponential moving average of ``values [N]`` (``weight`` in [0, 1); 0: none)."""
    if not 0.0 <= weight < 1.0:
        raise ValueError(f"smoothing weight must be in [0, 1), got {weight}")
    out = np.empty(len(values))
    acc, norm = 0.0, 0.0
    for i, v in enumerate(values):
        acc = weight * acc + (1.0 - weight) * v
        norm = weight * norm + (1.0 - weight)
        out[i] = acc / norm
    return out


def _epoch_end_steps(log: RunLog) -> dict[int, float]:
    """Epoch -> the global step count at its end (for drawing epoch values on the step axis)."""
    last: dict[int, int] = {}
    for r in log.steps:
        last[r["epoch"]] = max(last.get(r["epoch"], -1), r["step"])
    ends, total = {}, 0
    for r in log.epochs:
        total = last[r["epoch"]] + 1 if r["epoch"] in last else total + int(r.get("steps", 0))
        ends[r["epoch"]] = float(total)
    return ends


def _values(records: Sequence[dict], key: str, sub: str | None = None) -> np.ndarray:
    out = []
    for r in records:
        v = (r.get(sub) or {}).get(key) if sub else r.get(key)
        out.append(float(v) if isinstance(v, int | float) else math.nan)
    return np.asarray(out, dtype=np.float64)


def plot_curves(run_dir: str | Path, out: str | Path,
                metrics: Sequence[str] | None = None, smooth: float = 0.9,
                dpi: int = 120) -> Path:
    """Loss per step (raw and EMA-smoothed with `smooth`) and per epoch (train, val), the LR on
    a twin axis, and the validation `metrics` per epoch (default: those of `DEFAULT_METRICS`
    in the log) with the best epoch marked. Returns the PNG path."""
    log = read_run_log(run_dir)
    wanted = list(metrics) if metrics else [m for m in DEFAULT_METRICS if m in log.val_metrics()]
    unknown = [m for m in wanted if m not in log.val_metrics()]
    if metrics and unknown:
        raise ValueError(f"{log.path}: no validation metric {unknown}; the log has "
                         f"{log.val_metrics() or 'no validation'}")
    fig = new_figure(8.0, 7.0, dpi)
    ax_loss, ax_val = fig.subplots(2, 1)
    _draw_losses(ax_loss, log, smooth)
    _draw_val(ax_val, log, wanted)
    spec = log.config.get("spec") or {}
    name = " ".join(str(x) for x in (spec.get("predictor"), spec.get("dataset")) if x)
    run = log.config.get("run_id", log.path.parent.name)
    fig.suptitle(f"training run {run}" + (f" ({name})" if name else ""), fontsize=11)
    fig.tight_layout()
    return save_png(fig, out)


def _draw_losses(ax, log: RunLog, smooth: float) -> None:
    ends = _epoch_end_steps(log)
    if log.steps:
        x = _values(log.steps, "step") + 1
        for i, term in enumerate(log.loss_terms()):
            y = _values(log.steps, term)
            ok = np.isfinite(y)
            if term == "loss":
                ax.plot(x[ok], y[ok], color="tab:blue", alpha=0.25, lw=0.8,
                        label="loss per step")
                ax.plot(x[ok], ema(y[ok], smooth), color="tab:blue", lw=1.6,
                        label=f"loss (EMA {smooth:g})")
            elif np.any(y[ok] != 0):
                ax.plot(x[ok], ema(y[ok], smooth), lw=0.9, ls="--", color=f"C{i + 2}",
                        label=f"{term} (EMA)")
    if log.epochs:
        ex = np.array([ends[r["epoch"]] for r in log.epochs])
        ax.plot(ex, _values(log.epochs, "train_loss"), "o-", color="tab:orange", ms=4, lw=1,
                label="train loss per epoch")
        val = _values(log.epochs, "loss", "val")
        if np.any(np.isfinite(val)):
            ok = np.isfinite(val)
            ax.plot(ex[ok], val[ok], "s-", color="tab:green", ms=4, lw=1, label="val loss")
        if log.best_epoch in ends:
            ax.axvline(ends[log.best_epoch], color="tab:red", ls=":", lw=1,
                       label=f"best epoch {log.best_epoch}")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    twin = ax.twinx()
    if log.steps:
        twin.step(_values(log.steps, "step") + 1, _values(log.steps, "lr"), where="post",
                  color="grey", lw=1, alpha=0.8, label="learning rate")
    elif log.epochs:
        twin.step([ends[r["epoch"]] for r in log.epochs], _values(log.epochs, "lr"),
                  where="pre", color="grey", lw=1, alpha=0.8, label="learning rate")
    twin.set_ylabel("learning rate", color="grey")
    twin.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
    handles, labels = ax.get_legend_handles_labels()
    h2, l2 = twin.get_legend_handles_labels()
    ax.set_zorder(twin.get_zorder() + 1)  # the legend above the LR line
    ax.patch.set_visible(False)
    ax.legend(handles + h2, labels + l2, fontsize=7, loc="best", framealpha=0.85)
    ax.set_title("loss and learning rate", fontsize=10)


def _draw_val(ax, log: RunLog, metrics: Sequence[str]) -> None:
    rows = [r for r in log.epochs if r.get("val")]
    ax.set_title("validation metrics per epoch", fontsize=10)
    if not rows or not metrics:
        ax.text(0.5, 0.5, "no validation metrics in this run", ha="center", va="center",
                transform=ax.transAxes)
        ax.set_axis_off()
        return
    x = _values(rows, "epoch")
    for i, m in enumerate(metrics):
        ax.plot(x, _values(rows, m, "val"), "o-", ms=4, lw=1.2, color=f"C{i}", label=m)
    best = next((r for r in rows if r["epoch"] == log.best_epoch), None)
    if best is not None:
        ax.axvline(log.best_epoch, color="tab:red", ls=":", lw=1)
        head = metrics[0]
        value = (best["val"] or {}).get(head)
        if isinstance(value, int | float):
            ax.plot([log.best_epoch], [value], marker="*", ms=14, color="tab:red", ls="none",
                    label=f"best epoch {log.best_epoch}: {head} {value:.3f}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("metric (m; lower is better)")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best", framealpha=0.85)


def plot_val_comparison(runs: Sequence[tuple[str, str | Path]], out: str | Path,
                        metric: str = "min_fde_k6", floor: float | None = None,
                        floor_label: str = "constant velocity", title: str | None = None,
                        dpi: int = 120) -> Path:
    """One validation `metric` against the optimiser step for several runs (``(label,
    run_dir)`` pairs, one line each), with an optional horizontal `floor` (e.g. constant
    velocity's value on the same split). Every run must log `metric` (``ValueError`` naming the
    log otherwise). Returns the PNG path."""
    if not runs:
        raise ValueError("nothing to plot: give at least one run")
    fig = new_figure(8.0, 4.8, dpi)
    ax = fig.subplots(1, 1)
    for i, (label, run_dir) in enumerate(runs):
        log = read_run_log(run_dir)
        if metric not in log.val_metrics():
            raise ValueError(f"{log.path}: no validation metric {metric!r}; the log has "
                             f"{log.val_metrics() or 'no validation'}")
        ends = _epoch_end_steps(log)
        rows = [r for r in log.epochs if r.get("val")]
        x = np.array([ends[r["epoch"]] for r in rows])
        ax.plot(x, _values(rows, metric, "val"), "o-", ms=4, lw=1.3, color=f"C{i}",
                label=label)
    if floor is not None:
        ax.axhline(floor, color="black", ls="--", lw=1.2, label=f"{floor_label} ({floor:.3f})")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel(f"val {metric} (m; lower is better)")
    ax.set_yscale("log")
    plain = FuncFormatter(lambda value, _: f"{value:g}")  # 2, 3, 4 rather than 2 x 10^0
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(plain)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    ax.set_title(title or f"validation {metric} per epoch", fontsize=10)
    fig.tight_layout()
    return save_png(fig, out)
