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

**Strict JSON.** Everything written here (and by ``trajbench score``) goes through
`dumps_strict`: no ``NaN`` / ``Infinity`` tokens. A non-finite float (e.g. the +inf minFDE of a
broken prediction, the NaN mean of an empty cell) is written as ``null``, and the top-level key
``non_finite_values`` (`NON_FINITE_KEY`) says which were which: ``{"inf" | "-inf" | "nan":
{JSON pointer of the container: [keys / list indices]}}``. `restore_non_finite` (used by
`EvalMetrics.read`) puts the floats back, so a file reads back to the values that were scored.
Older files with ``NaN`` / ``Infinity`` tokens still read.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trajbench.io import atomic_write_text

METRICS_FORMAT = "trajbench-metrics/1"
#: the protocols an evaluation may hold, in file order
PROTOCOL_KEYS = ("av1", "av2", "av2_multi")
#: top-level key listing the non-finite floats that a strict file writes as null
NON_FINITE_KEY = "non_finite_values"


def _kind(value: float) -> str:
    return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")


def _pointer(path: tuple[str | int, ...]) -> str:
    """The JSON pointer (RFC 6901) of a path of dict keys / list indices."""
    return "".join("/" + str(p).replace("~", "~0").replace("/", "~1") for p in path)


def json_safe(obj: Any, found: dict[str, dict[str, list]] | None = None,
              path: tuple[str | int, ...] = ()) -> Any:
    """A copy of `obj` that ``json.dumps(..., allow_nan=False)`` accepts.

    Numpy scalars and arrays become Python numbers and lists, tuples become lists, and every
    non-finite float becomes None; with `found`, each one is recorded as
    ``found[kind][pointer of its container]`` += [its key or list index] (kind: "inf", "-inf"
    or "nan").
    """
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        if found is not None and path:
            found.setdefault(_kind(obj), {}).setdefault(_pointer(path[:-1]), []).append(path[-1])
        return None
    if isinstance(obj, Mapping):
        return {k: json_safe(v, found, (*path, str(k))) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        if all(type(v) is float and math.isfinite(v) for v in obj):  # fast path: plain numbers
            return list(obj)
        return [json_safe(v, found, (*path, i)) for i, v in enumerate(obj)]
    return obj


def strict_json(obj: Mapping[str, Any]) -> dict[str, Any]:
    """`json_safe` of a document, plus `NON_FINITE_KEY` when some value was not finite."""
    found: dict[str, dict[str, list]] = {}
    out = json_safe({k: v for k, v in obj.items() if k != NON_FINITE_KEY}, found)
    if found:
        out[NON_FINITE_KEY] = found
    return out


def dumps_strict(obj: Mapping[str, Any], **kwargs: Any) -> str:
    """``json.dumps`` of `strict_json` (``allow_nan=False``: it cannot emit NaN / Infinity)."""
    return json.dumps(strict_json(obj), allow_nan=False, **kwargs)


def restore_non_finite(doc: dict[str, Any]) -> dict[str, Any]:
    """Inverse of `strict_json`: puts the recorded non-finite floats back (in place)."""
    found = doc.pop(NON_FINITE_KEY, None)
    if not isinstance(found, dict):
        return doc
    values = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}
    for kind, containers in found.items():
        for pointer, keys in dict(containers).items():
            node: Any = doc
            for token in pointer.split("/")[1:]:
                token = token.replace("~1", "/").replace("~0", "~")
                node = node[int(token)] if isinstance(node, list) else node[token]
            for key in keys:
                node[key] = values[kind]
    return doc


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
        atomic_write_text(path, dumps_strict(self.to_dict(), indent=1))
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
        try:
            restore_non_finite(data)
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise MetricsFileError(f"{path}: bad {NON_FINITE_KEY!r} ({exc!r})") from None
        return cls.from_dict(data, str(path))
