"""Per-mode ADE / FDE: parity with av2's compute_ade / compute_fde, mask rules, chunking."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval import metrics as av2m

from trajbench.metrics import errors
from trajbench.metrics.errors import ade_fde_per_mode, ade_per_mode, fde_per_mode, last_valid_index


def test_parity_with_av2_float64() -> None:
    """1,200 random agents in float64: every mode's ADE and FDE within 1e-12 of av2's."""
    rng = np.random.default_rng(0)
    n, k, t = 1200, 6, 30
    pred = rng.normal(scale=5.0, size=(n, k, t, 2))
    gt = rng.normal(scale=5.0, size=(n, t, 2))
    pred[::7, 3] = pred[::7, 1]  # duplicated modes
    ade, fde = ade_fde_per_mode(torch.from_numpy(pred), torch.from_numpy(gt))
    ref_ade = np.stack([av2m.compute_ade(pred[i], gt[i]) for i in range(n)])
    ref_fde = np.stack([av2m.compute_fde(pred[i], gt[i]) for i in range(n)])
    assert ade.dtype == torch.float64
    np.testing.assert_allclose(ade.numpy(), ref_ade, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fde.numpy(), ref_fde, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fde_per_mode(torch.from_numpy(pred), torch.from_numpy(gt)), fde)


def test_float32_stays_float32_and_chunks_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(1)
    pred = torch.randn(37, 4, 9, 2, generator=g)
    gt = torch.randn(37, 9, 2, generator=g)
    valid = torch.rand(37, 9, generator=g) > 0.3
    whole = ade_fde_per_mode(pred, gt, valid)
    monkeypatch.setattr(errors, "CHUNK_COORDS", 100)  # 1 agent per chunk
    chunked = ade_fde_per_mode(pred, gt, valid)
    assert whole[0].dtype == torch.float32
    for a, b in zip(whole, chunked, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)


def test_last_valid_step_rules() -> None:
    gt = torch.zeros(4, 4, 2, dtype=torch.float64)
    pred = torch.tensor([[1.0, 0], [2, 0], [3, 0], [4, 0]], dtype=torch.float64)
    pred = pred.expand(4, 1, 4, 2)
    valid = torch.tensor(
        [
            [True, True, False, False],  # FDE at step 1, ADE over steps 0-1
            [True, False, True, False],  # a gap: FDE at step 2, ADE over steps 0 and 2
            [True, True, True, True],
            [False, False, False, False],  # nothing valid: NaN
        ]
    )
    ade, fde = ade_fde_per_mode(pred, gt, valid)
    assert fde[:3, 0].tolist() == [2.0, 3.0, 4.0]
    assert ade[:3, 0].tolist() == [1.5, 2.0, 2.5]
    assert math.isnan(ade[3, 0]) and math.isnan(fde[3, 0])
    torch.testing.assert_close(fde_per_mode(pred, gt, valid), fde, equal_nan=True)
    torch.testing.assert_close(ade_per_mode(pred, gt, valid), ade, equal_nan=True)


def test_invalid_steps_ignore_garbage_ground_truth() -> None:
    pred = torch.zeros(1, 2, 3, 2)
    gt = torch.tensor([[[0.0, 1.0], [float("nan"), 0.0], [float("inf"), 5.0]]])
    valid = torch.tensor([[True, False, False]])
    ade, fde = ade_fde_per_mode(pred, gt, valid)
    assert ade.tolist() == [[1.0, 1.0]] and fde.tolist() == [[1.0, 1.0]]


def test_last_valid_index() -> None:
    idx, has = last_valid_index(torch.tensor([[True, False, True], [False, False, False]]))
    assert idx.tolist() == [2, 0] and has.tolist() == [True, False]


def test_shape_errors() -> None:
    with pytest.raises(ValueError, match="pred"):
        ade_fde_per_mode(torch.zeros(2, 3, 2), torch.zeros(2, 3, 2))
    with pytest.raises(ValueError, match="gt"):
        ade_fde_per_mode(torch.zeros(2, 1, 3, 2), torch.zeros(2, 4, 2))
    with pytest.raises(ValueError, match="valid"):
        ade_fde_per_mode(torch.zeros(2, 1, 3, 2), torch.zeros(2, 3, 2), torch.ones(2, 3))
    empty_ade, empty_fde = ade_fde_per_mode(torch.zeros(0, 6, 3, 2), torch.zeros(0, 3, 2))
    assert empty_ade.shape == (0, 6) and empty_fde.shape == (0, 6)
