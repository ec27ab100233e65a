"""`EvalMetrics`: metrics.json written from and read into a dataclass; old files still load."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trajbench.evaluation.results import EvalMetrics, MetricsFileError


def _scores(ids: list[str], fde: list[float]) -> dict:
    return {"protocol": "av1", "metrics": {"min_fde_k6": float(np.mean(fde)), "n": len(ids)},
            "breakdowns": {"difficulty": {"easy": {"min_fde_k6": 1.0, "n": 2},
                                          "hard": {"min_fde_k6": 4.0, "n": 1}}},
            "per_scenario": {"scenario_ids": ids, "min_fde_k6": fde, "cv_fde": [3, 1, 2]}}


def _metrics() -> EvalMetrics:
    return EvalMetrics(provenance={"dataset": "av1", "split": "val", "predictor": "cv"},
                       protocol="av1", scores={"av1": _scores(["b", "a", "c"], [2.0, 1.0, 4.0])},
                       num_scenarios=3, skipped_scenarios=[{"source": "x.csv", "reason": "bad"}],
                       seconds=1.5)


def test_round_trip_through_the_file(tmp_path):
    metrics = _metrics()
    path = metrics.write(tmp_path / "metrics.json")
    back = EvalMetrics.read(path)
    assert back == metrics
    data = json.loads(path.read_text())
    assert data["format"] == "trajbench-metrics/1" and data["metrics"]["min_fde_k6"] == 7 / 3
    assert data["skipped_scenarios"] == [{"source": "x.csv", "reason": "bad"}]


def test_typed_accessors():
    metrics = _metrics()
    ids, values = metrics.per_scenario("min_fde_k6")
    assert ids.tolist() == ["b", "a", "c"] and values.dtype == np.float64
    assert metrics.aligned(np.array(["a", "b", "c"])).tolist() == [1.0, 2.0, 4.0]
    assert metrics.aligned(np.array(["c"]), "cv_fde").tolist() == [2.0]
    assert metrics.breakdown("difficulty")["hard"] == {"min_fde_k6": 4.0, "n": 1}
    with pytest.raises(KeyError, match="no per-scenario 'nope' \\(have min_fde_k6, cv_fde\\)"):
        metrics.per_scenario("nope")
    with pytest.raises(ValueError, match="no per-scenario min_fde_k6 for 1 scenarios"):
        metrics.aligned(np.array(["a", "zz"]))
    with pytest.raises(KeyError, match="no 'city' breakdown"):
        metrics.breakdown("city")
    with pytest.raises(KeyError, match="no 'av2' scores"):
        metrics.per_scenario("min_fde_k6", protocol="av2")


def test_files_written_before_the_format_field_still_load(tmp_path):
    legacy = {"provenance": {"dataset": "av1"}, "num_scenarios": 3,
              "ground_truth_failures": [], "av1": _scores(["a", "b", "c"], [1.0, 2.0, 3.0]),
              "protocol": "av1", "metrics": {"min_fde_k6": 2.0}, "seconds": 0.1}
    (tmp_path / "metrics.json").write_text(json.dumps(legacy))
    metrics = EvalMetrics.read(tmp_path / "metrics.json")
    assert metrics.skipped_scenarios == [] and metrics.metrics["min_fde_k6"] == 2.0


@pytest.mark.parametrize("text, message", [
    ("{not json", "cannot read evaluation metrics"),
    ("[1, 2]", "not an evaluation's metrics file"),
    ('{"provenance": {}}', "not an evaluation's metrics file"),
    ('{"format": "other/9", "protocol": "av1"}', "format 'other/9'"),
])
def test_bad_files_are_refused_naming_the_file(tmp_path, text, message):
    path = tmp_path / "metrics.json"
    path.write_text(text)
    with pytest.raises(MetricsFileError, match=message) as info:
        EvalMetrics.read(path)
    assert str(path) in str(info.value)
