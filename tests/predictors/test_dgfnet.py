"""DGFNet registry rows: parameter counts, shapes, forward + backward, and a short fit.

Parameter counts are pinned to the section 2.4 table. They include the 2,304 parameters of the
18 attention key biases (``*.multiheadattention.key.bias``) that the reference keeps but never
applies (the full model's count with them is 4,460,327); rows without those blocks have fewer.
"""

from __future__ import annotations

import pytest
import torch
from dgfnet_synthetic import random_batch

from trajbench.predictors.dgfnet import DGFNetConfig
from trajbench.predictors.dgfnet.fusion import query_tiles
from trajbench.registry import PREDICTORS

COUNTS = {
    "dgfnet_scene_base": 1_894_435,
    "dgfnet_agent_base": 1_510_307,
    "dgfnet_sff": 3_568_227,
    "dgfnet_ffi_sff": 4_460_327,
    "dgfnet_dm_sff": 3_861_287,
    "dgfnet": 4_460_327,
}
FIRST_STAGE = {"dgfnet", "dgfnet_ffi_sff", "dgfnet_dm_sff"}
SIZES = [(3, 6), (1, 2), (2, 4)]


@pytest.mark.parametrize("name", list(COUNTS))
def test_parameter_count(name):
    assert PREDICTORS.get(name).build().num_parameters() == COUNTS[name]


def test_registry_rows_and_descriptions():
    assert set(COUNTS) <= set(PREDICTORS.names("dgfnet*"))
    for name in COUNTS:
        assert PREDICTORS.get(name).description


@pytest.mark.parametrize("name", list(COUNTS))
def test_forward_backward_shapes(name):
    torch.manual_seed(0)
    model = PREDICTORS.get(name).build()
    model.train()
    batch = random_batch(SIZES, seed=1)
    out = model(batch)
    b, a = batch["agents", "mask"].shape
    assert out.trajs.shape == (b, a, 6, 30, 2)
    assert out.probs.shape == (b, a, 6)
    torch.testing.assert_close(out.probs.sum(-1), torch.ones(b, a))
    if name in FIRST_STAGE:
        assert out.extras["first_stage"].shape == (b, a, 6, 30, 2)
        assert out.extras["dm_keep"].shape == (b, a) and out.extras["dm_keep"].dtype == torch.bool
    else:
        assert "first_stage" not in out.extras
    losses = model.loss(out, batch)
    assert (losses["reg_loss_final"] > 0) == (name in FIRST_STAGE)
    losses["loss"].backward()
    grads = [p.grad for n, p in model.named_parameters() if not n.endswith("key.bias")]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


def test_loss_decreases_on_fixed_batch():
    torch.manual_seed(0)
    model = PREDICTORS.get("dgfnet").build()
    model.train()
    batch = random_batch([(2, 3), (1, 2)], seed=2)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    history = []
    for _ in range(20):
        loss = model.loss(model(batch), batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
    assert history[-1] < 0.5 * history[0]


def test_av2_sizes_run():
    cfg = DGFNetConfig.av2()
    model = PREDICTORS.get("dgfnet").build(cfg)
    batch = random_batch([(2, 3)], cfg, seed=3)
    out = model(batch)
    assert out.trajs.shape == (1, 2, 6, 60, 2)


def test_layout_follows_the_input_sizes():
    assert DGFNetConfig().layout == "av1" and DGFNetConfig.av2().layout == "av2"
    assert DGFNetConfig(t_fut=12).layout is None  # custom sizes: no layout check
    assert PREDICTORS.get("dgfnet").build(DGFNetConfig.av2()).layout == "av2"
    assert PREDICTORS.get("dgfnet_sff").build().layout == "av1"
    assert DGFNetConfig.layout_hint("av2").split() == [
        "--set", "in_actor=14", "--set", "in_lane=16", "--set", "in_lane_sc=14", "--set",
        "t_obs=48", "--set", "t_fut=60", "--set", "n_fpn_scale=4"]


def test_invalid_switches_rejected():
    with pytest.raises(ValueError):
        DGFNetConfig(agent_branch=False, scene_branch=False)
    with pytest.raises(ValueError):
        DGFNetConfig(agent_branch=False)  # ffi/sff need both branches


def test_query_tiles_cover_every_query_once():
    tiles = query_tiles(3, 50, tile_rows=400)
    assert [(t.start, t.stop) for t in tiles[:2]] == [(0, 2), (2, 4)]
    covered = torch.cat([torch.arange(50)[t] for t in tiles])
    assert torch.equal(covered, torch.arange(50))
    assert len(query_tiles(1, 7, tile_rows=1)) == 7  # at least one query per tile
    assert len(query_tiles(2, 7, tile_rows=10**6)) == 1


def _fusion_run(model, batch, seed):
    torch.manual_seed(seed)
    model.zero_grad()
    out = model(batch)
    model.loss(out, batch)["loss"].backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return out.trajs.detach(), grads


def _assert_same(run, ref):
    torch.testing.assert_close(run[0], ref[0], atol=1e-5, rtol=0)
    assert run[1].keys() == ref[1].keys()
    for name, grad in run[1].items():
        torch.testing.assert_close(grad, ref[1][name], atol=1e-5, rtol=1e-4, msg=name)


def test_query_tiling_does_not_change_the_function():
    """One query per tile gives the outputs and gradients of one tile per size class."""
    torch.manual_seed(0)
    model = PREDICTORS.get("dgfnet").build().eval()
    batch = random_batch([(3, 9), (4, 7), (2, 12)], seed=4)
    model.ac_am_fusion.tile_rows = 10**6
    ref = _fusion_run(model, batch, seed=5)
    model.ac_am_fusion.tile_rows = 1
    _assert_same(_fusion_run(model, batch, seed=5), ref)


def test_checkpointed_tiles_give_the_same_gradients():
    """Recomputing tiles in backward replays the same dropout masks: same outputs, same grads."""
    torch.manual_seed(0)
    model = PREDICTORS.get("dgfnet").build().train()
    batch = random_batch([(3, 9), (4, 7), (2, 12)], seed=4)
    model.ac_am_fusion.tile_rows = 40
    ref = _fusion_run(model, batch, seed=5)
    for layer in model.ac_am_fusion.fuse_scene.fusion:
        layer.checkpoint_tiles = True
    _assert_same(_fusion_run(model, batch, seed=5), ref)


def test_checkpoint_fusion_switch_reaches_every_layer():
    model = PREDICTORS.get("dgfnet").build(DGFNetConfig(checkpoint_fusion=True))
    assert all(layer.checkpoint_tiles for layer in model.ac_am_fusion.fuse_scene.fusion)
    assert model.num_parameters() == COUNTS["dgfnet"]


def test_loss_weights_are_config_overrides():
    model = PREDICTORS.get("dgfnet").build(loss_reg_coef=0.6, loss_first_stage_coef=0.3)
    assert (model.loss_config.reg_coef, model.loss_config.first_stage_coef) == (0.6, 0.3)
    assert model.loss_config.cls_coef == 0.1


@pytest.mark.parametrize(("tile_rows", "bucket_ratio"),
                         [(0, 1.15), (1, 1.15), (64, 1.0), (8192, 1.5), (0, 4.0), (None, 1.15)])
def test_tile_rows_and_bucket_ratio_do_not_change_the_function(tile_rows, bucket_ratio):
    """The kernel-shape fields (left out of the run id) give the reference settings' outputs
    and gradients to 1e-6, in train mode (dropout 0): per-query tiles, one tile per size
    class, one size class per distinct token count (ratio 1) and a few coarse classes."""
    batch = random_batch([(3, 9), (4, 7), (2, 12), (5, 30)], seed=4)
    runs = []
    for config in ({}, {"tile_rows": tile_rows, "bucket_ratio": bucket_ratio}):
        torch.manual_seed(0)
        model = PREDICTORS.get("dgfnet").build(DGFNetConfig(dropout=0.0, **config)).train()
        runs.append(_fusion_run(model, batch, seed=5))
    (out, grads), (ref_out, ref_grads) = runs[1], runs[0]
    real = batch["agents", "mask"].bool()  # padded slots hold whatever the kernels left
    torch.testing.assert_close(out[real], ref_out[real], atol=1e-6, rtol=1e-6)
    assert grads.keys() == ref_grads.keys()
    for name, grad in grads.items():
        torch.testing.assert_close(grad, ref_grads[name], atol=1e-6, rtol=1e-6, msg=name)
