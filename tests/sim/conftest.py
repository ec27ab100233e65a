"""Shared fixtures of the closed-loop tests: real AV2 scenes and a tiny synthetic AV1 dataset."""

from __future__ import annotations

from pathlib import Path

import pytest
from torch_threads import one_torch_thread

#: a real AV2 val scenario with a focal and three scored tracks (four agents)
MULTI_AGENT = "0a09b183-3553-4c85-9a12-976409e4aeab"


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    """One torch thread: deterministic and fast on small shared machines."""
    with one_torch_thread():
        yield


@pytest.fixture(scope="session")
def av2_adapter():
    from trajbench.registry import DATASETS

    return DATASETS.get("av2").build()


@pytest.fixture(scope="session")
def av2_scene(av2_root: Path, av2_adapter):
    """The real four-agent AV2 scenario `MULTI_AGENT`."""
    path = av2_root / "val" / MULTI_AGENT / f"scenario_{MULTI_AGENT}.parquet"
    if not path.is_file():
        pytest.skip(f"AV2 sample {path} not found")
    return av2_adapter.load(path, "val")


@pytest.fixture(scope="session")
def av1_root(tmp_path_factory) -> Path:
    """Three synthetic AV1-format val scenes with city maps (drivable rasters)."""
    from trajbench.datasets.synthetic import generate

    root = tmp_path_factory.mktemp("sim-av1") / "data"
    generate("av1", root, 3, seed=0, split="val", progress=False)
    return root


@pytest.fixture(scope="session")
def av1_adapter():
    from trajbench.registry import DATASETS

    return DATASETS.get("synthetic").build()


@pytest.fixture(scope="session")
def av1_scene(av1_root: Path, av1_adapter):
    return av1_adapter.load(av1_adapter.scenario_files(av1_root, "val")[0], "val")
