"""MetricAccumulator: merging shards equals one pass exactly; groups, masks, NaN, JSON state."""

from __future__ import annotations

import json
import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from trajbench.metrics import MetricAccumulator, displacement_metrics, mean_over
from trajbench.metrics import track_category_labels as cat_labels
from trajbench.scene import ObjectType, TrackCategory


def _batch(rng: np.random.Generator, n: int):
    metrics = {
        "min_fde": torch.from_numpy(rng.gamma(2.0, 1.0, size=n)).float(),
        "min_ade": torch.from_numpy(rng.gamma(2.0, 0.5, size=n)),
        "miss": torch.from_numpy((rng.random(n) < 0.2).astype(np.float64)),
    }
    metrics["min_ade"][rng.random(n) < 0.05] = float("nan")  # agents without ground truth
    types = np.array([t.value for t in ObjectType])[rng.integers(0, 4, size=n)]
    cats = torch.from_numpy(rng.integers(1, 4, size=n))
    groups = {"object_type": types, "category": cat_labels(cats), "bin": rng.integers(0, 3, n)}
    mask = torch.from_numpy(rng.random(n) < 0.9)
    return metrics, groups, mask


def test_merge_equals_one_pass_exactly() -> None:
    rng = np.random.default_rng(0)
    batches = [_batch(rng, int(n)) for n in rng.integers(1, 400, size=12)]
    one = MetricAccumulator()
    for metrics, groups, mask in batches:
        one.update(metrics, groups, mask)
    shards = [MetricAccumulator() for _ in range(3)]
    for i, (metrics, groups, mask) in enumerate(batches):
        shards[(i * 7) % 3].update(metrics, groups, mask)
    merged = MetricAccumulator()
    for shard in reversed(shards):
        merged.merge(shard)
    assert merged.state_dict() == one.state_dict()
    assert json.dumps(merged.compute(), sort_keys=True) == json.dumps(one.compute(), sort_keys=True)
    restored = MetricAccumulator.from_state_dict(json.loads(json.dumps(one.state_dict())))
    assert restored.state_dict() == one.state_dict()
    assert json.dumps(restored.compute()) == json.dumps(one.compute())


def test_means_are_correctly_rounded_and_nan_is_omitted() -> None:
    rng = np.random.default_rng(1)
    metrics, groups, mask = _batch(rng, 500)
    acc = MetricAccumulator()
    acc.update(metrics, groups, mask)
    out = acc.compute()
    m = mask.numpy()
    ade = metrics["min_ade"].numpy()[m]
    kept = ade[np.isfinite(ade)]
    assert out["overall"]["n"] == int(m.sum())
    assert out["overall"]["min_ade"] == float(sum(Fraction(float(v)) for v in kept) / len(kept))
    assert acc.omitted()["overall"]["min_ade"] == int(np.isnan(ade).sum()) > 0
    fde = metrics["min_fde"].numpy().astype(np.float64)
    vehicle = m & (groups["object_type"] == "vehicle")
    assert out["by"]["object_type"]["vehicle"]["n"] == int(vehicle.sum())
    assert out["by"]["object_type"]["vehicle"]["min_fde"] == mean_over(fde[vehicle])
    assert set(out["by"]["category"]) <= {"unscored", "scored", "focal"}
    assert set(out["by"]["bin"]) == {"0", "1", "2"}


def test_with_displacement_metrics_and_empty_cells() -> None:
    pred = torch.zeros(3, 2, 4, 2)
    gt = torch.ones(3, 4, 2)
    valid = torch.tensor([[True] * 4, [True] * 4, [False] * 4])
    acc = MetricAccumulator()
    acc.update(displacement_metrics(pred, gt, valid=valid), {"object_type": ["a", "a", "b"]})
    out = acc.compute()
    assert out["overall"]["min_fde"] == pytest.approx(math.sqrt(2))
    assert math.isnan(out["by"]["object_type"]["b"]["min_fde"])  # its only agent had no gt
    assert acc.omitted()["by"]["object_type"]["b"]["min_fde"] == 1
    assert MetricAccumulator().compute() == {"overall": {"n": 0}, "by": {}}


def test_validation() -> None:
    acc = MetricAccumulator()
    with pytest.raises(ValueError, match="length"):
        acc.update({"a": torch.zeros(3), "b": torch.zeros(4)})
    with pytest.raises(ValueError, match="labels"):
        acc.update({"a": torch.zeros(3)}, {"g": ["x"]})
    with pytest.raises(ValueError, match="version"):
        MetricAccumulator.from_state_dict({"version": 99, "cells": []})
    assert cat_labels([TrackCategory.FOCAL, 0]).tolist() == ["focal", "fragment"]


def test_infinite_values_poison_the_mean_and_nan_is_omitted():
    acc = MetricAccumulator()
    acc.update({"min_fde": np.array([1.0, np.nan, 3.0])})
    assert acc.compute()["overall"]["min_fde"] == 2.0
    acc.update({"min_fde": np.array([np.inf])})
    assert acc.compute()["overall"]["min_fde"] == float("inf")
    assert acc.omitted()["overall"]["min_fde"] == 1
    again = MetricAccumulator.from_state_dict(acc.state_dict())
    assert again.compute()["overall"]["min_fde"] == float("inf")
