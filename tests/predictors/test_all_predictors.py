"""Registry-wide predictor tests on a batch made by the real pipeline (synthetic AV1 with maps).

For every registered predictor: output shapes and probabilities, a scene's output does not depend
on the other scenes of its batch or on what sits in padded slots, backward reaches parameters,
the parameter count is pinned, and 50 Adam steps on a fixed batch lower the loss.
"""

from __future__ import annotations

import pytest
import torch

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.data.preprocess import preprocess
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter
from trajbench.registry import PREDICTORS

#: pinned parameter counts (DGFNet rows: the reference table, 2,304 unused key biases included)
PARAMETERS = {
    "constant_velocity": 0,
    "dgfnet": 4_460_327,
    "dgfnet_agent_base": 1_510_307,
    "dgfnet_dm_sff": 3_861_287,
    "dgfnet_ffi_sff": 4_460_327,
    "dgfnet_scene_base": 1_894_435,
    "dgfnet_sff": 3_568_227,
    "lanegcn": 3_701_161,
}
NAMES = PREDICTORS.names()


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth-av1")
    generate("av1", root / "data", 3, seed=5, split="train", progress=False)
    report = preprocess(SyntheticAdapter(), root / "data", "train", root / "cache",
                        progress=False)
    ds = SceneDataset(report.cache_dir)
    return [trim(*ds[i]) for i in range(len(ds))]


def trim(meta: dict, arrays: dict, agents: int = 6, lanes: int = 16) -> tuple[dict, dict]:
    """Keep the first `agents` agents and `lanes` lane segments (keeps the tests fast)."""
    out = {}
    for key, value in arrays.items():
        if key.startswith("agents/"):
            value = value[:agents]
        elif key.startswith("lanes/"):
            value = value[:lanes]
        elif key.startswith("lane_graph/"):
            value = value[(value < lanes * 10).all(axis=1)]
        out[key] = value
    return {**meta, "agent_ids": meta["agent_ids"][:agents]}, out


def build(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    return PREDICTORS.get(name).build().eval()


def test_every_predictor_is_pinned():
    assert set(NAMES) == set(PARAMETERS)


@pytest.mark.parametrize("name", NAMES)
def test_parameter_count(name):
    assert sum(p.numel() for p in build(name).parameters()) == PARAMETERS[name]


@pytest.mark.parametrize("name", NAMES)
def test_shapes_and_independence_from_the_rest_of_the_batch(name, samples):
    model = build(name)
    batch = collate_scenes(samples)
    with torch.no_grad():
        out = model(batch)
    b, a = batch["agents", "mask"].shape
    assert out.trajs.shape == (b, a, 6, 30, 2) and out.probs.shape == (b, a, 6)
    real = batch["agents", "mask"]
    assert torch.allclose(out.probs[real].sum(-1), torch.ones(int(real.sum())), atol=1e-5)
    assert torch.isfinite(out.trajs[real]).all()
    # scene 1 alone (different padding, no neighbours in the batch) gives the same output
    alone = collate_scenes(samples[1:2])
    with torch.no_grad():
        single = model(alone)
    n = int(alone["agents", "mask"].sum())
    assert torch.allclose(single.trajs[0, :n], out.trajs[1, :n], atol=1e-4)
    assert torch.allclose(single.probs[0, :n], out.probs[1, :n], atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_loss_decreases_over_50_steps(name, samples):
    model = build(name).train()
    batch = collate_scenes(samples)
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        loss = model.loss(model(batch), batch)["loss"]
        assert loss.item() == 0.0  # nothing to train
        return
    torch.manual_seed(1)
    opt = torch.optim.Adam(params, lr=1e-3)
    losses = []
    for _ in range(50):
        opt.zero_grad()
        loss = model.loss(model(batch), batch)["loss"]
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in params)
    assert sum(losses[-5:]) / 5 < 0.8 * sum(losses[:5]) / 5, losses[::10]
