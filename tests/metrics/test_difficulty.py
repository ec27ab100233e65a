"""Difficulty measures (endpoint spread, constant-velocity error) and difficulty bins."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trajbench.metrics import (
    bin_labels,
    bin_names,
    constant_velocity_error,
    constant_velocity_extrapolation,
    difficulty_bins,
    endpoint_spread,
)


def test_endpoint_spread() -> None:
    pred = torch.zeros(2, 3, 4, 2)
    pred[0, 0, -1] = torch.tensor([0.0, 0.0])
    pred[0, 1, -1] = torch.tensor([3.0, 0.0])
    pred[0, 2, -1] = torch.tensor([0.0, 3.0])  # mean (1, 1)
    expected = (math.sqrt(2) + math.sqrt(5) + math.sqrt(5)) / 3
    out = endpoint_spread(pred)
    assert out[0].item() == pytest.approx(expected, rel=1e-6)
    assert out[1].item() == 0.0  # all endpoints equal


def test_constant_velocity_extrapolation_and_error() -> None:
    history = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]], dtype=torch.float64)
    cv = constant_velocity_extrapolation(history, 3)
    assert cv.tolist() == [[[3.0, 0.0], [4.0, 0.0], [5.0, 0.0]]]
    gt = torch.tensor([[[3.0, 0.0], [4.0, 0.0], [5.0, 1.0]]], dtype=torch.float64)
    assert constant_velocity_error(history, gt).tolist() == [1.0]
    valid = torch.tensor([[True, True, False]])  # FDE at the last valid future step
    assert constant_velocity_error(history, gt, valid=valid).tolist() == [0.0]


def test_constant_velocity_with_gaps_and_missing_history() -> None:
    history = torch.tensor(
        [
            [[0.0, 0.0], [9.0, 9.0], [2.0, 0.0], [9.0, 9.0]],  # valid at 0 and 2: v = (1, 0)
            [[9.0, 9.0], [9.0, 9.0], [5.0, 5.0], [9.0, 9.0]],  # one valid step: v = 0
            [[9.0, 9.0], [9.0, 9.0], [9.0, 9.0], [9.0, 9.0]],  # nothing valid: NaN
        ],
        dtype=torch.float64,
    )
    hv = torch.tensor(
        [[True, False, True, False], [False, False, True, False], [False, False, False, False]]
    )
    cv = constant_velocity_extrapolation(history, 2, hv)
    # first future step is 2 steps after the last valid one (step 2 -> time 4)
    assert cv[0].tolist() == [[4.0, 0.0], [5.0, 0.0]]
    assert cv[1].tolist() == [[5.0, 5.0], [5.0, 5.0]]
    assert torch.isnan(cv[2]).all()
    err = constant_velocity_error(
        history, torch.zeros(3, 2, 2, dtype=torch.float64), history_valid=hv
    )
    assert err[0].item() == 5.0 and math.isnan(err[2].item())


def test_fixed_edges_and_nan() -> None:
    values = torch.tensor([0.5, 1.0, 1.5, 2.0, 9.0, float("nan")])
    bins, edges = difficulty_bins(values, edges=[1.0, 2.0])
    assert bins.tolist() == [0, 1, 1, 2, 2, -1]  # [e_{b-1}, e_b): an edge value opens its bin
    assert edges.tolist() == [1.0, 2.0]
    assert bin_names(edges) == ["<1", "[1, 2)", ">=2"]
    labels = bin_labels(bins, edges)
    assert labels.tolist() == ["0:<1", "1:[1, 2)", "1:[1, 2)", "2:>=2", "2:>=2", "nan"]


def test_quantile_bins() -> None:
    values = torch.arange(100, dtype=torch.float64)
    bins, edges = difficulty_bins(values, quantiles=4)
    assert edges.tolist() == pytest.approx([24.75, 49.5, 74.25])
    assert np.bincount(bins.numpy()).tolist() == [25, 25, 25, 25]
    bins2, edges2 = difficulty_bins(values, quantiles=[0.9])
    assert edges2.tolist() == pytest.approx([89.1]) and int((bins2 == 1).sum()) == 10
    with pytest.raises(ValueError, match="exactly one"):
        difficulty_bins(values)
    with pytest.raises(ValueError, match="levels"):
        difficulty_bins(values, quantiles=[1.5])
