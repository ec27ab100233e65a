"""LaneGCN: parameter counts per block, shapes, frames, padding independence and a short fit.

Batches come from the real pipeline (synthetic AV1 scenes with maps → preprocess → cache →
`SceneDataset` → `collate_scenes`), so the lane graph and the lane-local features are the ones the
model sees in a benchmark run.
"""

from __future__ import annotations

import math

import pytest
import torch
from virtual_device import virtual_device

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.data.preprocess import preprocess
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter
from trajbench.forecast import local_to_scene
from trajbench.predictors.lanegcn import LaneGCN, LaneGCNConfig, lanegcn_loss
from trajbench.registry import PREDICTORS

#: section 3 of the reference spec (LaneGCN's own config, instantiated on CPU)
BLOCKS = {
    "actor_net": 422_720,
    "map_net": 1_084_672,
    "a2m": 282_624,
    "m2m": 1_050_624,
    "m2a": 265_472,
    "a2a": 265_472,
    "pred_net": 329_577,
}


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    root = tmp_path_factory.mktemp("lanegcn-av1")
    generate("av1", root / "data", 3, seed=0, split="train", progress=False)
    report = preprocess(SyntheticAdapter(), root / "data", "train", root / "cache", progress=False)
    ds = SceneDataset(report.cache_dir)
    return [ds[i] for i in range(len(ds))]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return LaneGCN().eval()


def test_parameter_count_matches_the_reference_per_block(model):
    counts = {name: sum(p.numel() for p in m.parameters()) for name, m in model.named_children()}
    assert counts == BLOCKS
    assert model.num_parameters() == 3_701_161 == sum(BLOCKS.values())


def test_registered():
    entry = PREDICTORS.get("lanegcn")
    assert entry.config is LaneGCNConfig and entry.description.startswith("LaneGCN")
    assert isinstance(entry.build(), LaneGCN)


def test_actor_input_is_scene_frame_displacements_of_the_last_observed_run():
    t = 6
    x = torch.arange(t, dtype=torch.float32)  # 1 m/step along the local x axis
    flag = torch.tensor([1.0, 1.0, 0.0, 1.0, 1.0, 1.0])  # a gap at step 2
    hist = torch.stack([x, torch.zeros(t), flag])[None]
    cos, sin = torch.tensor([0.0]), torch.tensor([1.0])  # heading +90 deg: local x → scene y
    out = LaneGCN.actor_input(hist, cos, sin)[0]
    torch.testing.assert_close(out[2], torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0, 1.0]))
    torch.testing.assert_close(out[0], torch.zeros(t), atol=1e-6, rtol=0)
    torch.testing.assert_close(out[1], torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, 1.0]))


def test_forward_shapes_frames_and_backward(samples):
    torch.manual_seed(0)
    model = LaneGCN().train()
    batch = collate_scenes(samples)
    captured = {}
    model.pred_net.register_forward_hook(lambda m, i, o: captured.update(reg=o[0], score=o[1]))
    out = model(batch)
    mask = batch["agents", "mask"]
    b, a = mask.shape
    assert out.trajs.shape == (b, a, 6, 30, 2) and out.probs.shape == (b, a, 6)
    torch.testing.assert_close(out.probs.sum(-1), torch.ones(b, a))
    assert torch.isfinite(out.trajs).all()
    probs = out.probs[mask]
    assert (probs[:, :-1] >= probs[:, 1:]).all()  # modes sorted by score, as in the original
    # agent-local output = the scene-frame offsets of the regressors, rotated by the heading
    order = captured["score"].argsort(dim=1, descending=True, stable=True)
    reg = captured["reg"].gather(1, order[:, :, None, None].expand_as(captured["reg"]))
    zero = torch.zeros_like(batch["agents", "ctrs"])
    scene = local_to_scene(out.trajs, zero, batch["agents", "vecs"])[mask]
    torch.testing.assert_close(scene, reg, atol=1e-4, rtol=1e-5)
    losses = model.loss(out, batch)
    assert set(losses) == {"reg_loss", "cls_loss", "loss"}
    losses["loss"].backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert sum(float(p.grad.abs().sum()) for p in model.map_net.parameters()) > 0


def _perturb_padding(batch):
    """Random values in every padded agent/lane slot and every masked lane-graph edge."""
    g = torch.Generator().manual_seed(3)
    out = batch.clone()
    for group, keys in (
        ("agents", ("history", "ctrs", "vecs")),
        ("lanes", ("features", "ctrs", "vecs")),
    ):
        pad = ~out[group, "mask"]
        for key in keys:
            value = out[group, key]
            noise = torch.randn(value.shape, generator=g) * 20
            out[group, key] = torch.where(
                pad.view(pad.shape + (1,) * (value.dim() - 2)), noise, value
            )
    for rel in out["lane_graph"].keys(include_nested=False):
        if rel.endswith("_mask"):
            continue
        edges, mask = out["lane_graph", rel], out["lane_graph", f"{rel}_mask"]
        noise = torch.randint(0, 10, edges.shape, generator=g)
        out["lane_graph", rel] = torch.where(mask[..., None], edges, noise)
    return out


def test_padded_slots_and_other_scenes_do_not_change_real_outputs(model, samples):
    batch = collate_scenes(samples)
    mask = batch["agents", "mask"]
    with torch.no_grad():
        ref = model(batch)
        noisy = model(_perturb_padding(batch))
        alone = model(collate_scenes(samples[1:2]))
    torch.testing.assert_close(noisy.trajs[mask], ref.trajs[mask], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(noisy.probs[mask], ref.probs[mask], atol=1e-6, rtol=1e-5)
    n = int(mask[1].sum())
    assert alone.trajs.shape[1] == n
    torch.testing.assert_close(alone.trajs[0], ref.trajs[1, :n], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(alone.probs[0], ref.probs[1, :n], atol=1e-5, rtol=1e-4)


def test_no_interaction_pairs_still_runs(samples):
    torch.manual_seed(0)
    cfg = LaneGCNConfig(actor2map_dist=-1.0, map2actor_dist=-1.0, actor2actor_dist=-1.0)
    with torch.no_grad():
        out = LaneGCN(cfg).eval()(collate_scenes(samples[:1]))
    assert torch.isfinite(out.trajs).all() and torch.isfinite(out.probs).all()


def test_train_step_and_eval_forward_stay_within_the_host_sync_budget(samples):
    """GPU-friendly: a training step (forward, loss, backward) makes at most 2 host syncs, an
    eval forward at most 1 (the counts read back once), and no host tensor meets a device tensor
    (`virtual_device` raises DeviceViolation). Small widths: the syncs do not depend on them."""
    torch.manual_seed(0)
    model = LaneGCN(LaneGCNConfig(n_actor=32, n_map=32)).train()
    batch = collate_scenes(samples)  # scenes with different agent and lane counts
    assert len(set(batch["agents", "mask"].sum(1).tolist())) > 1
    with virtual_device() as mode:
        model, batch = mode.tag(model), mode.tag(batch)
        mode.reset()
        out = model(batch)
        model.loss(out, batch)["loss"].backward()
        train = (len(mode.syncs), mode.report())
        model.eval()
        mode.reset()
        with torch.no_grad():
            model(batch)
        evaluation = (len(mode.syncs), mode.report())
    assert train[0] <= 2, train[1]
    assert evaluation[0] <= 1, evaluation[1]


def test_loss_uses_raw_scores_and_the_winning_mode():
    gt = torch.zeros(1, 30, 2)
    trajs = torch.zeros(1, 6, 30, 2)
    trajs[0, 1:] += torch.arange(1, 6, dtype=torch.float32)[:, None, None]  # mode 0 is exact
    valid = torch.ones(1, 30, dtype=torch.bool)
    cfg = LaneGCNConfig()
    out = lanegcn_loss(torch.tensor([[5.0, 1, 1, 1, 1, 1]]), trajs, gt, valid, cfg)
    assert out["reg_loss"] == 0 and out["cls_loss"] == 0  # winner scores above every margin
    out = lanegcn_loss(torch.tensor([[1.0, 1.1, 0, 0, 0, 0]]), trajs, gt, valid, cfg)
    # one violation: mode 1 (gap -0.1 gives 0.2 + 0.1); modes 2-5 lead by 1.0 > margin
    assert math.isclose(float(out["cls_loss"]), 0.3, rel_tol=1e-5)
    none = lanegcn_loss(torch.zeros(1, 6), trajs, gt, torch.zeros(1, 30, dtype=torch.bool), cfg)
    assert float(none["loss"]) == 0.0  # agents without a valid future step are skipped


def test_loss_decreases_over_30_adam_steps(samples):
    torch.manual_seed(0)
    model = LaneGCN().train()
    batch = collate_scenes(samples[1:2])
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    history = []
    for _ in range(30):
        loss = model.loss(model(batch), batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
    assert sum(history[-3:]) / 3 < 0.6 * sum(history[:3]) / 3, history[::5]
