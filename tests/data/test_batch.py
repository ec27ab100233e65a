"""Padded batches: every scene's values land in its row, masks are right, RPE matches per scene."""

from __future__ import annotations

import functools
import os
import sys

import numpy as np
import pytest
import torch

from trajbench.data.batch import SceneDataset, collate_scenes, make_loader
from trajbench.data.preprocess import preprocess
from trajbench.datasets.argoverse1 import Av1Adapter
from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.features.builder import build_features
from trajbench.features.rpe import relative_pose_encoding


@pytest.fixture(scope="module")
def av2_samples(av2_root):
    adapter = Av2Adapter()
    files = adapter.scenario_files(av2_root, "val")[:4]
    return [(f.meta, f.arrays) for f in (build_features(adapter.load(p, "val")) for p in files)]


def test_padding_and_masks(av2_samples):
    batch = collate_scenes(av2_samples)
    a_max = max(len(s[1]["agents/ctrs"]) for s in av2_samples)
    l_max = max(len(s[1]["lanes/ctrs"]) for s in av2_samples)
    assert batch.batch_size == torch.Size([4])
    assert batch["agents", "history"].shape == (4, a_max, 14, 48)
    assert batch["lanes", "features"].shape == (4, l_max, 10, 16)
    assert batch["rpe"].shape == (4, 5, a_max + l_max, a_max + l_max)
    for b, (meta, arrays) in enumerate(av2_samples):
        a, lanes = len(arrays["agents/ctrs"]), len(arrays["lanes/ctrs"])
        assert batch["agents", "mask"][b].tolist() == [True] * a + [False] * (a_max - a)
        assert batch["lanes", "mask"][b].sum() == lanes
        for key in ("history", "future", "future_mask", "category", "ctrs"):
            got = batch["agents", key][b, :a].numpy()
            assert np.array_equal(got, arrays[f"agents/{key}"])
            assert not batch["agents", key][b, a:].any()
        assert np.array_equal(batch["lanes", "features_sc"][b, :lanes].numpy(),
                              arrays["lanes/features_sc"])
        edges = arrays["lane_graph/suc_2"]
        assert np.array_equal(batch["lane_graph", "suc_2"][b, : len(edges)].numpy(), edges)
        assert batch["lane_graph", "suc_2_mask"][b].sum() == len(edges)
        own = relative_pose_encoding(
            torch.from_numpy(np.concatenate([arrays["agents/ctrs"], arrays["lanes/ctrs"]])),
            torch.from_numpy(np.concatenate([arrays["agents/vecs"], arrays["lanes/vecs"]])))
        idx = torch.cat([torch.arange(a), a_max + torch.arange(lanes)])
        assert torch.allclose(batch["rpe"][b][:, idx][:, :, idx], own, atol=1e-6)
        assert batch.get_non_tensor("meta")[b]["scenario_id"] == meta["scenario_id"]
        assert torch.equal(batch["scene", "origin"][b], torch.from_numpy(arrays["scene/origin"]))


def test_scenes_without_lanes_collate(shared_data):
    adapter = Av1Adapter()
    files = adapter.scenario_files(shared_data / "av1", "sample")[:3]
    samples = [(f.meta, f.arrays) for f in (build_features(adapter.load(p, "val")) for p in files)]
    batch = collate_scenes(samples)
    assert batch["agents", "history"].shape[2:] == (3, 20)
    assert not batch["lanes", "mask"].any()
    assert batch["rpe"].shape[-1] == batch["agents", "mask"].shape[1] + 1


def test_dataset_mirrors_deterministically(av2_root, tmp_path):
    report = preprocess(Av2Adapter(), av2_root, "val", tmp_path, progress=False)
    plain = SceneDataset(report.cache_dir)
    aug = SceneDataset(report.cache_dir, mirror_mode="fixed", mirror_prob=0.5, seed=3)
    flags = [aug[i][0]["mirrored"] for i in range(len(aug))]
    assert flags == [aug[i][0]["mirrored"] for i in range(len(aug))]  # same draw every time
    assert 0 < sum(flags) < len(flags)
    i = flags.index(True)
    assert np.allclose(aug[i][1]["agents/future"][..., 1], -plain[i][1]["agents/future"][..., 1])
    aug.set_epoch(1)
    assert [aug[j][0]["mirrored"] for j in range(len(aug))] != flags
    batches = list(make_loader(plain, batch_size=8, num_workers=0))
    assert [b.batch_size[0] for b in batches] == [8, 8, 3]


def _mark_worker(folder: str, worker_id: int) -> None:
    import ctypes
    import os
    from pathlib import Path

    signal = ctypes.c_int(-1)
    ctypes.CDLL(None).prctl(2, ctypes.byref(signal), 0, 0, 0)  # PR_GET_PDEATHSIG
    (Path(folder) / f"worker-{worker_id}").write_text(f"{os.getpid()} {signal.value}")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux's")
def test_loader_workers_die_with_the_parent_and_keep_a_callers_init(av2_root, tmp_path):
    import signal

    report = preprocess(Av2Adapter(), av2_root, "val", tmp_path, limit=2, progress=False)
    loader = make_loader(SceneDataset(report.cache_dir), batch_size=1, num_workers=1,
                         with_rpe=False,
                         worker_init_fn=functools.partial(_mark_worker, str(tmp_path)))
    assert len(list(loader)) == 2
    pid, sig = (tmp_path / "worker-0").read_text().split()
    assert int(pid) != os.getpid() and int(sig) == signal.SIGKILL
