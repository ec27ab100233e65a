"""Issue 24, item 4 (messages): a missing store says "not found" and names it; an untrained
DGFNet-family predictor takes the sizes of the data it is evaluated on, or says in one line
which ``--set`` values to give."""

from __future__ import annotations

import json

import pytest
from small_configs import SMALL_DGFNET as SMALL
from torch_threads import one_torch_thread

from trajbench.cli import main
from trajbench.datasets.synthetic import generate


@pytest.fixture(scope="module")
def av2_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("lb-av2") / "data"
    generate("av2", root, 2, seed=4, split="val", progress=False)
    return root


@pytest.mark.parametrize("command", [
    ["score", "--predictions", "{missing}", "--dataset", "synthetic", "--root", "{root}",
     "--no-progress"],
    ["ensemble", "--predictions", "{missing}", "{missing}", "--out", "{out}"],
    ["submit", "--predictions", "{missing}", "--format", "av2", "--out", "{out}", "--dataset",
     "synthetic", "--root", "{root}", "--split", "val", "--no-progress"],
])
def test_a_missing_store_is_not_found(command, av2_data, tmp_path, capsys):
    missing = tmp_path / "cv1"
    argv = [a.format(missing=missing, root=av2_data, out=tmp_path / "x.parquet") for a in command]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err == f"error: {missing / 'predictions.parquet'}: prediction store not found (give " \
                  "a store file or the --out folder of an eval)\n", err


def _eval(av2_data, tmp_path, *extra):
    args = ["eval", "--predictor", "dgfnet", "--dataset", "synthetic", "--root", str(av2_data),
            "--out", str(tmp_path / "out"), "--device", "cpu", "--threads", "1", "--no-progress",
            *extra]
    for key, value in SMALL.items():
        args += ["--set", f"{key}={value}"]
    with one_torch_thread():
        return main(args)


def test_an_untrained_dgfnet_takes_the_av2_sizes(av2_data, tmp_path, capsys):
    assert _eval(av2_data, tmp_path) == 0, capsys.readouterr().err
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["num_scenarios"] == 2 and metrics["protocol"] == "av2"


def test_partial_sizes_are_refused_with_the_values_to_give(av2_data, tmp_path, capsys):
    assert _eval(av2_data, tmp_path, "--set", "t_obs=20") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs the av1 layout" in err, err
    assert err.rstrip().endswith("give it these sizes: --set in_actor=14 --set in_lane=16 "
                                 "--set in_lane_sc=14 --set t_obs=48 --set t_fut=60 "
                                 "--set n_fpn_scale=4"), err


@pytest.fixture(scope="module")
def cv_store(av2_data, tmp_path_factory):
    """constant velocity over the 2 synthetic AV2 scenes: ``OUT/predictions.parquet``."""
    out = tmp_path_factory.mktemp("lb-cv") / "cv"
    assert main(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic", "--root",
                 str(av2_data), "--out", str(out), "--cache", str(out.parent / "cache"),
                 "--no-progress"]) == 0
    return out


@pytest.mark.parametrize("command, bar", [
    (["score", "--predictions", "{store}", "--dataset", "synthetic", "--root", "{root}"],
     "score val: 100%"),
    (["submit", "--predictions", "{store}", "--format", "av2", "--out", "{out}.parquet",
      "--dataset", "synthetic", "--root", "{root}", "--split", "val"], "submit: 100%"),
    (["ensemble", "--predictions", "{store}", "{store}", "--out", "{out}.parquet"],
     "ensemble: 100%"),
])
def test_score_submit_and_ensemble_show_progress(command, bar, av2_data, cv_store, tmp_path,
                                                 capsys):
    capsys.readouterr()
    argv = [a.format(store=cv_store, root=av2_data, out=tmp_path / "x") for a in command]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert bar in err, err  # score / submit: over the 2 scenarios; ensemble: over the tracks
    assert main([*argv, "--no-progress"]) == 0
    assert capsys.readouterr().err == ""


def test_eval_limit_reads_the_full_cache(av2_data, cv_store, tmp_path, capsys):
    cache = cv_store.parent / "cache"
    before = sorted(p.name for p in cache.iterdir())
    capsys.readouterr()
    assert main(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic", "--root",
                 str(av2_data), "--out", str(tmp_path / "one"), "--cache", str(cache),
                 "--limit", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "using the first 1 of 2 scenarios of the full cache" in out, out
    assert sorted(p.name for p in cache.iterdir()) == before  # no second cache
    metrics = json.loads((tmp_path / "one" / "metrics.json").read_text())
    assert metrics["num_scenarios"] == 1
