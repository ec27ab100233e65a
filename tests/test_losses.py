"""The reference losses: hand-computed pieces, and the reference loss on the DGFNet fixtures."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from trajbench.losses import (
    DGFNetLossConfig,
    dgfnet_loss,
    flatten_agents,
    last_valid_step,
    max_margin_classification,
    smooth_l1_regression,
    winner_take_all,
)

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "dgfnet-reference"


def test_last_valid_step_and_usable():
    valid = torch.tensor([[1, 1, 1, 0], [1, 0, 1, 0], [0, 0, 0, 0], [1, 1, 1, 1]], dtype=torch.bool)
    last, usable = last_valid_step(valid)
    assert last.tolist() == [2, 2, 3, 3] and usable.tolist() == [True, True, False, True]


def test_wta_uses_the_last_valid_step_and_first_minimum():
    gt = torch.zeros(1, 3, 2)
    pred = torch.zeros(1, 3, 3, 2)
    pred[0, 0, 1] = torch.tensor([3.0, 4.0])  # 5 m off at step 1
    pred[0, 1, 1] = torch.tensor([0.0, 1.0])  # 1 m off at step 1, but 9 m off at step 2
    pred[0, 1, 2] = torch.tensor([9.0, 0.0])
    pred[0, 2, 1] = torch.tensor([1.0, 0.0])  # ties with mode 1 at step 1
    best, dist = winner_take_all(pred, gt, torch.tensor([1]))
    assert best.tolist() == [1] and torch.allclose(dist, torch.tensor([[5.0, 1.0, 1.0]]))


def test_smooth_l1_divides_by_valid_steps_not_coordinates():
    gt = torch.zeros(1, 2, 2)
    pred = torch.tensor([[[[0.5, 2.0], [100.0, 100.0]]]])  # [1, 1, 2, 2]
    valid = torch.tensor([[True, False]])
    loss = smooth_l1_regression(pred, torch.tensor([0]), gt, valid)
    assert loss.item() == pytest.approx(0.5 * 0.25 + (2.0 - 0.5))  # one valid step


def test_max_margin_hand_computed():
    prob = torch.tensor([[0.5, 0.4, 0.1], [0.2, 0.3, 0.5]])
    dist = torch.tensor([[1.0, 1.1, 3.0], [2.5, 0.5, 4.0]])
    best = torch.tensor([0, 1])
    # agent 0: winner 0 (1.0 m < 2.0); mode 1 ignored (only 0.1 m worse); mode 2: gap 0.4 >= 0.2
    # agent 1: winner 1; mode 0: 2.0 m worse, gap 0.1 -> 0.1; mode 2: gap -0.2 -> 0.4
    loss = max_margin_classification(prob, dist, best)
    assert loss.item() == pytest.approx((0.1 + 0.4) / 2)
    far = max_margin_classification(prob, dist + 5.0, best)  # no winner within cls_th
    assert far.item() == 0.0


def test_focal_only_switch_and_flatten():
    torch.manual_seed(0)
    pred = torch.randn(2, 3, 6, 30, 2)
    gt = torch.randn(2, 3, 30, 2)
    prob = torch.softmax(torch.randn(2, 3, 6), -1)
    mask = torch.tensor([[True, True, False], [True, False, False]])
    valid = torch.ones(2, 3, 30, dtype=torch.bool)
    p, t, g, v = flatten_agents(mask, prob, pred, gt, valid)
    focal = torch.tensor([True, False, True])
    both = dgfnet_loss(p, t, t, g, v, is_focal=focal, config=DGFNetLossConfig(focal_only=True))
    only = dgfnet_loss(p[focal], t[focal], t[focal], g[focal], v[focal])
    assert torch.allclose(both["loss"], only["loss"])
    with pytest.raises(ValueError, match="focal_only needs is_focal"):
        dgfnet_loss(p, t, t, g, v, config=DGFNetLossConfig(focal_only=True))


@pytest.fixture(scope="module")
def reference():
    if not (FIXTURES / "outputs.pt").is_file():
        pytest.skip(f"reference fixtures not found at {FIXTURES}")
    inputs = torch.load(FIXTURES / "inputs.pt", weights_only=True)
    outputs = torch.load(FIXTURES / "outputs.pt", weights_only=True)
    return inputs, outputs


def test_reference_loss_reproduced(reference):
    inputs, outputs = reference
    cat = torch.cat
    loss = dgfnet_loss(cat(outputs["probs"]), cat(outputs["traj_final"]),
                       cat(outputs["traj_first_stage"]), cat(inputs["TRAJS_FUT"]),
                       cat(inputs["PAD_FUT"]).bool())
    for key in ("reg_loss", "reg_loss_final", "cls_loss", "loss"):
        expected = outputs["loss"][key]
        assert math.isclose(loss[key].item(), expected, rel_tol=1e-4), (key, loss[key], expected)


def test_wta_head_switch():
    torch.manual_seed(1)
    final, first = torch.randn(4, 6, 30, 2), torch.randn(4, 6, 30, 2)
    gt, prob = torch.randn(4, 30, 2), torch.softmax(torch.randn(4, 6), -1)
    valid = torch.ones(4, 30, dtype=torch.bool)
    by_first = dgfnet_loss(prob, final, first, gt, valid,
                           config=DGFNetLossConfig(wta_head="first_stage"))
    best, _ = winner_take_all(first, gt, torch.full((4,), 29))
    expected = 0.2 * smooth_l1_regression(first, best, gt, valid)
    assert torch.allclose(by_first["reg_loss_final"], expected)
    with pytest.raises(ValueError, match="wta_head"):
        dgfnet_loss(prob, final, first, gt, valid, config=DGFNetLossConfig(wta_head="x"))
