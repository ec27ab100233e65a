"""Damaged and foreign checkpoints: `trajbench eval` names the file in one error line (exit 2),
`trajbench train` resumes from the newest checkpoint of the run that loads, and stays exact.

One tiny run (8 AV1-format synthetic train scenes, 4 val, a width-16 DGFNet, batch 4, 2 epochs,
so one milestone copy ``epoch_001.pt``) is trained once per module; every test works on a copy
of its folder.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
import torch
from small_configs import SMALL_DGFNET
from torch_threads import one_torch_thread

from trajbench.cli import main
from trajbench.engine import is_done
from trajbench.engine.runs import CHECKPOINT_FORMAT, build_predictor, load_checkpoint, read_config


@pytest.fixture(scope="module", autouse=True)
def ckpt_one_thread():
    with one_torch_thread():
        yield


@pytest.fixture(scope="module")
def ckpt_data(synthetic_av1_root: Path) -> Path:
    return synthetic_av1_root


def _train_args(root: Path, out: Path, *, epochs: int = 2, seed: int = 0) -> list[str]:
    args = ["train", "--predictor", "dgfnet", "--dataset", "av1", "--root", str(root),
            "--option", f"map_dir={root / 'map_files'}", "--option", "map_radius=30",
            "--seed", str(seed), "--out", str(out), "--workdir", str(out.parent),
            "--epochs", str(epochs), "--batch-size", "4", "--threads", "1", "--no-progress"]
    for key, value in SMALL_DGFNET.items():
        args += ["--set", f"{key}={value}"]
    return args


@pytest.fixture(scope="module")
def ckpt_work(tmp_path_factory) -> Path:
    """This module's own workdir (the data root is shared read-only with other tests)."""
    return tmp_path_factory.mktemp("ckpt") / "work"


@pytest.fixture(scope="module")
def ckpt_run(ckpt_data: Path, ckpt_work: Path) -> Path:
    """The uninterrupted reference run (2 epochs, milestone copy epoch_001.pt)."""
    out = ckpt_work / "ref"
    assert main(_train_args(ckpt_data, out)) == 0
    assert (out / "epoch_001.pt").is_file() and is_done(out)
    return out


@pytest.fixture(scope="module")
def ckpt_other_run(ckpt_data: Path, ckpt_work: Path) -> Path:
    """Another run (seed 1, 1 epoch) on the same data."""
    out = ckpt_work / "other"
    assert main(_train_args(ckpt_data, out, epochs=1, seed=1)) == 0
    return out


def _run_id(run_dir: Path) -> str:
    return str(read_config(run_dir)["run_id"])


def _copy_run(src: Path, dst: Path, *, finished: bool = True) -> Path:
    """A copy of a run folder in the same workdir (so it shares the feature cache)."""
    shutil.copytree(src, dst)
    if not finished:
        for name in ("DONE", "metrics.json"):
            (dst / name).unlink()
    return dst


def _eval(run_dir: Path, capsys, checkpoint: str = "best") -> tuple[int, str, str]:
    code = main(["eval", "--run", str(run_dir), "--checkpoint", checkpoint, "--split", "val",
                 "--out", str(run_dir.parent / f"eval-{run_dir.name}"), "--no-progress"])
    out = capsys.readouterr()
    return code, out.out, out.err


def _assert_same_metrics(got_dir: Path, ref_dir: Path) -> None:
    ref = json.loads((ref_dir / "metrics.json").read_text())
    got = json.loads((got_dir / "metrics.json").read_text())
    for key in ("run_id", "best_epoch", "best", "final", "history", "train_loss_final"):
        assert got[key] == ref[key], key


def test_truncated_checkpoint_is_one_error_line(ckpt_run, capsys):
    run = _copy_run(ckpt_run, ckpt_run.parent / "truncated")
    data = (run / "best.pt").read_bytes()
    (run / "best.pt").write_bytes(data[: len(data) // 2])
    code, out, err = _eval(run, capsys)
    assert code == 2 and out == ""
    assert err == (f"error: {run}/best.pt: truncated or damaged checkpoint (an incomplete torch "
                   f"archive of {len(data) // 2} bytes)\n")


def test_garbage_checkpoint_is_one_error_line(ckpt_run, capsys):
    run = _copy_run(ckpt_run, ckpt_run.parent / "garbage")
    (run / "best.pt").write_bytes(bytes(range(256)) * 4)
    code, out, err = _eval(run, capsys)
    assert code == 2 and out == ""
    assert err == (f"error: {run}/best.pt: not a torch checkpoint file (unrecognised content, "
                   "1024 bytes)\n")
    assert "weights_only=False" not in err


def test_plain_state_dict_is_refused_as_foreign(ckpt_run, capsys):
    run = _copy_run(ckpt_run, ckpt_run.parent / "state-dict")
    spec = read_config(run)["spec"]
    model = build_predictor(spec["predictor"], spec["predictor_config"])
    torch.save(model.state_dict(), run / "best.pt")  # loads with weights_only=True
    code, out, err = _eval(run, capsys)
    assert code == 2 and out == ""
    assert err == (f"error: {run}/best.pt: a plain state_dict, not a trajbench training "
                   f"checkpoint ({CHECKPOINT_FORMAT})\n")

    torch.save(model, run / "best.pt")  # a pickled module: refused, no code runs
    code, out, err = _eval(run, capsys)
    assert code == 2 and err.startswith(f"error: {run}/best.pt: holds Python objects (")
    assert err.count("\n") == 1 and "weights_only=False" not in err


def test_other_runs_last_checkpoint(ckpt_run, ckpt_other_run, ckpt_data, capsys):
    run = _copy_run(ckpt_run, ckpt_run.parent / "foreign-last", finished=False)
    for path in [run / "best.pt", *run.glob("epoch_*.pt")]:
        path.unlink()
    shutil.copyfile(ckpt_other_run / "last.pt", run / "last.pt")
    mine, theirs = _run_id(run), _run_id(ckpt_other_run)
    assert mine != theirs

    code, out, err = _eval(run, capsys, checkpoint="last")
    assert code == 2 and out == ""
    assert err == (f"error: {run}/last.pt: belongs to run {theirs}, not run {mine} (another "
                   "run's checkpoint)\n")

    # train: the foreign last.pt is not used; nothing else is there, so it starts afresh
    assert main(_train_args(ckpt_data, run)) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0] == (f"checkpoint {run}/last.pt not used: belongs to run {theirs}, not "
                        f"run {mine} (another run's checkpoint)")
    assert lines[1] == f"run {mine}: no checkpoint of this run loads; starting from epoch 0"
    assert "weights_only=False" not in out
    assert load_checkpoint(run / "last.pt", mine)["epoch"] == 2
    _assert_same_metrics(run, ckpt_run)


def test_fallback_resume_is_exact(ckpt_run, ckpt_data, capsys, caplog):
    """last.pt truncated and best.pt garbage after 2 of 2 epochs: the run resumes from
    epoch_001.pt (restoring best.pt from it), re-trains epoch 2 and ends with the reference's
    metrics and weights."""
    run = _copy_run(ckpt_run, ckpt_run.parent / "fallback", finished=False)
    data = (run / "last.pt").read_bytes()
    (run / "last.pt").write_bytes(data[: len(data) - 100])
    (run / "best.pt").write_bytes(b"\x00garbage" * 64)
    run_id = _run_id(run)

    with caplog.at_level(logging.INFO, logger="trajbench.engine.loop"):
        assert main(_train_args(ckpt_data, run)) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [(r.levelno, r.getMessage()) for r in caplog.records
            if r.name == "trajbench.engine.loop"] == [(logging.WARNING, x) for x in lines[:4]]
    assert lines[:4] == [
        f"checkpoint {run}/last.pt not used: truncated or damaged checkpoint (an incomplete "
        f"torch archive of {len(data) - 100} bytes)",
        f"checkpoint {run}/best.pt not used: not a torch checkpoint file (unrecognised "
        "content, 512 bytes)",
        f"restored {run}/best.pt from {run}/epoch_001.pt (a checkpoint of the same epoch)",
        f"run {run_id}: falling back to {run}/epoch_001.pt (1 epochs done)",
    ]
    assert is_done(run)
    _assert_same_metrics(run, ckpt_run)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    epochs = [x for x in log if x["kind"] == "epoch"]
    assert [x["epoch"] for x in epochs] == [0, 1]
    assert epochs[1]["resumed_from"] == {
        "checkpoint": "epoch_001.pt", "epoch": 1, "fallback": True,
        "rejected": [{"file": "last.pt", "reason": "truncated or damaged checkpoint (an "
                      f"incomplete torch archive of {len(data) - 100} bytes)"},
                     {"file": "best.pt", "reason": "not a torch checkpoint file (unrecognised "
                      "content, 512 bytes)"}]}
    for name in ("last.pt", "best.pt"):
        got, ref = load_checkpoint(run / name, run_id), load_checkpoint(ckpt_run / name)
        assert got["epoch"] == ref["epoch"]
        assert all(torch.equal(got["model"][k], ref["model"][k]) for k in ref["model"]), name
