"""``--device``: `pick_device` and `init_distributed` with CUDA availability and device counts
monkeypatched (CPU only), and the one-line refusals of the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from trajbench.cli import main
from trajbench.engine import distributed as D
from trajbench.engine.requests import EvalRequest, TrainRequest, check_device

TORCHRUN_VARIABLES = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "LOCAL_WORLD_SIZE")


@pytest.fixture(autouse=True)
def single_process(monkeypatch):
    """No torchrun variables unless a test sets them."""
    for name in TORCHRUN_VARIABLES:
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)


@pytest.fixture
def two_gpus(monkeypatch):
    """This process sees two CUDA devices (nothing is ever computed on them)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)


def _torchrun(monkeypatch, world: int, rank: int) -> None:
    for name, value in (("WORLD_SIZE", world), ("RANK", rank), ("LOCAL_RANK", rank)):
        monkeypatch.setenv(name, str(value))


def test_names_are_checked_without_hardware():
    assert [check_device(n) for n in ("auto", "cpu", "cuda", "cuda:0", "cuda:12")] == \
        ["auto", "cpu", "cuda", "cuda:0", "cuda:12"]
    for bad in ("gpu", "cuda:", "cuda:x", "cuda:-1", "CPU", "cuda:1:2", "mps", ""):
        with pytest.raises(ValueError, match=r"^--device .*: use one of auto, cpu, cuda, cuda:N$"):
            check_device(bad)
    with pytest.raises(ValueError, match="--device 'gpu'"):
        TrainRequest(predictor="dgfnet", dataset="av1", root=Path("."), seed=0, out=Path("."),
                     device="gpu")
    with pytest.raises(ValueError, match="--workers -1"):
        EvalRequest(out=Path("."), run=Path("."), workers=-1)
    assert EvalRequest(out=Path("."), run=Path(".")).device == "auto"


def test_without_cuda(no_cuda):
    assert D.pick_device("auto") == torch.device("cpu")
    assert D.pick_device("auto", 3) == torch.device("cpu")
    assert D.pick_device("cpu") == torch.device("cpu")
    for name in ("cuda", "cuda:0"):
        with pytest.raises(ValueError, match=f"^--device {name}, but CUDA is not available"):
            D.pick_device(name)


def test_with_two_gpus(two_gpus):
    assert D.pick_device("auto") == torch.device("cuda", 0)
    assert D.pick_device("auto", 1) == torch.device("cuda", 1)
    assert D.pick_device("cuda", 1) == torch.device("cuda", 1)
    assert D.pick_device("cuda:1") == torch.device("cuda", 1)
    assert D.pick_device(torch.device("cuda", 0)) == torch.device("cuda", 0)
    assert D.pick_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"--device cuda:2: only 2 CUDA device\(s\)"):
        D.pick_device("cuda:2")
    with pytest.raises(ValueError, match="LOCAL_RANK 2 needs cuda:2, but 2 CUDA device"):
        D.pick_device("cuda", 2)
    with pytest.raises(ValueError, match="^--device 'gpu'"):
        D.pick_device("gpu")


def test_an_explicit_index_is_refused_under_torchrun(two_gpus, monkeypatch):
    with pytest.raises(ValueError, match="each rank takes cuda:LOCAL_RANK; pass --device cuda"):
        D.pick_device("cuda:0", 0, world_size=2)
    _torchrun(monkeypatch, 2, 1)
    with pytest.raises(ValueError, match=r"--device cuda:1 under torchrun \(2 processes\)"):
        D.pick_device("cuda:1", 1)
    assert D.pick_device("cuda", 1) == torch.device("cuda", 1)


def test_init_distributed_puts_each_rank_on_its_gpu(two_gpus, monkeypatch):
    joined, current = [], []
    monkeypatch.setattr(D.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(D.dist, "init_process_group",
                        lambda backend, timeout: joined.append(backend))
    monkeypatch.setattr(torch.cuda, "set_device", current.append)
    single = D.init_distributed("cuda:1")
    assert (single.device, single.initialized, single.world_size) == \
        (torch.device("cuda", 1), False, 1)
    assert joined == [] and current == []
    _torchrun(monkeypatch, 2, 1)
    info = D.init_distributed("auto")
    assert (info.rank, info.world_size, info.local_rank) == (1, 2, 1)
    assert info.device == torch.device("cuda", 1) and info.initialized
    assert joined == ["nccl"] and current == [torch.device("cuda", 1)]
    with pytest.raises(ValueError, match="pass --device cuda"):
        D.init_distributed("cuda:0")
    assert joined == ["nccl"]  # refused before joining any group


def test_init_distributed_on_cpus_uses_gloo(no_cuda, monkeypatch):
    joined = []
    monkeypatch.setattr(D.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(D.dist, "init_process_group",
                        lambda backend, timeout: joined.append(backend))
    _torchrun(monkeypatch, 2, 0)
    info = D.init_distributed("auto")
    assert info.device == torch.device("cpu") and joined == ["gloo"]


def test_env_world(monkeypatch):
    assert D.env_world() == (0, 1, 0)
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("RANK", "3")
    assert D.env_world() == (3, 4, 3)  # LOCAL_RANK defaults to RANK
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert D.env_world() == (3, 4, 1)
    monkeypatch.setenv("WORLD_SIZE", "four")
    with pytest.raises(ValueError, match="WORLD_SIZE='four' is not an integer"):
        D.env_world()


@pytest.mark.parametrize(("argv", "message"), [
    (["--device", "cuda"], "error: --device cuda, but CUDA is not available here"),
    (["--device", "gpu"], "error: --device 'gpu': use one of auto, cpu, cuda, cuda:N"),
    (["--workers", "-1"], "error: --workers -1: a number of processes >= 0"),
])
def test_the_cli_refuses_in_one_line(argv, message, no_cuda, tmp_path, capsys):
    code = main(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic",
                 "--root", str(tmp_path), "--out", str(tmp_path / "out"), "--no-progress", *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith(message) and err.count("\n") == 1, err


def test_closed_loop_refuses_cuda_without_it_in_one_line(no_cuda, tmp_path, capsys):
    code = main(["closed-loop", "--predictor", "constant_velocity", "--dataset", "synthetic",
                 "--root", str(tmp_path), "--out", str(tmp_path / "cl"), "--device", "cuda:0",
                 "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and err == "error: --device cuda:0, but CUDA is not available here " \
        f"(torch {torch.__version__}); use --device cpu or auto\n"


def test_eval_device_auto_runs_on_this_machine(no_cuda, tmp_path, capsys):
    from trajbench.datasets.synthetic import generate

    generate("av1", tmp_path / "data", 2, seed=1, split="val", progress=False)
    code = main(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic",
                 "--root", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
                 "--device", "auto", "--workers", "0", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["num_scenarios"] == 2


def test_reproduce_plan_carries_the_device(no_cuda, tmp_path, capsys):
    code = main(["reproduce", "ablation", "--plan", "--device", "cuda", "--workdir",
                 str(tmp_path), "--train-scenes", "4", "--val-scenes", "2", "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0, out
    commands = [line for line in out.splitlines()
                if line.startswith(("trajbench train ", "trajbench eval "))]
    assert len(commands) == 13
    assert all(" --device cuda" in line for line in commands), commands
    assert all(" --precision auto" in line for line in commands), commands
