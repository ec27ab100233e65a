"""Shared fixtures of the engine tests: a tiny AV1-format synthetic dataset and one reference run.

8 train / 4 val scenes, AV1 layout read by the ``av1`` adapter (``map_radius=30``: fewer lanes),
a small DGFNet (width 16, one layer per stack), batch 2, 3 epochs: one run takes about 2 s.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from small_configs import SMALL_DGFNET
from torch_threads import one_torch_thread


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    """One torch thread, as the runs use (``--threads 1``): deterministic and, on small shared
    machines, much faster than oversubscribed intra-op threads."""
    with one_torch_thread():
        yield


@pytest.fixture(scope="session")
def engine_data(synthetic_av1_root: Path) -> Path:
    return synthetic_av1_root


@pytest.fixture(scope="session")
def workdir(engine_data: Path) -> Path:
    path = engine_data.parent / "work"
    path.mkdir()
    return path


def train_args(root: Path, workdir: Path, out: str, *, epochs: int = 3, batch: int = 2,
               seed: int = 0, extra: tuple[str, ...] = ()) -> list[str]:
    """The ``trajbench train`` arguments of the test runs (without the program name)."""
    args = ["train", "--predictor", "dgfnet", "--dataset", "av1", "--root", str(root),
            "--option", f"map_dir={root / 'map_files'}", "--option", "map_radius=30",
            "--seed", str(seed), "--out", str(workdir / out), "--workdir", str(workdir),
            "--epochs", str(epochs), "--batch-size", str(batch), "--threads", "1",
            "--no-progress", *extra]
    for key, value in SMALL_DGFNET.items():
        args += ["--set", f"{key}={value}"]
    return args


def python_cmd(*args: str) -> list[str]:
    return [sys.executable, *args]


@pytest.fixture(scope="session")
def reference_run(engine_data: Path, workdir: Path) -> Path:
    """An uninterrupted run (in process) that the other tests compare against."""
    from trajbench.cli import main

    assert main(train_args(engine_data, workdir, "ref")) == 0
    return workdir / "ref"
