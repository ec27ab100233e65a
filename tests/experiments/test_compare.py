"""`trajbench compare` at a tiny size: rows, efficiency columns and the difficulty breakdowns."""

from __future__ import annotations

import json

import pytest

from trajbench.cli import main
from trajbench.experiments.compare import DEFAULT_PREDICTORS, compare_spec


def test_spec_adds_the_defaults_once():
    spec = compare_spec(["dgfnet_scene_base", "dgfnet"])
    assert [r.predictor for r in spec.rows] == ["dgfnet_scene_base", "dgfnet",
                                                "constant_velocity", "lanegcn"]
    assert [r.predictor for r in compare_spec(["dgfnet"], with_defaults=False).rows] == ["dgfnet"]
    assert set(DEFAULT_PREDICTORS) <= {r.predictor for r in compare_spec([]).rows}
    with pytest.raises(KeyError):
        compare_spec(["no_such_predictor"])


def test_the_reference_row_defaults_to_dgfnet_and_must_be_compared():
    assert compare_spec(["dgfnet_scene_base"]).reference == "dgfnet"
    assert compare_spec(["dgfnet_scene_base"], with_defaults=False).reference == \
        "dgfnet_scene_base"
    assert compare_spec(["dgfnet_scene_base"], reference="lanegcn").reference == "lanegcn"
    with pytest.raises(ValueError, match="--reference 'dgfnet_sff' is not one of"):
        compare_spec(["dgfnet_scene_base"], reference="dgfnet_sff")


def test_compare_end_to_end(tmp_path, capsys):
    code = main(["compare", "--predictors", "dgfnet_scene_base", "constant_velocity",
                 "--no-defaults", "--workdir", str(tmp_path / "work"), "--results",
                 str(tmp_path / "results"), "--epochs", "1", "--batch-size", "4",
                 "--train-scenes", "8", "--val-scenes", "6", "--no-progress",
                 "--precision", "fp32",  # smoke's own precision is auto: the same on every CPU
                 "--reference", "constant_velocity", "--resamples", "2000"])
    assert code == 0
    data = json.loads((tmp_path / "results" / "compare-synthetic-smoke.json").read_text())
    rows = {r["label"]: r for r in data["rows"]}
    # every row against --reference, with the verdicts in the printed summary
    assert data["reference"] == "constant_velocity" and data["statistics"]["resamples"] == 2000
    delta = rows["dgfnet_scene_base"]["vs_reference"]["min_fde_k6"]
    assert delta["estimate"] == pytest.approx(rows["dgfnet_scene_base"]["mean"]["min_fde_k6"]
                                              - rows["constant_velocity"]["mean"]["min_fde_k6"])
    assert delta["scenarios"] == 6 and delta["low"] <= delta["estimate"] <= delta["high"]
    assert "parameters" not in rows["dgfnet_scene_base"]["vs_reference"]  # no per-scene values
    printed = capsys.readouterr().out
    assert "Against constant_velocity (row - constant_velocity; 95 % intervals" in printed
    assert f"minFDE6 {delta['estimate']:+.3f} [{delta['low']:+.3f}, {delta['high']:+.3f}] " \
           f"{delta['verdict']}" in printed
    many = data["statistics"]["many_comparisons"]
    assert many["family"] == len(rows["dgfnet_scene_base"]["vs_reference"]) > 1
    assert (f"Many comparisons (Holm's correction over the table's {many['family']} "
            f"verdicts, family-wise 5 %") in printed
    assert set(rows) == {"dgfnet_scene_base", "constant_velocity"}
    assert rows["dgfnet_scene_base"]["mean"]["parameters"] == 1_894_435
    assert rows["constant_velocity"]["mean"]["parameters"] == 0
    assert all(r["mean"]["latency_b1_ms"] > 0 for r in rows.values())
    hard = data["hardest_by_cv_error"]
    assert hard["sizes"]["all"] == 6 and hard["sizes"]["top 1%"] == 1
    for label, row in hard["rows"].items():
        assert row["mean"]["all"] == pytest.approx(rows[label]["mean"]["min_fde_k6"], rel=1e-9)
    bins = data["by_difficulty"]["constant_velocity"]
    assert bins and all(v >= 0 for v in bins.values())
    md = (tmp_path / "results" / "compare-synthetic-smoke.md").read_text()
    assert "minFDE6 by difficulty" in md and "hardest scenes" in md
    assert data["scene_plots"] == ["compare-synthetic-smoke-scene-0.png",
                                   "compare-synthetic-smoke-scene-1.png"]
    for name in data["scene_plots"]:
        png = tmp_path / "results" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
        assert f"]({name})" in md
