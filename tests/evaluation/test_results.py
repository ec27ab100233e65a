"""`EvalMetrics`: metrics.json written from and read into a dataclass; old files still load."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trajbench.evaluation.results import (
    EvalMetrics,
    MetricsFileError,
    dumps_strict,
    json_safe,
    restore_non_finite,
    strict_json,
)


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


def _no_constants(token: str):
    raise AssertionError(f"non-strict JSON token {token}")


def test_strict_file_round_trips_non_finite_values(tmp_path):
    inf, nan = float("inf"), float("nan")
    scores = _scores(["b", "a", "c"], [2.0, inf, 4.0])
    scores["breakdowns"]["difficulty"]["hard"]["min_fde_k6"] = inf
    scores["breakdowns"]["difficulty"]["easy"]["min_ade_k6"] = nan
    scores["per_scenario"]["cv_fde"] = [3.0, nan, -inf]
    scores["non_finite_tracks"] = {"min_fde_k6": 1}
    metrics = EvalMetrics(provenance={"dataset": "av1", "split": "val", "predictor": "cv"},
                          protocol="av1", scores={"av1": scores}, num_scenarios=3)
    path = metrics.write(tmp_path / "metrics.json")
    data = json.loads(path.read_text(), parse_constant=_no_constants)
    assert data["metrics"]["min_fde_k6"] is None and data["av1"]["metrics"]["min_fde_k6"] is None
    assert data["av1"]["per_scenario"]["min_fde_k6"] == [2.0, None, 4.0]
    assert data["non_finite_values"] == {
        "inf": {"/metrics": ["min_fde_k6"], "/av1/metrics": ["min_fde_k6"],
                "/av1/breakdowns/difficulty/hard": ["min_fde_k6"],
                "/av1/per_scenario/min_fde_k6": [1]},
        "nan": {"/av1/breakdowns/difficulty/easy": ["min_ade_k6"],
                "/av1/per_scenario/cv_fde": [1]},
        "-inf": {"/av1/per_scenario/cv_fde": [2]}}
    back = EvalMetrics.read(path)
    assert back.metrics["min_fde_k6"] == inf
    assert back.breakdown("difficulty")["hard"]["min_fde_k6"] == inf
    assert np.isnan(back.breakdown("difficulty")["easy"]["min_ade_k6"])
    np.testing.assert_array_equal(back.per_scenario("min_fde_k6")[1], [2.0, inf, 4.0])
    np.testing.assert_array_equal(back.per_scenario("cv_fde")[1], [3.0, nan, -inf])
    assert "non_finite_values" not in back.to_dict()


def test_json_safe_and_pointer_escapes():
    doc = {"a/b": {"~x": [1.0, float("inf")]}, "n": np.float32(2.5), "i": np.int64(3),
           "arr": np.array([np.nan, 1.0]), "t": (1, 2)}
    text = dumps_strict(doc)
    data = json.loads(text, parse_constant=_no_constants)
    assert data["a/b"]["~x"] == [1.0, None] and data["n"] == 2.5 and data["i"] == 3
    assert data["arr"] == [None, 1.0] and data["t"] == [1, 2]
    assert data["non_finite_values"] == {"inf": {"/a~1b/~0x": [1]}, "nan": {"/arr": [0]}}
    back = restore_non_finite(data)
    assert back["a/b"]["~x"] == [1.0, float("inf")] and np.isnan(back["arr"][0])
    assert json_safe({"x": float("nan")}) == {"x": None}
    assert strict_json({"x": 1.0}) == {"x": 1.0}  # nothing to list


def test_files_with_nan_tokens_still_read(tmp_path):
    legacy = {"provenance": {}, "num_scenarios": 3, "protocol": "av1",
              "av1": _scores(["a", "b", "c"], [1.0, float("inf"), 3.0])}
    (tmp_path / "metrics.json").write_text(json.dumps(legacy))
    assert "Infinity" in (tmp_path / "metrics.json").read_text()
    assert EvalMetrics.read(tmp_path / "metrics.json").aligned(np.array(["b"])).tolist() == [
        float("inf")]
