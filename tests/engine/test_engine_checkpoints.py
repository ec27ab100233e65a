"""Checkpoint reading and the resume rule (`find_resume_checkpoint`), on hand-made checkpoints."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from trajbench.engine.runs import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    find_resume_checkpoint,
    load_checkpoint,
    save_checkpoint,
)

RUN, OTHER = "a" * 16, "b" * 16


def _ckpt(path: Path, epoch: int, run_id: str = RUN, best_epoch: int = -1) -> Path:
    save_checkpoint(path, {"format": CHECKPOINT_FORMAT, "run_id": run_id, "epoch": epoch,
                           "global_step": 2 * epoch, "model": {"w": torch.full((2,), epoch)},
                           "optimizer": {}, "best": {"epoch": best_epoch, "value": 1.0,
                                                     "metrics": None},
                           "history": [{"epoch": e} for e in range(epoch)]})
    return path


def _damage(path: Path) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def test_load_checkpoint_names_the_file_and_the_problem(tmp_path):
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"empty\.pt: empty file \(0 bytes\)"):
        load_checkpoint(tmp_path / "empty.pt")
    torch.save({"format": "trajbench-checkpoint/0"}, tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match=r"old\.pt: format 'trajbench-checkpoint/0', this "
                                              r"trajbench reads trajbench-checkpoint/1"):
        load_checkpoint(tmp_path / "old.pt")
    torch.save({"format": CHECKPOINT_FORMAT, "run_id": RUN}, tmp_path / "partial.pt")
    with pytest.raises(CheckpointError, match=r"partial\.pt: damaged trajbench checkpoint: no "
                                              r"epoch, global_step, model, optimizer, best"):
        load_checkpoint(tmp_path / "partial.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match=r"list\.pt: holds a list, not a trajbench"):
        load_checkpoint(tmp_path / "list.pt")
    with pytest.raises(FileNotFoundError, match=r"missing\.pt: checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")
    path = _ckpt(tmp_path / "last.pt", 1)
    assert load_checkpoint(path, RUN)["epoch"] == 1
    with pytest.raises(CheckpointError, match=f"belongs to run {RUN}, not run {OTHER}"):
        load_checkpoint(path, OTHER)
    assert isinstance(CheckpointError(path, "x"), ValueError)  # the CLI prints it as error:


def test_resume_uses_last_when_it_loads(tmp_path):
    _ckpt(tmp_path / "last.pt", 2)
    _ckpt(tmp_path / "best.pt", 3)  # killed between best.pt and last.pt: last.pt still wins
    _ckpt(tmp_path / "epoch_001.pt", 1)
    point = find_resume_checkpoint(tmp_path, RUN)
    assert point.path == tmp_path / "last.pt" and point.state is not None
    assert point.state["epoch"] == 2 and point.rejected == [] and not point.fallback

    _ckpt(tmp_path / "last.pt", 2, best_epoch=0)
    (tmp_path / "epoch_001.pt").unlink()
    (tmp_path / "best.pt").write_bytes(b"junk")  # checked too, but last.pt is still the point
    point = find_resume_checkpoint(tmp_path, RUN)
    assert point.path == tmp_path / "last.pt" and not point.fallback
    assert [p.name for p, _ in point.rejected] == ["best.pt"] and point.restored_best is None


def test_resume_falls_back_to_the_newest_milestone(tmp_path):
    _damage(_ckpt(tmp_path / "last.pt", 4))
    _ckpt(tmp_path / "epoch_001.pt", 1)
    _ckpt(tmp_path / "epoch_003.pt", 3, best_epoch=2)
    _ckpt(tmp_path / "best.pt", 3, best_epoch=2)  # same epoch as the milestone: the milestone
    point = find_resume_checkpoint(tmp_path, RUN)
    assert point.path == tmp_path / "epoch_003.pt" and point.fallback
    assert [p.name for p, _ in point.rejected] == ["last.pt"]
    assert "truncated or damaged checkpoint" in point.rejected[0][1]


def test_resume_takes_best_only_when_it_is_this_runs_and_newest(tmp_path):
    _damage(_ckpt(tmp_path / "last.pt", 3))
    _damage(_ckpt(tmp_path / "epoch_002.pt", 2))
    _ckpt(tmp_path / "epoch_001.pt", 1)
    _ckpt(tmp_path / "best.pt", 3, best_epoch=2)
    point = find_resume_checkpoint(tmp_path, RUN)
    assert point.path == tmp_path / "best.pt" and point.state["epoch"] == 3
    assert [p.name for p, _ in point.rejected] == ["last.pt", "epoch_002.pt"]

    _ckpt(tmp_path / "best.pt", 3, run_id=OTHER)  # another run's best.pt: passed over
    point = find_resume_checkpoint(tmp_path, RUN)
    assert point.path == tmp_path / "epoch_001.pt"
    assert point.rejected[-1] == (tmp_path / "best.pt",
                                  f"belongs to run {OTHER}, not run {RUN} (another run's "
                                  "checkpoint)")


def test_resume_restores_an_unreadable_best_from_the_same_epoch(tmp_path):
    _ckpt(tmp_path / "last.pt", 3, best_epoch=1)
    _ckpt(tmp_path / "epoch_002.pt", 2, best_epoch=1)
    (tmp_path / "best.pt").write_bytes(b"junk" * 10)
    point = find_resume_checkpoint(tmp_path, RUN)
    assert point.path == tmp_path / "last.pt" and point.restored_best == tmp_path / "epoch_002.pt"
    assert load_checkpoint(tmp_path / "best.pt", RUN)["epoch"] == 2


def test_resume_checks_milestone_names_and_starts_afresh_when_nothing_loads(tmp_path):
    assert find_resume_checkpoint(tmp_path, RUN).path is None  # a new run: nothing to say
    _ckpt(tmp_path / "epoch_002.pt", 1)  # renamed by hand
    (tmp_path / "last.pt").write_bytes(b"x")
    point = find_resume_checkpoint(tmp_path, RUN)
    assert point.path is None and point.state is None
    assert [(p.name, r) for p, r in point.rejected] == [
        ("last.pt", "not a torch checkpoint file (unrecognised content, 1 byte)"),
        ("epoch_002.pt", "holds epoch 1, its name says 2")]
