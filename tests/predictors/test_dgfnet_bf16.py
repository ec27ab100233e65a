"""DGFNet under bf16 autocast (`trajbench.precision`) against the same model in fp32.

1. The reference fixture batch (``../shared/fixtures/dgfnet-reference``, the authors' weights) in
   eval mode: bf16 vs fp32 within tolerances set at about 3-4x what was measured (torch 2.13,
   Xeon with AMX-BF16, 2 threads): final trajectories 0.025 m (of up to 1.7 m), first-stage
   trajectories 0.13 m (of up to 10 m), probabilities 5e-4, loss terms 9e-4 relative (the
   classification term; the others under 2e-4), the same difficulty-masker decisions on all 17
   agents. The fixture's endpoint spreads all lie within 0.21 m of tau = 5 m (the closest
   0.015 m) and bf16 moves a spread by up to 0.041 m, so decisions are required to agree only
   where the fp32 spread is more than `SPREAD_TOL` from tau, and the trajectories are compared
   on the agents whose decisions agree (a flipped decision changes that agent's input).
2. 100 Adam steps on one fixed small synthetic batch, bf16 vs fp32 from the same
   initialisation: the final loss within 10 % (measured 0.1-0.8 % over seeds 0-2; 0-1.6 % with
   torch's kernels forced to AVX2, ``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2``, as a
   stand-in for a CPU without bf16: there the two runs took 2.5 s and 3.6 s on a loaded
   2-core machine). Never skipped.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from dgfnet_reference import padded_batch_from_reference
from dgfnet_synthetic import random_batch

from trajbench.precision import autocast, upcast
from trajbench.predictors.dgfnet import DGFNet, DGFNetConfig, load_reference_state_dict

FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "dgfnet-reference"
TRAJ_TOL = 0.1  # m, measured 0.025
FIRST_STAGE_TOL = 0.4  # m, measured 0.13
PROB_TOL = 2e-3  # measured 5e-4
LOSS_RTOL = 5e-3  # measured 9e-4 (cls_loss), under 2e-4 for the others
SPREAD_TOL = 0.1  # m, measured 0.041
#: a DGFNet small enough for 100 CPU steps in seconds (one FPN scale, width 16, one layer each)
TINY = {"d_actor": 16, "d_lane": 16, "d_rpe": 16, "d_embed": 16, "d_decoder_first": 16,
        "d_decoder_final": 32, "n_interact": 1, "n_scene_layer": 1, "n_edge_update_layers": 1,
        "n_fpn_scale": 1, "dropout": 0.0}


@pytest.fixture(scope="module")
def reference():
    if not (FIXTURES / "weights.pt").is_file():
        pytest.skip(f"DGFNet reference fixtures not found at {FIXTURES}")
    model = DGFNet()
    assert load_reference_state_dict(model, torch.load(FIXTURES / "weights.pt",
                                                       weights_only=True)) == []
    inputs = torch.load(FIXTURES / "inputs.pt", weights_only=True)
    return model.eval(), padded_batch_from_reference(inputs)


def _spread(first: torch.Tensor) -> torch.Tensor:
    end = first[..., -1, :]
    return torch.linalg.vector_norm(end - end.mean(dim=2, keepdim=True), dim=-1).mean(dim=-1)


def test_reference_batch_in_bf16_matches_fp32(reference):
    model, batch = reference
    mask = batch["agents", "mask"]
    with torch.no_grad():
        fp32 = model(batch)
        loss32 = model.loss(fp32, batch)
        with autocast("bf16", "cpu"):
            raw = model(batch)
        bf16 = upcast(raw)
        loss16 = model.loss(bf16, batch)
    # the softmax over modes ran in fp32, the trunk in bf16
    assert raw.probs.dtype == torch.float32 and raw.trajs.dtype == torch.bfloat16
    torch.testing.assert_close(raw.probs.sum(-1)[mask], torch.ones(int(mask.sum())), atol=1e-6,
                               rtol=0)
    assert all(p.dtype == torch.float32 for p in model.parameters())

    keep32, keep16 = fp32.extras["dm_keep"][mask], bf16.extras["dm_keep"][mask]
    clear = (_spread(fp32.extras["first_stage"])[mask] - model.config.tau).abs() > SPREAD_TOL
    assert torch.equal(keep16[clear], keep32[clear])
    same = keep16 == keep32
    assert int(same.sum()) >= int(clear.sum()) and int(same.sum()) > 0
    pick = lambda t: t[mask][same]  # noqa: E731
    torch.testing.assert_close(pick(bf16.trajs), pick(fp32.trajs), atol=TRAJ_TOL, rtol=0)
    torch.testing.assert_close(pick(bf16.extras["first_stage"]), pick(fp32.extras["first_stage"]),
                               atol=FIRST_STAGE_TOL, rtol=0)
    torch.testing.assert_close(pick(bf16.probs), pick(fp32.probs), atol=PROB_TOL, rtol=0)
    if bool(same.all()):  # the losses see every agent
        for name in ("reg_loss", "reg_loss_final", "cls_loss", "loss"):
            assert abs(float(loss16[name]) - float(loss32[name])) <= \
                LOSS_RTOL * abs(float(loss32[name])), name
    for value in loss16.values():
        assert value.dtype == torch.float32


def _train(precision: str, steps: int = 100) -> list[float]:
    config = DGFNetConfig(**TINY)
    batch = random_batch([(3, 6), (4, 5)], config, seed=0)
    torch.manual_seed(0)
    model = DGFNet(config).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(steps):
        with autocast(precision, "cpu"):
            forecast = model(batch)
        if precision != "fp32":
            forecast = upcast(forecast)
        loss = model.loss(forecast, batch)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert all(p.dtype == torch.float32 for p in model.parameters())  # fp32 master weights
    assert all(v.dtype == torch.float32 for s in optimizer.state.values() for v in s.values()
               if v.is_floating_point() and v.dim() > 0)
    return losses


def test_100_bf16_steps_reach_the_fp32_loss():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fp32, bf16 = _train("fp32"), _train("bf16")
    finally:
        torch.set_num_threads(threads)
    assert fp32[-1] < 0.6 * fp32[0] and bf16[-1] < 0.6 * bf16[0]  # both learned
    assert abs(bf16[-1] - fp32[-1]) <= 0.1 * fp32[-1], (fp32[-1], bf16[-1])
