"""constant_velocity: hand-computed roll-outs, gaps, and standing agents."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from trajbench.registry import PREDICTORS


def batch(past: torch.Tensor, mask: torch.Tensor) -> TensorDict:
    return TensorDict({"agents": {"past": past, "past_mask": mask}}, batch_size=[past.shape[0]])


def test_modes_hand_computed():
    model = PREDICTORS.get("constant_velocity").build()
    t = torch.arange(20, dtype=torch.float32)
    past = torch.stack([(t - 19) * 0.5, torch.zeros(20)], -1)[None, None]  # 5 m/s along +x
    out = model(batch(past, torch.ones(1, 1, 20, dtype=torch.bool)))
    assert out.trajs.shape == (1, 1, 6, 30, 2)
    assert torch.allclose(out.probs.sum(-1), torch.ones(1, 1))
    steps = torch.arange(1, 31, dtype=torch.float32)
    assert torch.allclose(out.trajs[0, 0, 0, :, 0], 0.5 * steps, atol=1e-5)  # mode 0: straight
    assert torch.allclose(out.trajs[0, 0, 3, -1], torch.tensor([0.75 * 15.0, 0.0]), atol=1e-4)
    # mode 1 turns left at 0.2 rad/s: the first step already has heading 0.02 rad
    assert torch.allclose(out.trajs[0, 0, 1, 0], torch.tensor([0.5 * math.cos(0.02),
                                                               0.5 * math.sin(0.02)]), atol=1e-6)
    assert out.trajs[0, 0, 1, -1, 1] > 0 > out.trajs[0, 0, 2, -1, 1]


def test_gaps_and_single_observations():
    model = PREDICTORS.get("constant_velocity").build()
    past = torch.zeros(1, 2, 20, 2)
    past[0, 0, 17] = torch.tensor([-3.0, 0.0])  # last two valid steps 17 and 19: 2 steps apart
    mask = torch.zeros(1, 2, 20, dtype=torch.bool)
    mask[0, 0, [17, 19]] = True
    mask[0, 1, 19] = True  # only one observation: stands still
    out = model(batch(past, mask))
    assert torch.allclose(out.trajs[0, 0, 0, 0], torch.tensor([1.5, 0.0]))  # 15 m/s x 0.1 s
    assert torch.all(out.trajs[0, 1] == 0)
    assert model.num_parameters() == 0
