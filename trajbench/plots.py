"""Figures (matplotlib, headless Agg backend): the paper's params-vs-accuracy plot.

Every function writes one PNG and returns its path; nothing is shown on screen.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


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
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=120)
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
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
