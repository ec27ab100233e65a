"""The paper's params-vs-accuracy figure, from numbers or from an efficiency table's JSON."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from trajbench.plots._canvas import new_figure, save_png

#: how the accuracy metrics of a table are called on the figure's axis
METRIC_NAMES = {"brier_min_fde_k6": "brier-minFDE6", "min_fde_k6": "minFDE6",
                "min_ade_k6": "minADE6", "min_fde_k1": "minFDE1"}


def params_vs_accuracy(
    labels: Sequence[str],
    parameters: Sequence[float],
    accuracy: Sequence[float],
    out: str | Path,
    metric: str = "brier-minFDE6",
    published: dict[str, tuple[float, float]] | None = None,
    title: str = "Parameters vs accuracy",
) -> Path:
    """Scatter of parameters (millions) against `metric` (lower is better), one labelled point
    per predictor; `published` adds hollow markers ``{label: (parameters, value)}``."""
    fig = new_figure(6.4, 4.4)
    ax = fig.add_subplot()
    millions = [p / 1e6 for p in parameters]
    ax.scatter(millions, accuracy, s=40, color="tab:blue", label="ours", zorder=3)
    for x, y, text in zip(millions, accuracy, labels, strict=True):
        ax.annotate(text, (x, y), textcoords="offset points", xytext=(5, 4), fontsize=8)
    if published:
        xs = [p / 1e6 for p, _ in published.values()]
        ys = [v for _, v in published.values()]
        ax.scatter(xs, ys, s=50, facecolors="none", edgecolors="tab:red", label="paper",
                   zorder=3)
        for (x, y), text in zip(zip(xs, ys, strict=True), published, strict=True):
            ax.annotate(text, (x, y), textcoords="offset points", xytext=(5, -10), fontsize=8,
                        color="tab:red")
    ax.set_xlabel("parameters (M)")
    ax.set_ylabel(f"{metric} (lower is better)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return save_png(fig, out)


def plot_efficiency_table(table: str | Path, out: str | Path,
                          metric: str = "brier_min_fde_k6") -> Path:
    """`params_vs_accuracy` of an efficiency table's JSON (``trajbench reproduce efficiency``).

    Plots the rows with a mean parameter count and a mean `metric` (ours) and, as hollow
    markers, the rows whose published numbers have both. Raises ``ValueError`` naming the file
    when it is not a table with parameters or no row has both numbers.
    """
    path = Path(table)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not a JSON file ({exc})") from exc
    rows = data.get("rows") if isinstance(data, dict) else None
    if not isinstance(rows, list):
        raise ValueError(f"{path}: not a trajbench table JSON (no 'rows' list)")
    if "parameters" not in data.get("metrics", []):
        raise ValueError(f"{path}: table {data.get('table')!r} has no 'parameters' column (an "
                         f"efficiency table is needed)")
    ours = [r for r in rows
            if (r.get("mean") or {}).get("parameters") and (r.get("mean") or {}).get(metric)]
    if not ours:
        raise ValueError(f"{path}: no finished row has both parameters and {metric}")
    paper = {r["label"]: (r["published"]["parameters"], r["published"][metric]) for r in rows
             if "parameters" in (r.get("published") or {}) and metric in r["published"]}
    header = data.get("header") or {}
    title = data.get("title") or data.get("table") or "Parameters vs accuracy"
    if header.get("dataset") and header.get("scale"):
        title = f"{title} ({header['dataset']}, {header['scale']})"
    return params_vs_accuracy(
        [r["label"] for r in ours], [r["mean"]["parameters"] for r in ours],
        [r["mean"][metric] for r in ours], out, metric=METRIC_NAMES.get(metric, metric),
        published=paper, title=title)
