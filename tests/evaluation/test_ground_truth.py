"""Ground truth read by the dataset adapters (city frame, canonical row order)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from trajbench.adapter import DatasetAdapter
from trajbench.datasets.synthetic_source import SyntheticAdapter
from trajbench.evaluation.ground_truth import load_ground_truth
from trajbench.scene import SceneError, TrackCategory


def test_ground_truth_from_synthetic(synth_root, synth_gt):
    gt, failures = synth_gt
    assert failures == []
    assert gt.future.shape[1:] == (30, 2) and gt.history.shape[1:] == (20, 2)
    assert gt.scenarios().tolist() == sorted(str(i) for i in range(1, 7))
    assert (gt.categories == TrackCategory.FOCAL).sum() == 6
    adapter = SyntheticAdapter()
    scene = adapter.load(adapter.scenario_files(synth_root, "val")[0], "val")
    rows = np.flatnonzero(gt.scenario_ids == scene.meta.scenario_id)
    assert gt.track_ids[rows].tolist() == list(scene.tracks.ids)  # the scene's track order
    np.testing.assert_array_equal(gt.future[rows], scene.tracks.positions[:, 20:])
    np.testing.assert_array_equal(gt.valid[rows], scene.tracks.valid[:, 20:])
    assert gt.cities[scene.meta.scenario_id] == scene.meta.city
    focal = rows[scene.focal_index]
    np.testing.assert_array_equal(gt.observed_last[focal], scene.tracks.positions[
        scene.focal_index, 19])

    sub, _ = load_ground_truth(adapter, synth_root, "val", scenario_ids=["2", "5"],
                               tracks="focal", progress=False)
    assert sub.scenario_ids.tolist() == ["2", "5"]
    assert (sub.categories == TrackCategory.FOCAL).all()


class _FlakyAdapter(DatasetAdapter):
    """Synthetic data where one file raises SceneError and another an unexpected error."""

    name = "flaky"
    observed_steps, future_steps = 20, 30

    def __init__(self) -> None:
        self.inner = SyntheticAdapter()

    def scenario_files(self, root, split):
        return self.inner.scenario_files(root, split)

    def load(self, path, split):
        if path.stem == "2":
            raise SceneError(path, "missing focal track")
        if path.stem == "4":
            raise KeyError("TIMESTAMP")
        return self.inner.load(path, split)


def test_failed_scenarios_are_reported_and_skipped(synth_root):
    gt, failures = load_ground_truth(_FlakyAdapter(), synth_root, "val", progress=False)
    assert gt.scenarios().tolist() == ["1", "3", "5", "6"]
    assert [Path(f["source"]).stem for f in failures] == ["2", "4"]
    assert failures[0]["reason"] == "missing focal track"
    assert failures[1]["reason"].startswith("unexpected KeyError")


def test_ground_truth_from_real_av2(av2_root, av2_gt):
    gt = av2_gt
    assert len(gt.scenarios()) == 19 and gt.num_steps == 60
    assert (gt.categories == TrackCategory.FOCAL).sum() == 19
    assert (gt.categories >= TrackCategory.SCORED).all()
    assert gt.valid.all()  # AV2 focal / scored tracks cover the whole window
    assert len(set(gt.cities.values())) == 6


def test_test_split_is_a_clear_error(av2_root):
    from trajbench.datasets.argoverse2 import Av2Adapter

    with pytest.raises(ValueError, match="no future steps"):
        load_ground_truth(Av2Adapter(), av2_root, "test", progress=False)
