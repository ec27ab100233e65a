"""An out-of-memory step is one error line (batch size, ``--set checkpoint_fusion=true``, where
the run resumes) after the last checkpoint is safe, and the run resumes with
``checkpoint_fusion`` switched on under the same run id."""

from __future__ import annotations

import json

import torch
from conftest import train_args

from trajbench.cli import main
from trajbench.engine import loop
from trajbench.engine.runs import is_done, load_checkpoint, read_config


def test_out_of_memory_is_one_line_and_the_run_resumes_with_checkpointing(
        engine_data, workdir, monkeypatch, capsys):
    real_step, calls = loop.train_step, []

    def step_that_runs_out(ctx, batch):
        calls.append(1)
        if len(calls) == 6:  # epoch 1 (4 steps an epoch), after epoch 0's checkpoint
            raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return real_step(ctx, batch)

    monkeypatch.setattr(loop, "train_step", step_that_runs_out)
    args = train_args(engine_data, workdir, "oom", epochs=2)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith("error: out of memory on cpu at epoch 1, step 5 (batch 2 per process, "
                          "2 global): CUDA out of memory. Tried to allocate 2.00 GiB; try --set "
                          "checkpoint_fusion=true"), err
    assert "the run resumes from last.pt (1 epoch(s) done)" in err
    run_dir = workdir / "oom"
    assert load_checkpoint(run_dir / "last.pt")["epoch"] == 1 and not is_done(run_dir)
    first_id = read_config(run_dir)["run_id"]

    monkeypatch.setattr(loop, "train_step", real_step)
    assert main([*args, "--set", "checkpoint_fusion=true"]) == 0
    config = read_config(run_dir)
    assert config["run_id"] == first_id and config["spec"]["predictor_config"]["checkpoint_fusion"]
    assert is_done(run_dir)
    epochs = [json.loads(x)["epoch"] for x in (run_dir / "log.jsonl").read_text().splitlines()
              if json.loads(x)["kind"] == "epoch"]
    assert epochs == [0, 1]
