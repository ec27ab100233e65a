"""`EvalMetrics`: the scores of one evaluation, as written to and read from ``metrics.json``.

An evaluation scores a prediction store under every protocol its data supports (AV1: ``av1``;
AV2: ``av2`` single-agent and ``av2_multi`` multi-world); ``protocol`` names the headline one.
Each protocol's scores are the dict of `trajbench.evaluation.scoring.score_store` (overall
``metrics``, ``breakdowns``, ``per_scenario`` arrays, ...). Consumers (tables, comparisons,
hard-sample rankings) read them through `per_scenario` and `breakdown` instead of walking
string keys.

File layout (``format`` ``trajbench-metrics/1``)::

    {"format", "provenance": {...}, "protocol": "av1", "metrics": {headline overall metrics},
     "av1": score_store(...), ["av2": ..., "av2_multi": ...],
     "num_scenarios", "ground_truth_failures": [...], "skipped_scenarios": [...], "seconds"}

Files written before ``format`` existed have the same keys without ``format`` and
``skipped_scenarios``; they load with an empty skipped list.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trajbench.io import atomic_write_text

METRICS_FORMAT = "trajbench-metrics/1"
#: the protocols an evaluation may hold, in file order
PROTOCOL_KEYS = ("av1", "av2", "av2_multi")


class MetricsFileError(ValueError):
    """A ``metrics.json`` that is not an evaluation's (the message names the file)."""


@dataclass
class EvalMetrics:
    """The scores of one evaluation (module docstring).

    ``scores`` maps protocol → `score_store` result; ``skipped_scenarios`` lists the scenarios
    that preprocessing could not read (``{"source", "reason"}``), ``ground_truth_failures`` those
    whose ground truth failed to load: both are reported beside the numbers, never dropped.
    """

    provenance: dict[str, Any]
    protocol: str
    scores: dict[str, dict[str, Any]]
    num_scenarios: int
    ground_truth_failures: list[dict[str, str]] = field(default_factory=list)
    skipped_scenarios: list[dict[str, str]] = field(default_factory=list)
    seconds: float = 0.0

    def __post_init__(self) -> None:
        if self.protocol not in self.scores:
            raise ValueError(f"headline protocol {self.protocol!r} has no scores "
                             f"(have {sorted(self.scores)})")

    @property
    def metrics(self) -> dict[str, float]:
        """The headline protocol's overall metrics (e.g. ``min_fde_k6``)."""
        return dict(self.scores[self.protocol]["metrics"])

    def protocol_scores(self, protocol: str | None = None) -> dict[str, Any]:
        name = protocol or self.protocol
        if name not in self.scores:
            raise KeyError(f"no {name!r} scores in this evaluation (have {sorted(self.scores)})")
        return self.scores[name]

    def per_scenario(self, key: str = "min_fde_k6",
                     protocol: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(scenario_ids [S] str, values [S] float64)`` of one per-scenario metric."""
        per = self.protocol_scores(protocol)["per_scenario"]
        if key not in per:
            known = ", ".join(k for k in per if k != "scenario_ids")
            raise KeyError(f"no per-scenario {key!r} (have {known})")
        return np.asarray(per["scenario_ids"]).astype(str), np.asarray(per[key], np.float64)

    def aligned(self, ids: np.ndarray, key: str = "min_fde_k6",
                protocol: str | None = None) -> np.ndarray:
        """The per-scenario `key` in the order of `ids` ``[S]``; every id must be present."""
        own_ids, values = self.per_scenario(key, protocol)
        lookup = dict(zip(own_ids.tolist(), values.tolist(), strict=True))
        missing = [i for i in np.asarray(ids).astype(str).tolist() if i not in lookup]
        if missing:
            raise ValueError(f"no per-scenario {key} for {len(missing)} scenarios "
                             f"(e.g. {missing[0]})")
        return np.array([lookup[i] for i in np.asarray(ids).astype(str).tolist()])

    def breakdown(self, name: str, protocol: str | None = None) -> dict[str, dict[str, float]]:
        """One breakdown (``"difficulty"``, ``"city"``, ...): bin label → metrics with ``n``."""
        by = self.protocol_scores(protocol)["breakdowns"]
        if name not in by:
            raise KeyError(f"no {name!r} breakdown (have {sorted(by)})")
        return dict(by[name])

    # ---- file ---------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"format": METRICS_FORMAT, "provenance": self.provenance,
                               "protocol": self.protocol, "metrics": self.metrics}
        out.update({p: self.scores[p] for p in PROTOCOL_KEYS if p in self.scores})
        out.update({"num_scenarios": self.num_scenarios,
                    "ground_truth_failures": self.ground_truth_failures,
                    "skipped_scenarios": self.skipped_scenarios, "seconds": self.seconds})
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "metrics") -> EvalMetrics:
        fmt = data.get("format", METRICS_FORMAT)
        if fmt != METRICS_FORMAT:
            raise MetricsFileError(f"{source}: format {fmt!r}, this trajbench reads "
                                   f"{METRICS_FORMAT!r}")
        try:
            return cls(provenance=dict(data["provenance"]), protocol=str(data["protocol"]),
                       scores={p: data[p] for p in PROTOCOL_KEYS if p in data},
                       num_scenarios=int(data["num_scenarios"]),
                       ground_truth_failures=list(data.get("ground_truth_failures", [])),
                       skipped_scenarios=list(data.get("skipped_scenarios", [])),
                       seconds=float(data.get("seconds", 0.0)))
        except (KeyError, TypeError, ValueError) as exc:
            raise MetricsFileError(f"{source}: not an evaluation's metrics file ({exc})") from None

    def write(self, path: str | Path) -> Path:
        path = Path(path)
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1, default=float))
        return path

    @classmethod
    def read(cls, path: str | Path) -> EvalMetrics:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise MetricsFileError(f"{path}: cannot read evaluation metrics: {exc}") from None
        if not isinstance(data, dict):
            raise MetricsFileError(f"{path}: not an evaluation's metrics file")
        return cls.from_dict(data, str(path))
