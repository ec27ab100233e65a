"""RPE channels and their [key, query] orientation, on hand-computed token pairs."""

from __future__ import annotations

import math

import torch

from trajbench.features.rpe import relative_pose_encoding


def test_two_tokens_hand_computed():
    # token 0 at the origin heading +x; token 1 at (0, 10) heading +y (90 deg)
    ctrs = torch.tensor([[0.0, 0.0], [0.0, 10.0]])
    vecs = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    rpe = relative_pose_encoding(ctrs, vecs)
    assert rpe.shape == (5, 2, 2)
    # entry [a=0, b=1]: cos/sin(theta_0 - theta_1) = cos/sin(-90 deg) = (0, -1); the angle from
    # v_1 (+y) to c_1 - c_0 = (0, 10) is 0 -> (1, 0); distance 10 -> 10 / 50 = 0.2
    assert torch.allclose(rpe[:, 0, 1], torch.tensor([0.0, -1.0, 1.0, 0.0, 0.2]), atol=1e-6)
    # entry [a=1, b=0]: (cos, sin)(90 deg) = (0, 1); angle from v_0 (+x) to c_0 - c_1 = (0, -10)
    # is -90 deg -> (0, -1)
    assert torch.allclose(rpe[:, 1, 0], torch.tensor([0.0, 1.0, 0.0, -1.0, 0.2]), atol=1e-6)
    # diagonal (1, 0, 0, 0, 0)
    for i in range(2):
        assert torch.allclose(rpe[:, i, i], torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0]))


def test_batched_equals_unbatched_and_general_angles():
    torch.manual_seed(0)
    ctrs = torch.randn(3, 7, 2) * 30
    angles = torch.rand(3, 7) * 2 * math.pi
    vecs = torch.stack([angles.cos(), angles.sin()], -1)
    batched = relative_pose_encoding(ctrs, vecs)
    for b in range(3):
        assert torch.allclose(batched[b], relative_pose_encoding(ctrs[b], vecs[b]))
    a, q = 2, 5
    d = ctrs[1, q] - ctrs[1, a]
    phi = math.atan2(d[1], d[0]) - angles[1, q]
    expected = torch.tensor([math.cos(angles[1, a] - angles[1, q]),
                             math.sin(angles[1, a] - angles[1, q]),
                             math.cos(phi), math.sin(phi), float(d.norm()) / 50])
    assert torch.allclose(batched[1, :, a, q], expected, atol=1e-5)
