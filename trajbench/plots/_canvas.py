"""Figure creation and PNG writing on a headless Agg canvas (no pyplot, no global state)."""

from __future__ import annotations

from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def new_figure(width: float, height: float, dpi: int = 120) -> Figure:
    """A figure of `width` x `height` inches attached to its own Agg canvas."""
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, out: str | Path) -> Path:
    """Write `fig` to `out` as PNG (parent folders created); returns the path."""
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"{out}: plots are written as PNG; give a file name ending in .png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out
