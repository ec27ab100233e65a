"""Mergeable reductions of per-agent (or per-scenario) metrics, overall and by group.

:class:`MetricAccumulator` keeps, for every cell (overall, or one label of one grouping) and every
metric, an exact sum (:class:`trajbench.metrics.exact.ExactSum`), the number of values summed
and the number left out. Means are therefore independent of batch order and of how the data were
sharded: merging accumulators of shards, processes or seeds gives bit-identical results to one
pass, and :meth:`MetricAccumulator.state_dict` is plain JSON.

Rules:

* ``update(per_agent, groups=None, mask=None)``: ``per_agent`` maps metric names to ``[N]``
  values; ``mask [N]`` bool selects the rows that count (default: all); ``groups`` maps a grouping
  name (``"object_type"``, ``"category"``, ``"difficulty"``, ...) to ``[N]`` labels, which are
  compared as strings (``str(label)``; see :func:`track_category_labels` for readable
  categories).
* **NaN values are left out of a metric's mean and counted** (``omitted``). This is how agents
  without any valid ground-truth step drop out: the metric functions return NaN for them.
* **+inf values count**: the metric functions give +inf to an agent whose kept predictions are
  all non-finite, and the mean then is +inf, so broken predictions can never improve a score.
  (-inf is not a metric value; it is omitted like NaN.)
* ``compute()`` returns ``{"overall": cell, "by": {group: {label: cell}}}`` where a cell is
  ``{"n": rows, metric: mean, ...}``; a mean with no finite value is NaN.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from torch import Tensor

from trajbench.metrics.exact import ExactSum
from trajbench.scene import TrackCategory

STATE_VERSION = 1

ArrayLike = Tensor | np.ndarray | Sequence


@dataclass
class _Stat:
    total: ExactSum = field(default_factory=ExactSum)
    count: int = 0
    omitted: int = 0
    infinite: int = 0

    def add(self, values: np.ndarray) -> None:
        finite = np.isfinite(values)
        kept = values[finite]
        posinf = int(np.isposinf(values).sum())
        self.total = self.total + ExactSum.of(kept)
        self.count += len(kept)
        self.infinite += posinf
        self.omitted += len(values) - len(kept) - posinf

    def merge(self, other: _Stat) -> None:
        self.total = self.total + other.total
        self.count += other.count
        self.omitted += other.omitted
        self.infinite += other.infinite

    def mean(self) -> float:
        return float("inf") if self.infinite else self.total.mean(self.count)


@dataclass
class _Cell:
    n: int = 0
    stats: dict[str, _Stat] = field(default_factory=dict)

    def add(self, metrics: Mapping[str, np.ndarray], rows: np.ndarray) -> None:
        self.n += int(rows.sum()) if rows.dtype == bool else len(rows)
        for name, values in metrics.items():
            self.stats.setdefault(name, _Stat()).add(values[rows])


def _to_numpy(values: ArrayLike) -> np.ndarray:
    if isinstance(values, Tensor):
        return values.detach().cpu().numpy()
    return np.asarray(values)


def track_category_labels(categories: ArrayLike) -> np.ndarray:
    """``[N]`` lower-case names (``focal``, ``scored``, ...) of integer track categories."""
    cats = _to_numpy(categories).astype(np.int64)
    names = np.array([c.name.lower() for c in sorted(TrackCategory)])
    if cats.size and (cats.min() < 0 or cats.max() >= len(names)):
        raise ValueError("track categories must be TrackCategory values 0..3")
    return names[cats]


class MetricAccumulator:
    """Exact running means of per-agent metrics, overall and by group; see the module docs."""

    def __init__(self) -> None:
        self._cells: dict[tuple[str | None, str | None], _Cell] = {}

    def _cell(self, group: str | None, label: str | None) -> _Cell:
        return self._cells.setdefault((group, label), _Cell())

    def update(
        self,
        per_agent: Mapping[str, ArrayLike],
        groups: Mapping[str, ArrayLike] | None = None,
        mask: ArrayLike | None = None,
    ) -> None:
        """Add one batch: ``per_agent {name: [N]}``, optional ``groups {name: [N] labels}``."""
        metrics = {
            name: _to_numpy(v).astype(np.float64).reshape(-1) for name, v in per_agent.items()
        }
        sizes = {len(v) for v in metrics.values()}
        if len(sizes) > 1:
            raise ValueError(f"per-agent metrics differ in length: {sorted(sizes)}")
        n = sizes.pop() if sizes else (len(_to_numpy(mask)) if mask is not None else 0)
        rows = np.ones(n, dtype=bool) if mask is None else _to_numpy(mask).astype(bool).reshape(-1)
        if len(rows) != n:
            raise ValueError(f"mask has {len(rows)} rows, metrics have {n}")
        self._cell(None, None).add(metrics, rows)
        for group, labels in (groups or {}).items():
            lab = _to_numpy(labels).reshape(-1)
            if len(lab) != n:
                raise ValueError(f"group {group!r} has {len(lab)} labels, metrics have {n}")
            lab = lab.astype(str)
            uniq, inverse = np.unique(lab[rows], return_inverse=True)
            selected = np.flatnonzero(rows)
            for i, label in enumerate(uniq):
                self._cell(group, str(label)).add(metrics, selected[inverse == i])

    def merge(self, other: MetricAccumulator) -> MetricAccumulator:
        """Add ``other``'s sums and counts into this accumulator (exact); returns ``self``."""
        for key, cell in other._cells.items():
            mine = self._cell(*key)
            mine.n += cell.n
            for name, stat in cell.stats.items():
                mine.stats.setdefault(name, _Stat()).merge(stat)
        return self

    @staticmethod
    def _means(cell: _Cell) -> dict[str, float]:
        out: dict[str, float] = {"n": cell.n}
        for name in sorted(cell.stats):
            out[name] = cell.stats[name].mean()
        return out

    def compute(self) -> dict[str, Any]:
        """``{"overall": {"n", metric: mean}, "by": {group: {label: {"n", metric: mean}}}}``."""
        overall = self._cells.get((None, None), _Cell())
        by: dict[str, dict[str, dict[str, float]]] = {}
        for (group, label), cell in sorted(self._cells.items(), key=_key_order):
            if group is not None and label is not None:  # (None, None) is the overall cell
                by.setdefault(group, {})[label] = self._means(cell)
        return {"overall": self._means(overall), "by": by}

    def omitted(self) -> dict[str, Any]:
        """Same layout as :meth:`compute`, with the number of non-finite values left out."""

        def counts(cell: _Cell) -> dict[str, int]:
            return {name: cell.stats[name].omitted for name in sorted(cell.stats)}

        overall = self._cells.get((None, None), _Cell())
        by: dict[str, dict[str, dict[str, int]]] = {}
        for (group, label), cell in sorted(self._cells.items(), key=_key_order):
            if group is not None and label is not None:
                by.setdefault(group, {})[label] = counts(cell)
        return {"overall": counts(overall), "by": by}

    def state_dict(self) -> dict[str, Any]:
        """Plain-JSON state (exact sums as ``[decimal mantissa string, exponent]``)."""
        cells = []
        for (group, label), cell in sorted(self._cells.items(), key=_key_order):
            stats = {
                name: {
                    "sum": cell.stats[name].total.to_json(),
                    "count": cell.stats[name].count,
                    "omitted": cell.stats[name].omitted,
                    "infinite": cell.stats[name].infinite,
                }
                for name in sorted(cell.stats)
            }
            cells.append({"group": group, "label": label, "n": cell.n, "metrics": stats})
        return {"version": STATE_VERSION, "cells": cells}

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> MetricAccumulator:
        """Rebuild an accumulator from :meth:`state_dict` output."""
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"unsupported accumulator state version {state.get('version')!r}")
        acc = cls()
        for entry in state["cells"]:
            cell = acc._cell(entry["group"], entry["label"])
            cell.n = int(entry["n"])
            for name, stat in entry["metrics"].items():
                cell.stats[name] = _Stat(
                    ExactSum.from_json(stat["sum"]), int(stat["count"]), int(stat["omitted"]),
                    int(stat.get("infinite", 0)),
                )
        return acc


def _key_order(item: tuple[tuple[str | None, str | None], _Cell]) -> tuple[str, str]:
    group, label = item[0]
    return ("" if group is None else "~" + group, "" if label is None else label)


def mean_over(values: ArrayLike) -> float:
    """Exact (correctly rounded) mean of the finite entries of ``values``; NaN if there are none."""
    arr = _to_numpy(values).astype(np.float64).reshape(-1)
    arr = arr[np.isfinite(arr)]
    return ExactSum.of(arr).mean(len(arr))


__all__ = ["MetricAccumulator", "mean_over", "track_category_labels"]
