"""Forecast contract and the one local → city converter, checked on real scenes' own futures."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.data.preprocess import preprocess
from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.forecast import Forecast, forecast_to_city


def test_shape_checks():
    with pytest.raises(ValueError, match=r"\[B, A, K, T, 2\]"):
        Forecast(torch.zeros(2, 3, 6, 30), torch.zeros(2, 3, 6))
    with pytest.raises(ValueError, match="probs"):
        Forecast(torch.zeros(2, 3, 6, 30, 2), torch.zeros(2, 3, 5))


@pytest.mark.parametrize("mirror", [None, "fixed"])
def test_targets_go_back_to_the_city_frame(av2_root, tmp_path, mirror):
    report = preprocess(Av2Adapter(), av2_root, "val", tmp_path, shard_size=8, limit=6,
                        progress=False)
    ds = SceneDataset(report.cache_dir, mirror_mode=mirror, mirror_prob=0.5, seed=1)
    samples = [ds[i] for i in range(len(ds))]
    if mirror:
        assert any(m["mirrored"] for m, _ in samples)
    batch = collate_scenes(samples, with_rpe=False)
    forecast = Forecast(batch["agents", "future"][:, :, None], torch.ones(batch.batch_size[0],
                        batch["agents", "mask"].shape[1], 1))
    city = forecast_to_city(forecast, batch)[:, :, 0]  # [B, A, T, 2]
    files = Av2Adapter().scenario_files(av2_root, "val")[:6]
    for b, path in enumerate(files):
        scene = Av2Adapter().load(path, "val")
        meta = batch.get_non_tensor("meta")[b]
        for a, track_id in enumerate(meta["agent_ids"]):
            i = scene.tracks.ids.index(track_id)
            valid = scene.tracks.valid[i, 50:]
            expected = scene.tracks.positions[i, 50:][valid]
            got = city[b, a][torch.from_numpy(valid)].numpy()
            assert np.allclose(got, expected, atol=1e-4), (meta["scenario_id"], track_id)
