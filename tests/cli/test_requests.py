"""Request → argv → request is the identity (what ``--plan`` prints is what a job runs)."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import pytest

from trajbench.cli.options import UsageError, format_value, parse_assignments, parse_value
from trajbench.cli.requests import command_line, from_argv, to_argv
from trajbench.engine.requests import EvalRequest, TrainRequest

TRAIN_CASES = [
    TrainRequest(predictor="dgfnet", dataset="av1", root=Path("data/av1"), seed=42,
                 out=Path("runs/a")),
    TrainRequest(
        predictor="dgfnet_sff", dataset="synthetic", root=Path("/data/with space"), seed=3,
        out=Path("/work/runs/x y"),
        options={"map_dir": "/maps/v1", "map_radius": 30.0, "strict": True, "limit": None,
                 "names": ["a", "b"], "flag_text": "true", "number_text": "1.5",
                 "empty": ""},
        overrides={"tau": 7.0, "dropout": 0, "dm": False, "sizes": [48, 60], "name": "x=y",
                   "nothing": None},
        epochs=6, batch_size=4, lr_milestones=(0.0, 3.0, 5.0), lr_values=(1e-3, 1e-3, 3e-4),
        mirror=None, val_schedule="every", precision="bf16", limit_train=256, limit_val=64,
        workdir=Path("/w"), cache=Path("/w/cache"), device="cpu", threads=2, workers=1,
        keep_milestones=False, force=True, progress=False),
    TrainRequest(predictor="lanegcn", dataset="av2", root=Path("r"), seed=0, out=Path("o"),
                 mirror="reference", lr_values=(0.1 + 0.2, 1 / 3), precision="auto"),
]

EVAL_CASES = [
    EvalRequest(out=Path("e"), run=Path("runs/a")),
    EvalRequest(out=Path("/e v"), split="test", run=Path("runs/a"), checkpoint="last",
                root=Path("/moved/data"), limit=10, cache=Path("c"), batch_size=4,
                device="cuda", precision="bf16", threads=1, progress=False),
    EvalRequest(out=Path("cv"), predictor="constant_velocity", dataset="av2",
                root=Path("data/av2"), options={"map_radius": 20, "reader": "av2"},
                overrides={"future_steps": 60, "k": 6.0, "on": True}, checkpoint="best",
                precision="auto"),
]


@pytest.mark.parametrize("request_", TRAIN_CASES + EVAL_CASES)
def test_request_argv_request_is_the_identity(request_):
    argv = to_argv(request_)
    assert all(isinstance(a, str) for a in argv)
    back = from_argv(argv)
    assert type(back) is type(request_)
    for f in fields(request_):
        assert getattr(back, f.name) == getattr(request_, f.name), f.name
        assert type(getattr(back, f.name)) is type(getattr(request_, f.name)), f.name
    assert back == request_


def test_floats_survive_bit_for_bit():
    request = TRAIN_CASES[2]
    back = from_argv(to_argv(request))
    assert isinstance(back, TrainRequest) and back.lr_values == (0.1 + 0.2, 1 / 3)


def test_defaults_are_left_out_of_the_command_line():
    assert to_argv(TRAIN_CASES[0]) == ["train", "--predictor", "dgfnet", "--dataset", "av1",
                                       "--root", "data/av1", "--seed", "42", "--out", "runs/a"]
    assert command_line(EVAL_CASES[0]) == "trajbench eval --run runs/a --split val --out e"


@pytest.mark.parametrize("value", [True, False, None, 0, 3, -2.5, 1e-12, "x", "", "true",
                                   "null", "1", "[1]", "a=b", [1, "a", None], {"k": [1.5]}])
def test_values_round_trip(value):
    assert parse_value(format_value(value)) == value
    assert type(parse_value(format_value(value))) is type(value)


def test_malformed_pairs_are_refused():
    with pytest.raises(UsageError, match="--option: expected KEY=VALUE"):
        parse_assignments(["map_radius"], "--option")


def test_every_precision_round_trips_and_fp32_is_left_out():
    for precision in ("fp32", "bf16", "auto"):
        for request in (TrainRequest(predictor="dgfnet", dataset="av1", root=Path("r"), seed=0,
                                     out=Path("o"), precision=precision),
                        EvalRequest(out=Path("e"), run=Path("r"), precision=precision)):
            argv = to_argv(request)
            assert ("--precision" in argv) == (precision != "fp32")
            assert from_argv(argv) == request
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        TrainRequest(predictor="dgfnet", dataset="av1", root=Path("r"), seed=0, out=Path("o"),
                     precision="fp16")
    with pytest.raises(SystemExit):
        from_argv(["eval", "--run", "r", "--out", "e", "--precision", "fp16"])


def test_an_eval_request_needs_a_run_or_a_predictor():
    with pytest.raises(ValueError, match="eval needs --run"):
        EvalRequest(out=Path("x"), predictor="constant_velocity")
