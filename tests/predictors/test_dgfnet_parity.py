"""DGFNet against the reference test vectors (``../shared/fixtures/dgfnet-reference``).

The reference weights are imported, the reference flat batch is converted into our padded layout
and the eval-mode outputs must match: trajectories and probabilities within 1e-4 absolute, the
same difficulty-masker decisions, each loss term within 1e-4 relative. Also checks that padded
slots cannot influence real outputs and that batching equals running each scene alone.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from dgfnet_reference import padded_batch_from_reference

from trajbench.predictors.dgfnet import DGFNet, load_reference_state_dict

FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "dgfnet-reference"


def _load(name: str):
    return torch.load(FIXTURES / name, weights_only=True)


@pytest.fixture(scope="module")
def reference():
    if not (FIXTURES / "weights.pt").is_file():
        pytest.skip(f"DGFNet reference fixtures not found at {FIXTURES}")
    weights, inputs, outputs = _load("weights.pt"), _load("inputs.pt"), _load("outputs.pt")
    model = DGFNet()
    ignored = load_reference_state_dict(model, weights)
    assert ignored == []
    model.eval()
    return model, inputs, outputs


def _run(model: DGFNet, batch):
    with torch.no_grad():
        forecast = model(batch)
        losses = model.loss(forecast, batch)
    return forecast, losses


def test_importer_is_strict_and_complete(reference):
    model, _, _ = reference
    weights = _load("weights.pt")
    assert len(weights) == 670
    assert sum(v.numel() for v in weights.values()) == model.num_parameters() == 4_460_327
    bad = dict(weights)
    bad["unexpected.weight"] = torch.zeros(1)
    with pytest.raises(KeyError):
        load_reference_state_dict(DGFNet(), bad)
    short = dict(weights)
    short.pop("trajectory_decoder_final.cls.6.bias")
    with pytest.raises(ValueError):
        load_reference_state_dict(DGFNet(), short)


def test_matches_reference_outputs(reference):
    model, inputs, outputs = reference
    batch = padded_batch_from_reference(inputs)
    forecast, losses = _run(model, batch)
    mask = batch["agents", "mask"]
    ref_traj = torch.cat(outputs["traj_final"])
    ref_first = torch.cat(outputs["traj_first_stage"])
    ref_probs = torch.cat(outputs["probs"])
    ref_keep = torch.cat(outputs["dm_keep"])
    torch.testing.assert_close(forecast.trajs[mask], ref_traj, atol=1e-4, rtol=0)
    torch.testing.assert_close(forecast.extras["first_stage"][mask], ref_first, atol=1e-4, rtol=0)
    torch.testing.assert_close(forecast.probs[mask], ref_probs, atol=1e-4, rtol=0)
    assert torch.equal(forecast.extras["dm_keep"][mask], ref_keep)
    for name in ("reg_loss", "reg_loss_final", "cls_loss", "loss"):
        ref = float(outputs["loss"][name])
        assert abs(float(losses[name]) - ref) <= 1e-4 * abs(ref), name


def test_padded_slots_do_not_leak(reference):
    model, inputs, _ = reference
    batch = padded_batch_from_reference(inputs)
    base, _ = _run(model, batch)
    perturbed = batch.clone()
    g = torch.Generator().manual_seed(1)
    a_mask, l_mask = batch["agents", "mask"], batch["lanes", "mask"]
    for group, key, mask in (
        ("agents", "history", a_mask),
        ("agents", "history_sc", a_mask),
        ("lanes", "features", l_mask),
        ("lanes", "features_sc", l_mask),
    ):
        x = perturbed[group, key]
        noise = 50.0 * torch.randn(x.shape, generator=g)
        perturbed[group, key] = torch.where(mask.view(mask.shape + (1,) * (x.dim() - 2)), x, noise)
    valid = torch.cat([a_mask, l_mask], dim=1)
    pair = valid[:, None, :, None] & valid[:, None, None, :]
    rpe = perturbed["rpe"]
    perturbed["rpe"] = torch.where(pair, rpe, 10.0 * torch.randn(rpe.shape, generator=g))
    out, _ = _run(model, perturbed)
    torch.testing.assert_close(out.trajs[a_mask], base.trajs[a_mask], atol=1e-5, rtol=0)
    torch.testing.assert_close(out.probs[a_mask], base.probs[a_mask], atol=1e-6, rtol=0)
    assert torch.equal(out.extras["dm_keep"][a_mask], base.extras["dm_keep"][a_mask])


def test_batched_equals_each_scene_alone(reference):
    model, inputs, _ = reference
    batch = padded_batch_from_reference(inputs)
    together, _ = _run(model, batch)
    for i in range(len(inputs["ACTOR_IDCS"])):
        single = {k: v for k, v in inputs.items() if not isinstance(v, list)}
        single.update({k: [v[i]] for k, v in inputs.items() if isinstance(v, list)})
        # re-base the index lists onto the rows of this scene only
        a_rows, l_rows = inputs["ACTOR_IDCS"][i], inputs["LANE_IDCS"][i]
        single["ACTORS"], single["ACTORS_SC"] = (
            inputs["ACTORS"][a_rows],
            inputs["ACTORS_SC"][a_rows],
        )
        single["LANES"], single["LANES_SC"] = inputs["LANES"][l_rows], inputs["LANES_SC"][l_rows]
        single["ACTOR_IDCS"] = [torch.arange(len(a_rows))]
        single["LANE_IDCS"] = [torch.arange(len(l_rows))]
        alone, _ = _run(model, padded_batch_from_reference(single))
        n = len(a_rows)
        torch.testing.assert_close(together.trajs[i, :n], alone.trajs[0], atol=1e-5, rtol=0)
        torch.testing.assert_close(together.probs[i, :n], alone.probs[0], atol=1e-6, rtol=0)
