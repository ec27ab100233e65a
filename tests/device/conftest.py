"""Shared fixtures of the device suite: small predictors of every registered kind and a tiny
synthetic AV1 split made by the real pipeline (generator, adapter, feature cache).

The suite runs on the CPU with a virtual CUDA device (`virtual_device.VirtualDevice`), or on a
real GPU with ``TRAJBENCH_TEST_DEVICE=cuda`` (`benchmarks/gpu_check.py` does that).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch_threads import one_torch_thread

from trajbench.data.batch import SceneDataset
from trajbench.data.preprocess import preprocess
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter
from trajbench.registry import PREDICTORS

#: small widths of the DGFNet rows (the structure, every switch and every layer kind is kept)
SMALL_DGFNET = {"d_actor": 16, "d_lane": 16, "d_rpe": 16, "d_embed": 16, "d_decoder_first": 16,
                "d_decoder_final": 32, "n_interact": 1, "n_scene_layer": 1,
                "n_edge_update_layers": 1}
SMALL_LANEGCN = {"n_actor": 32, "n_map": 32, "n_fuse_blocks": 1}


def small_config(name: str) -> dict:
    """The config overrides that make predictor `name` small (none for unknown kinds)."""
    fields = PREDICTORS.get(name).config
    names = set(getattr(fields, "__dataclass_fields__", {}))
    for small in (SMALL_DGFNET, SMALL_LANEGCN):
        if set(small) <= names:
            return dict(small)
    return {}


def build_small(name: str, seed: int = 0) -> torch.nn.Module:
    """Predictor `name` with `small_config`, seeded, in train mode."""
    torch.manual_seed(seed)
    entry = PREDICTORS.get(name)
    overrides = small_config(name)
    model = entry.build(entry.config(**overrides)) if overrides else entry.build()
    return model.train()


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
