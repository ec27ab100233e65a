"""Shared fixtures: the real sample-data folder (``../shared/data`` beside the repository)."""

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
