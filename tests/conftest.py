"""Shared fixtures: the real sample-data folder (``../shared/data`` beside the repository) and
ground truths of it and of a small synthetic split."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``$TRAJBENCH_SHARED_DATA`` or ``../shared/data``; skips the test when absent."""
    root = Path(os.environ.get("TRAJBENCH_SHARED_DATA") or DEFAULT_SHARED_DATA)
    if not root.is_dir():
        pytest.skip(f"shared sample data not found at {root} (set TRAJBENCH_SHARED_DATA)")
    return root


@pytest.fixture(scope="session")
def av2_root(shared_data: Path) -> Path:
    root = shared_data / "av2"
    if not (root / "val").is_dir():
        pytest.skip(f"AV2 samples not found under {root}")
    return root


@pytest.fixture(scope="session")
def synthetic_av1_root(tmp_path_factory) -> Path:
    """A small synthetic AV1 dataset with maps (8 train / 4 val scenes, seed 0), shared
    read-only by the tests that train, plan or break things on real-format data."""
    from trajbench.datasets.synthetic import generate

    root = tmp_path_factory.mktemp("synthetic-av1") / "data"
    generate("av1", root, 8, seed=0, split="train", progress=False)
    generate("av1", root, 4, seed=0, split="val", progress=False)
    return root


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """Six synthetic AV1-format val scenes (seed 11)."""
    from trajbench.datasets.synthetic import generate

    root = tmp_path_factory.mktemp("synth") / "raw"
    generate("av1", root, 6, seed=11, split="val", progress=False)
    return root


@pytest.fixture(scope="module")
def synth_gt(synth_root):
    """``(GroundTruth, failures)`` of every track of `synth_root`."""
    from trajbench.datasets.synthetic_source import SyntheticAdapter
    from trajbench.evaluation.ground_truth import load_ground_truth

    return load_ground_truth(SyntheticAdapter(), synth_root, "val", tracks="all", progress=False)


@pytest.fixture(scope="module")
def av2_gt(av2_root):
    """The scored tracks' ground truth of the 19 real AV2 val samples."""
    from trajbench.datasets.argoverse2 import Av2Adapter
    from trajbench.evaluation.ground_truth import load_ground_truth

    gt, failures = load_ground_truth(Av2Adapter(), av2_root, "val", tracks="scored",
                                     progress=False)
    assert failures == []
    return gt


#: the longest test files, started first: under ``-n 2 --dist loadfile`` a long file collected
#: last (the guide runs for ~3 minutes) would otherwise run alone on one worker at the end
LONGEST_FIRST = ("tests/test_guide.py", "tests/experiments/test_reproduce.py",
                 "tests/experiments/test_committed_records.py")


def pytest_collection_modifyitems(session, config, items) -> None:
    """Move the `LONGEST_FIRST` files to the front (stable: every other order is kept)."""
    def rank(item) -> int:
        path = item.nodeid.split("::")[0]
        return LONGEST_FIRST.index(path) if path in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)
