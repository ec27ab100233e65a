"""Mode selection: top-K by probability with stable ties, renormalisation, validation."""

from __future__ import annotations

import math

import pytest
import torch

from trajbench.metrics.modes import select_modes


def test_top_k_stable_ties_and_renormalisation() -> None:
    prob = torch.tensor([[0.1, 0.3, 0.3, 0.1, 0.2, 0.0]], dtype=torch.float64)
    idx, kept = select_modes(6, 3, prob)
    assert idx.tolist() == [[1, 2, 4]]  # 1 before 2: equal probabilities keep the earlier index
    assert kept[0].tolist() == pytest.approx([0.375, 0.375, 0.25])
    idx, kept = select_modes(6, 4, prob, renormalize=False)
    assert idx.tolist() == [[1, 2, 4, 0]]  # 0 before 3
    assert kept.tolist() == [[0.3, 0.3, 0.2, 0.1]]


def test_without_probabilities_first_k_and_k_above_modes() -> None:
    idx, kept = select_modes(6, 2, None, n=3)
    assert kept is None and idx.tolist() == [[0, 1]] * 3
    idx, _ = select_modes(3, 6, None, n=1)
    assert idx.tolist() == [[0, 1, 2]]
    idx, kept = select_modes(3, 6, torch.tensor([[0.2, 0.2, 0.6]]))
    assert idx.tolist() == [[2, 0, 1]]


def test_zero_probabilities_renormalise_to_nan() -> None:
    _, kept = select_modes(3, 2, torch.tensor([[0.0, 0.0, 0.0]]))
    assert all(math.isnan(v) for v in kept[0].tolist())


def test_validation() -> None:
    with pytest.raises(ValueError, match="negative"):
        select_modes(2, 2, torch.tensor([[-0.1, 1.1]]))
    with pytest.raises(ValueError, match="above 1"):
        select_modes(2, 2, torch.tensor([[0.5, 1.5]]), renormalize=False)
    select_modes(2, 2, torch.tensor([[0.5, 1.5]]))  # fine when renormalised
    with pytest.raises(ValueError, match="NaN"):
        select_modes(2, 2, torch.tensor([[float("nan"), 0.5]]))
    with pytest.raises(ValueError, match="k must"):
        select_modes(2, 0, None, n=1)
    with pytest.raises(ValueError, match="prob must be"):
        select_modes(3, 2, torch.tensor([[0.5, 0.5]]))
