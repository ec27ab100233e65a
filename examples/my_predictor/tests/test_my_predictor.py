"""My predictor: forward shapes and a short fit on a synthetic batch from trajbench."""

from __future__ import annotations

import torch
from my_predictor import MyPredictor, MyPredictorConfig

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.data.preprocess import preprocess
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter, SyntheticConfig
from trajbench.registry import PREDICTORS


def _batch(tmp_path):
    generate("av1", tmp_path / "data", 4, seed=1, split="train", progress=False)
    adapter = SyntheticAdapter(SyntheticConfig(map_radius=20.0))
    report = preprocess(adapter, tmp_path / "data", "train", tmp_path / "cache", progress=False)
    ds = SceneDataset(report.cache_dir)
    return collate_scenes([ds[i] for i in range(len(ds))])


def test_registered_through_the_entry_point():
    assert isinstance(PREDICTORS.get("my_predictor").build(), MyPredictor)


def test_forward_shapes_and_loss_decreases(tmp_path):
    torch.manual_seed(0)
    batch = _batch(tmp_path)
    model = MyPredictor(MyPredictorConfig())
    out = model(batch)
    b, a = batch["agents", "mask"].shape
    assert out.trajs.shape == (b, a, 6, 30, 2) and out.probs.shape == (b, a, 6)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        loss = model.loss(model(batch), batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0]
