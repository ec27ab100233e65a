"""Small synthetic datasets generated once per test session (AV2 val/test, AV1 train/test)."""

from __future__ import annotations

from pathlib import Path

import pytest

from trajbench.datasets.synthetic import SynthReport, generate

AV2_VAL_SCENES = 12
AV1_TRAIN_SCENES = 10


@pytest.fixture(scope="session")
def av2_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth_av2")
    generate("av2", out, AV2_VAL_SCENES, seed=7, split="val", progress=False)
    generate("av2", out, 3, seed=7, split="test", progress=False)
    return out


@pytest.fixture(scope="session")
def av1_out(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SynthReport]:
    out = tmp_path_factory.mktemp("synth_av1")
    report = generate("av1", out, AV1_TRAIN_SCENES, seed=7, split="train", progress=False)
    generate("av1", out, 3, seed=7, split="test", progress=False)
    return out, report
