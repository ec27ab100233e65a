"""``trajbench stats`` on real evaluations: constant velocity and a variant with other speed
factors on the 19 real AV2 val samples, as stores, evaluation folders, run folders and
metrics files; refusals; ``--published``."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import pytest

from trajbench.cli import main

VARIANT = "speed_factors=[1.0, 1.0, 1.0, 0.8, 1.2, 0.5]"


@pytest.fixture(scope="module")
def evals(av2_root, tmp_path_factory) -> dict[str, Path]:
    """``trajbench eval`` outputs: ``cv`` and ``fast`` (other speed factors) on val,
    ``first10`` (``--limit 10``), ``fv`` on the one-scene fixture-variant split; and ``stores``,
    a folder with the val predictions alone (``cv.parquet``, ``fast.parquet``)."""
    base = tmp_path_factory.mktemp("stats-cmd")
    runs = {"cv": ["--split", "val"], "fast": ["--split", "val", "--set", VARIANT],
            "first10": ["--split", "val", "--limit", "10"], "fv": ["--split", "fixture-variant"]}
    out = {}
    for name, extra in runs.items():
        out[name] = base / name
        assert main(["eval", "--predictor", "constant_velocity", "--dataset", "av2", "--root",
                     str(av2_root), "--out", str(out[name]), "--no-progress", *extra]) == 0
    out["stores"] = base / "stores"
    out["stores"].mkdir()
    for name in ("cv", "fast", "fv"):
        shutil.copy(out[name] / "predictions.parquet", out["stores"] / f"{name}.parquet")
    return out


def _stats(capsys, *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    code = main(["stats", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _score(av2_root, store: Path, tmp: Path) -> dict:
    out = tmp / f"{store.stem}-score.json"
    assert main(["score", "--predictions", str(store), "--dataset", "av2", "--root",
                 str(av2_root), "--json", str(out), "--no-progress"]) == 0
    return json.loads(out.read_text())["metrics"]


@pytest.fixture(scope="module")
def store_report(evals, av2_root, tmp_path_factory) -> dict:
    """``trajbench stats`` of the two val stores, run twice: stdout of each run and the JSON."""
    tmp = tmp_path_factory.mktemp("stats-json")
    stores = evals["stores"]
    argv = ["stats", str(stores / "cv.parquet"), str(stores / "fast.parquet"), "--dataset",
            "av2", "--root", str(av2_root), "--no-progress", "--json", str(tmp / "s.json")]
    outs = []
    for _ in range(2):
        buffer = io.StringIO()
        with contextlib.redirect_stdout(buffer):
            assert main(argv) == 0
        outs.append(buffer.getvalue())
    return {"out": outs, "json": json.loads((tmp / "s.json").read_text()), "tmp": tmp}


def test_two_stores_print_both_inputs_and_the_pair(store_report):
    text = store_report["out"][0]
    assert text.startswith("2 inputs, av2 val, protocol av2, 19 scenarios\n")
    lines = text.splitlines()
    assert any(line.startswith("| cv ") and "scenario noise only (one seed)" in line
               for line in lines)
    assert any(line.startswith("| fast ") for line in lines)
    pair = [line for line in lines if line.startswith("| fast vs cv ")]
    assert [line.split("|")[2].strip() for line in pair] == [
        "brier_min_fde_k6", "min_fde_k6", "min_ade_k6", "miss_k6"]
    assert "worse" in pair[2] and "not resolved" in pair[3]
    assert "95 %, bootstrap over the same 19 scenarios (10,000 resamples, seed 0" in text
    assert "Lower is better" in text
    assert lines[-2].endswith("bootstrap p-values).") and lines[-1].startswith("wrote ")
    assert store_report["out"][1] == store_report["out"][0]  # deterministic


def test_the_json_difference_is_the_difference_of_the_scores(store_report, evals, av2_root):
    data = store_report["json"]
    assert data["resamples"] == 10_000 and data["seed"] == 0 and data["level"] == 0.95
    assert [i["label"] for i in data["inputs"]] == ["cv", "fast"]
    assert data["inputs"][0]["runs"][0]["provenance"]["split"] == "val"
    assert data["inputs"][0]["runs"][0]["kind"] == "store"
    scored = {k: _score(av2_root, evals["stores"] / f"{k}.parquet", store_report["tmp"])
              for k in ("cv", "fast")}
    official = {k: json.loads((evals[k] / "metrics.json").read_text())["metrics"]
                for k in ("cv", "fast")}
    (pair,) = data["pairs"]
    assert (pair["row"], pair["reference"]) == ("fast", "cv")
    for m, interval in pair["metrics"].items():
        assert interval["estimate"] == pytest.approx(scored["fast"][m] - scored["cv"][m],
                                                     rel=0, abs=1e-12)
        assert interval["estimate"] == pytest.approx(official["fast"][m] - official["cv"][m],
                                                     rel=0, abs=1e-12)
        assert interval["low"] <= interval["estimate"] <= interval["high"]
        assert interval["verdict"] in ("better", "worse", "not resolved")
        assert interval["mdd"] > 0 and interval["resamples"] == 10_000


def test_folders_and_metrics_files_give_the_numbers_of_the_stores(store_report, evals,
                                                                  tmp_path, capsys):
    run = tmp_path / "cv-s0"
    shutil.copytree(evals["cv"], run / "eval-val")
    out = tmp_path / "f.json"
    code, _, err = _stats(capsys, f"cv={run}", f"fast={evals['fast'] / 'metrics.json'}",
                          "--json", str(out))
    assert code == 0 and err == ""
    data, stores = json.loads(out.read_text()), store_report["json"]
    assert [r["kind"] for i in data["inputs"] for r in i["runs"]] == ["run", "metrics"]
    assert data["pairs"] == stores["pairs"]
    for ours, theirs in zip(data["inputs"], stores["inputs"], strict=True):
        assert ours["metrics"] == theirs["metrics"]


def test_a_two_seed_input_has_a_seed_level(evals, tmp_path, capsys):
    out = tmp_path / "seeds.json"
    code, text, _ = _stats(capsys, f"both={evals['cv']},{evals['fast']}", str(evals["cv"]),
                           "--metrics", "min_ade_k6,min_fde_k6", "--json", str(out))
    assert code == 0
    data = json.loads(out.read_text())
    row = data["inputs"][0]
    assert row["label"] == "both" and row["seeds"] == [0, 1] and row["seed_source"] == "position"
    assert row["metrics"]["min_ade_k6"]["interval"]["sources"] == "seeds and scenarios"
    assert data["inputs"][1]["metrics"]["min_ade_k6"]["interval"]["sources"] == "scenarios"
    # the one-seed input brings no seed term of its own, and the pair says so
    assert data["pairs"][0]["metrics"]["min_ade_k6"]["sources"] == (
        "seeds and scenarios (the one-seed side's seed spread taken as the other side's)")
    assert data["pairs"][0]["metrics"]["min_ade_k6"]["paired"] is False
    assert any(line.startswith("| both ") and "seeds and scenarios" in line
               for line in text.splitlines())


def _refused(capsys, *argv: str) -> str:
    code, out, err = _stats(capsys, *argv)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("error: ")
    return err.removeprefix("error: ").rstrip("\n")


def test_stores_of_different_splits_are_refused(evals, av2_root, capsys):
    stores = evals["stores"]
    message = _refused(capsys, str(stores / "cv.parquet"), str(stores / "fv.parquet"),
                       "--dataset", "av2", "--root", str(av2_root), "--no-progress")
    assert message == ("cv is av2 val and fv is av2 fixture-variant (provenance): compare runs "
                       "of the same dataset and split")


def test_an_evaluation_of_fewer_scenarios_is_refused(evals, capsys):
    message = _refused(capsys, str(evals["cv"]), str(evals["first10"]))
    assert message.startswith("cv covers 19 scenarios and first10 10 (")
    assert message.endswith("only in cv): they are not scored on the same scenarios")


def test_other_refusals(evals, tmp_path, capsys):
    assert _refused(capsys, str(evals["cv"])) == (
        f"stats compares at least 2 inputs, got 1 ({evals['cv']})")
    assert _refused(capsys, str(evals["cv"]), str(tmp_path / "missing")) == (
        f"{tmp_path / 'missing'}: no such file or folder")
    store = evals["stores"] / "fast.parquet"
    assert _refused(capsys, str(evals["cv"]), str(store)) == (
        f"fast ({store}) is a prediction store: scoring it against ground truth needs "
        f"--dataset and --root")
    assert "has no av2 metric 'nope_k6'" in _refused(capsys, str(evals["cv"]),
                                                     str(evals["fast"]), "--metrics", "nope_k6")
    assert "no entry 'nope'" in _refused(capsys, str(evals["cv"]), str(evals["fast"]),
                                         "--published", "nope")


def test_published_says_whether_the_paper_lies_in_the_interval(evals, capsys):
    code, text, _ = _stats(capsys, str(evals["cv"]), str(evals["fast"]), "--published",
                           "av2.single_agent", "--metrics", "min_fde_k6")
    assert code == 0
    lines = text.splitlines()
    head = lines.index("published av2.single_agent: DGFNet paper (RA-L 2025), AV2 single-agent "
                       "test (av2 test)")
    check = lines[head + 1]
    # the paper measured the test split: no verdict on a val run
    assert check == ("  cv min_fde_k6: paper 1.350, ours 6.637: the paper's numbers are not "
                     "comparable (the paper measured AV2 test, this input is av2 val)")
    code, text, _ = _stats(capsys, str(evals["cv"]), str(evals["fast"]), "--published",
                           "ablation.dgfnet", "--metrics", "min_fde_k6")
    assert code == 0
    (line,) = [x for x in text.splitlines() if x.startswith("  fast min_fde_k6: paper 0.892, "
                                                           "ours 6.659")]
    assert line.endswith(": the paper's numbers are not comparable (the paper measured AV1 "
                         "val, this input is av2 val)")


def test_published_on_synthetic_data_is_not_comparable(synth_root, tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic", "--root",
                 str(synth_root), "--option", "map_radius=20", "--split", "val", "--out",
                 str(out), "--no-progress"]) == 0
    code, text, _ = _stats(capsys, f"a={out}", f"b={out}", "--published", "ablation.dgfnet",
                           "--resamples", "1000")
    assert code == 0
    checks = [line for line in text.splitlines() if line.startswith("  a ")]
    assert len(checks) == 3  # brier_min_fde_k6, min_fde_k6, min_ade_k6 are published
    assert all(line.endswith("the paper's numbers are not comparable (synthetic data)")
               for line in checks)
