"""`trajbench.evaluation.stats_report` on real evaluations: constant velocity and a variant with
other speed factors on the 19 real AV2 val samples (and the one-scene fixture-variant split)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from trajbench.evaluation.statistics import (
    Bootstrap,
    compare_rows,
    holm,
    row_interval,
    scenario_values,
)
from trajbench.evaluation.stats_report import (
    StatsError,
    build_report,
    load_inputs,
    parse_input,
    published_checks,
    run_name,
)

VARIANT = {"speed_factors": [1.0, 1.0, 1.0, 0.8, 1.2, 0.5]}
HEADLINE = ["brier_min_fde_k6", "min_fde_k6", "min_ade_k6", "miss_k6"]


@pytest.fixture(scope="module")
def evals(av2_root, tmp_path_factory) -> dict[str, Path]:
    """Evaluation folders: ``cv``, ``fast`` (other speed factors) on val, ``first10`` (``cv``
    on the first 10 val scenes), ``fv`` on the fixture-variant split (one scene); one feature
    cache for all."""
    from trajbench.engine import evaluate
    from trajbench.engine.requests import EvalRequest

    base = tmp_path_factory.mktemp("stats-report")
    out = {}
    for name, split, overrides, limit in (("cv", "val", {}, None), ("fast", "val", VARIANT, None),
                                          ("first10", "val", {}, 10),
                                          ("fv", "fixture-variant", {}, None)):
        out[name] = base / name
        evaluate(EvalRequest(out=out[name], predictor="constant_velocity", dataset="av2",
                             root=av2_root, split=split, overrides=overrides, limit=limit,
                             progress=False))
    return out


def _metrics(folder: Path) -> dict:
    return json.loads((folder / "metrics.json").read_text())


def _with_seed(folder: Path, dest: Path, seed: int | None) -> Path:
    """A copy of an evaluation's metrics.json whose provenance records `seed` (as ``eval
    --run`` records its run's seed)."""
    data = _metrics(folder)
    if seed is not None:
        data["provenance"]["extra"]["seed"] = seed
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "metrics.json").write_text(json.dumps(data))
    return dest


def test_parse_input_labels_and_run_names(tmp_path):
    assert parse_input("mine=runs/a,runs/b").label == "mine"
    spec = parse_input("runs/a-s0/eval-val,runs/a-s1/eval-val")
    assert spec.paths == (Path("runs/a-s0/eval-val"), Path("runs/a-s1/eval-val"))
    assert spec.label == "a-s0,a-s1"
    assert run_name(Path("x/cv/metrics.json")) == "cv"
    assert run_name(Path("x/cv/predictions.parquet")) == "cv"
    odd = tmp_path / "k=v"
    odd.mkdir()
    assert parse_input(str(odd)).paths == (odd,)  # an existing path is never a label


def test_the_difference_is_the_difference_of_the_official_metrics(evals):
    report = build_report([str(evals["cv"]), str(evals["fast"])])
    assert report.metrics == HEADLINE and report.protocol == "av2" and report.scenarios == 19
    official = {k: _metrics(evals[k])["metrics"] for k in ("cv", "fast")}
    (later, earlier, diffs), = report.pairs
    assert (later, earlier) == ("fast", "cv")
    for m in HEADLINE:
        assert diffs[m].estimate == pytest.approx(official["fast"][m] - official["cv"][m],
                                                  rel=0, abs=1e-12)
        assert report.intervals["cv"][m].estimate == pytest.approx(official["cv"][m], abs=1e-12)
        assert report.intervals["cv"][m].sources == "scenarios"
    # the gap in minADE is resolved (worse), the miss rates are the same
    assert diffs["min_ade_k6"].verdict == "worse"
    assert diffs["miss_k6"].verdict == "not resolved"


def test_holm_covers_every_pair_and_metric_of_the_report(evals):
    report = build_report([str(evals["cv"]), str(evals["fast"])])
    (_, _, diffs), = report.pairs
    p = [diffs[m].p_value for m in HEADLINE]
    adjusted = holm(p)
    data = report.to_dict()
    assert data["holm"]["tests"] == len(HEADLINE) and data["holm"]["family_level"] == 0.95
    for m, a in zip(HEADLINE, adjusted, strict=True):
        entry = data["pairs"][0]["metrics"][m]
        assert entry["p_value"] == diffs[m].p_value
        assert entry["holm_p_value"] == pytest.approx(a, rel=1e-15)
        assert entry["stays_resolved_after_holm"] is (
            diffs[m].verdict in ("better", "worse") and bool(a < 0.05))
    text = report.text()
    assert "after Holm (4 tests)" in text
    assert "after Holm: whether a resolved verdict stays resolved" in " ".join(text.split())
    minade = next(line for line in text.splitlines()
                  if line.startswith("| fast vs cv") and "| min_ade_k6" in line)
    stays = data["pairs"][0]["metrics"]["min_ade_k6"]["stays_resolved_after_holm"]
    assert f"| {'worse' if stays else 'not resolved'} " in minade.split("worse", 1)[1]
    one = build_report([str(evals["cv"]), str(evals["fast"])], metrics=["min_fde_k6"])
    header = next(line for line in one.text().splitlines() if line.startswith("| pair"))
    assert "after Holm" not in header  # one test: the correction changes nothing


def test_the_shared_bootstrap_gives_the_numbers_of_a_fresh_one(evals):
    """One weight pass for the report, the same intervals as drawing the weights per call."""
    scores = {k: _metrics(evals[k])["av2"] for k in ("cv", "fast")}
    rows = {k: {0: scenario_values(s, "min_fde_k6", k)} for k, s in scores.items()}
    fresh = Bootstrap(19, 2000, 3)
    shared = Bootstrap(19, 2000, 3)
    shared.precompute([[rows["cv"][0]], [rows["fast"][0]]])
    assert row_interval(rows["cv"], shared) == row_interval(rows["cv"], fresh)
    assert compare_rows(rows["fast"], rows["cv"], shared) == compare_rows(
        rows["fast"], rows["cv"], fresh)
    report = build_report([str(evals["cv"]), str(evals["fast"])], metrics=["min_fde_k6"],
                          resamples=2000, seed=3)
    assert report.pairs[0][2]["min_fde_k6"] == compare_rows(rows["fast"], rows["cv"], fresh)


def test_run_folders_and_metrics_files_read_the_same_evaluation(evals, tmp_path):
    run = tmp_path / "run-s0"
    shutil.copytree(evals["cv"], run / "eval-val")
    (run / "config.json").write_text(json.dumps({"run_id": "x", "spec": {"seed": 7}}))
    inputs, protocol = load_inputs([str(run), str(evals["fast"] / "metrics.json")])
    assert protocol == "av2" and [i.label for i in inputs] == ["run-s0", "fast"]
    assert inputs[0].runs[0].kind == "run" and inputs[0].seeds == [7]  # the run's config
    assert inputs[1].runs[0].kind == "metrics"
    a = build_report([str(run), str(evals["fast"] / "metrics.json")])
    b = build_report([str(evals["cv"]), str(evals["fast"])])
    assert a.pairs[0][2] == b.pairs[0][2]
    # two evaluations in the run folder: --split picks one, none is a one-line refusal
    shutil.copytree(evals["fv"], run / "eval-fixture-variant")
    with pytest.raises(StatsError, match=r"2 evaluations in this run folder "
                                         r"\(eval-fixture-variant, eval-val\): pick one with "
                                         r"--split"):
        load_inputs([str(run), str(evals["fast"])])
    inputs, _ = load_inputs([str(run), str(evals["fast"])], split="val")
    assert inputs[0].runs[0].source == run / "eval-val" / "metrics.json"


def test_seeds_come_from_the_provenance_else_the_position(evals, tmp_path):
    s3 = _with_seed(evals["cv"], tmp_path / "s3", 3)
    s5 = _with_seed(evals["fast"], tmp_path / "s5", 5)
    inputs, _ = load_inputs([f"mine={s3},{s5}", str(evals["cv"])])
    assert inputs[0].label == "mine" and inputs[0].seeds == [3, 5]
    assert inputs[0].seed_source == "recorded"
    inputs, _ = load_inputs([f"{s3},{evals['fast']}", str(evals["cv"])])
    assert inputs[0].seeds == [0, 1] and inputs[0].seed_source == "position"
    again = _with_seed(evals["fast"], tmp_path / "again", 3)
    with pytest.raises(StatsError, match="both record seed 3"):
        load_inputs([f"{s3},{again}", str(evals["cv"])])
    report = build_report([f"mine={s3},{s5}", str(evals["cv"])], metrics=["min_ade_k6"])
    assert report.intervals["mine"]["min_ade_k6"].sources == "seeds and scenarios"
    # the one-seed input borrows the two-seed input's seed spread, and the pair says so
    assert report.pairs[0][2]["min_ade_k6"].sources == (
        "seeds and scenarios (the one-seed side's seed spread taken as the other side's)")


def test_refusals_are_one_line(evals, tmp_path):
    def refused(texts, **kwargs) -> str:
        with pytest.raises(StatsError) as info:
            build_report(texts, **kwargs)
        text = str(info.value)
        assert "\n" not in text
        return text

    assert "at least 2 inputs, got 1" in refused([str(evals["cv"])])
    text = refused([str(evals["cv"]), str(evals["fv"])])
    assert text == ("cv is av2 val and fv is av2 fixture-variant (provenance): compare runs of "
                    "the same dataset and split")
    assert refused([str(evals["cv"]), str(tmp_path / "nope")]).endswith(
        "nope: no such file or folder")
    assert "has no av2 metric 'min_fde_k7'" in refused(
        [str(evals["cv"]), str(evals["fast"])], metrics=["min_fde_k7"])
    bad = tmp_path / "bad" / "metrics.json"
    bad.parent.mkdir()
    bad.write_text("{not json")
    assert "cannot read evaluation metrics" in refused([str(evals["cv"]), str(bad)])
    store = evals["fast"] / "predictions.parquet"
    assert "is a prediction store: scoring it against ground truth needs --dataset and --root" \
        in refused([str(evals["cv"]), str(store)])
    # another headline protocol: refused unless one is chosen
    other = _metrics(evals["fast"])
    other["protocol"] = "av2_multi"
    multi = tmp_path / "multi"
    multi.mkdir()
    (multi / "metrics.json").write_text(json.dumps(other))
    assert refused([str(evals["cv"]), str(multi)]) == (
        "cv has headline protocol av2 and multi av2_multi: give --protocol to compare them "
        "under one")
    report = build_report([str(evals["cv"]), str(multi)], protocol="av2_multi")
    assert report.metrics == ["avg_brier_min_fde_k6", "avg_min_fde_k6", "avg_min_ade_k6",
                              "actor_mr_k6"]


def test_a_limited_evaluation_covers_other_scenarios(evals):
    """``eval --limit 10``: `check_same_scenarios` names both inputs."""
    with pytest.raises(StatsError, match=r"^cv covers 19 scenarios and first10 10 \(.* only in "
                                         r"cv\): they are not scored on the same scenarios$"):
        build_report([str(evals["cv"]), str(evals["first10"])], metrics=["min_fde_k6"])


def test_published_checks(evals):
    """A published number against the spread of one run of ours (2+ seeds), on the same
    dataset and split only."""
    from trajbench.evaluation.statistics import published_check

    report = build_report([f"two={evals['cv']},{evals['fast']}", str(evals["cv"])],
                          metrics=["min_fde_k6"])
    values = report.values["two"]["min_fde_k6"]
    verdict, low, high = published_check(list(values.values()), 0.0)
    assert low is not None and high is not None
    mean = sum(values.values()) / 2
    inside = {"source": "s", "dataset": "av2", "split": "val", "min_fde_k6": mean}
    checks = published_checks(report.inputs, report.values, report.metrics, inside)
    assert [c.verdict for c in checks] == ["consistent with the paper",
                                           "not checkable with one seed"]
    assert (checks[0].low, checks[0].high) == (low, high) and checks[1].low is None
    assert "only meaningful under the paper's protocol (full recipe) on AV2 val" \
        in checks[0].caveat
    outside = {**inside, "min_fde_k6": high + 0.01}
    checks = published_checks(report.inputs, report.values, report.metrics, outside)
    assert checks[0].verdict == "differs from the paper"
    for other in ({**inside, "dataset": "av1"}, {**inside, "split": "test"}):
        checks = published_checks(report.inputs, report.values, report.metrics, other)
        assert checks[0].verdict == "the paper's numbers are not comparable"
        assert checks[0].caveat == (f"the paper measured {other['dataset'].upper()} "
                                    f"{other['split']}, this input is av2 val")
    multi = build_report([str(evals["cv"]), str(evals["fast"])], protocol="av2_multi",
                         metrics=["avg_min_fde_k6"])
    named = {"source": "s", "dataset": "av2", "split": "test", "avg_min_fde": 1.68}
    (check, _) = published_checks(multi.inputs, multi.values, multi.metrics, named)
    assert check.metric == "avg_min_fde_k6" and check.published == 1.68
