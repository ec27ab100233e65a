"""Shared fixtures of the device suite: a tiny synthetic AV1 split made by the real pipeline
(generator, adapter, feature cache); the small predictors come from `small_configs`.

The suite runs on the CPU with a virtual CUDA device (`virtual_device.VirtualDevice`), or on a
real GPU with ``TRAJBENCH_TEST_DEVICE=cuda`` (`benchmarks/gpu_check.py` does that).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from torch_threads import one_torch_thread

from trajbench.data.batch import SceneDataset
from trajbench.data.preprocess import preprocess
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter


#: small widths of the DGFNet rows (the structure, every switch and every layer kind is kept)
@pytest.fixture(scope="session", autouse=True)
def one_thread():
    with one_torch_thread():
        yield


@pytest.fixture(scope="session")
def device_split(tmp_path_factory) -> tuple[Path, SceneDataset]:
    """Four synthetic AV1 val scenes (with maps): the raw root and their feature cache."""
    root = tmp_path_factory.mktemp("device-av1")
    generate("av1", root / "data", 4, seed=3, split="val", progress=False)
    report = preprocess(SyntheticAdapter(), root / "data", "val", root / "cache", progress=False)
    return root / "data", SceneDataset(report.cache_dir)
