"""``--deterministic``: recorded as a runtime choice (same run id, same result on the CPU) and
torch's flags put back after the run."""

from __future__ import annotations

import json

import torch
from conftest import train_args

from trajbench.cli import main
from trajbench.engine.runs import load_checkpoint, read_config


def test_deterministic_is_a_runtime_flag(engine_data, workdir, reference_run):
    assert not torch.are_deterministic_algorithms_enabled()
    assert main([*train_args(engine_data, workdir, "deterministic"), "--deterministic"]) == 0
    assert not torch.are_deterministic_algorithms_enabled()  # put back after the run
    assert not torch.backends.cudnn.deterministic
    config, reference = read_config(workdir / "deterministic"), read_config(reference_run)
    assert config["runtime"]["deterministic"] is True
    assert reference["runtime"]["deterministic"] is False
    assert config["run_id"] == reference["run_id"]
    ours = load_checkpoint(workdir / "deterministic" / "last.pt")["model"]
    theirs = load_checkpoint(reference_run / "last.pt")["model"]
    assert all(torch.equal(ours[k], theirs[k]) for k in theirs)  # the CPU was already exact
    metrics = json.loads((workdir / "deterministic" / "metrics.json").read_text())
    assert metrics["final"] == json.loads((reference_run / "metrics.json").read_text())["final"]
