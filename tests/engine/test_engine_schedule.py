"""Schedules (polyline LR, validation, milestones) and the per-epoch batch orders."""

from __future__ import annotations

import pytest

from trajbench.engine.data import epoch_batches, val_batches
from trajbench.engine.schedule import PolylineLR, ValSchedule, milestone_epochs

# reference section 4.2, "Resulting per-epoch LR, 0-indexed"
REFERENCE_LR = {0: 5e-5, 1: 1.4e-4, 2: 2.3e-4, 3: 3.2e-4, 4: 4.1e-4, 5: 5e-4,
                36: 2.6e-4, 37: 2.2e-4, 38: 1.8e-4, 39: 1.4e-4}


def test_polyline_lr_matches_the_reference_per_epoch_values():
    lr = PolylineLR()
    for epoch, value in REFERENCE_LR.items():
        assert lr(epoch) == pytest.approx(value, rel=1e-12), epoch
    # epochs 6-35 fall linearly by about 6.7e-6 per epoch to 3e-4
    for epoch in range(6, 36):
        assert lr(epoch) == pytest.approx(5e-4 - (epoch - 5) * 2e-4 / 30, rel=1e-12)
    assert lr(6) - lr(7) == pytest.approx(6.667e-6, rel=1e-3)
    assert lr(35) == pytest.approx(3e-4)
    for epoch in range(40, 50):
        assert lr(epoch) == 1e-4


def test_polyline_lr_is_configurable_and_checked():
    lr = PolylineLR((0, 5, 25, 40), (5e-5, 5e-4, 3e-4, 5e-5))  # the pre-2025 config
    assert lr(45) == 5e-5 and lr(5) == 5e-4
    with pytest.raises(ValueError):
        PolylineLR((0, 5, 5), (1, 2, 3))
    with pytest.raises(ValueError):
        PolylineLR((0, 5), (1e-4,))


def test_validation_schedules():
    every = ValSchedule.named("auto", 10)
    assert every.name == "every"
    assert all(every.validates(e, 10) and every.eligible(e, 10) for e in range(10))
    ref = ValSchedule.named("auto", 50)
    assert ref.name == "reference"
    validated = [e for e in range(50) if ref.validates(e, 50)]
    assert validated == [1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, *range(25, 50)]
    assert not ref.eligible(23, 50) and ref.eligible(25, 50)
    # a short run with the reference schedule: the final epoch is validated and eligible
    assert ref.validates(9, 10) and ref.eligible(9, 10) and not ref.eligible(8, 10)


def test_milestone_checkpoints_at_20_40_60_80_percent():
    assert milestone_epochs(50) == {10, 20, 30, 40}


def test_epoch_batches_drop_last_and_shard_exactly():
    one = epoch_batches(10, 4, seed=3, epoch=1)
    assert [len(b) for b in one] == [4, 4]  # drop_last
    assert one == epoch_batches(10, 4, seed=3, epoch=1)
    assert one != epoch_batches(10, 4, seed=3, epoch=2)
    r0 = epoch_batches(10, 4, seed=3, epoch=1, world_size=2, rank=0)
    r1 = epoch_batches(10, 4, seed=3, epoch=1, world_size=2, rank=1)
    assert [a + b for a, b in zip(r0, r1, strict=True)] == one  # same global batches
    assert epoch_batches(3, 16, seed=0, epoch=0) and len(epoch_batches(3, 16, 0, 0)[0]) == 3
    assert [len(b) for b in epoch_batches(3, 16, 0, 0, world_size=2, rank=1)] == [1]
    with pytest.raises(ValueError, match="divisible"):
        epoch_batches(10, 3, 0, 0, world_size=2)


def test_val_batches_cover_every_scene_once():
    parts = [i for r in range(3) for b in val_batches(10, 2, 3, r) for i in b]
    assert sorted(parts) == list(range(10))
