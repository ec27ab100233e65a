"""The AV2 adapter against av2's own objects on every real sample, and on broken files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.map.map_api import ArgoverseStaticMap
from bad_inputs import AV2_CASES, make_av2_corpus

from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.scene import SceneError, TrackCategory

SPLITS = ("val", "test", "fixture-variant")


def all_files(root: Path):
    return [(split, f) for split in SPLITS for f in Av2Adapter().scenario_files(root, split)]


def test_every_sample_is_found(av2_root):
    counts = {s: len(Av2Adapter().scenario_files(av2_root, s)) for s in SPLITS}
    assert counts == {"val": 19, "test": 1, "fixture-variant": 1}


def test_field_by_field_against_av2(av2_root):
    adapter = Av2Adapter()
    for split, path in all_files(av2_root):
        scene = adapter.load(path, split)
        ref = load_argoverse_scenario_parquet(path)
        ref_map = ArgoverseStaticMap.from_json(
            path.with_name(f"log_map_archive_{ref.scenario_id}.json"))
        t = 50 if split == "test" else 110
        assert scene.num_steps == t and scene.meta.observed_steps == 50
        assert scene.meta.future_steps == t - 50
        assert scene.meta.scenario_id == ref.scenario_id and scene.meta.city == ref.city_name
        assert len(scene.tracks) == len(ref.tracks)
        assert scene.focal_id == ref.focal_track_id
        assert np.allclose(scene.timestamps, ref.timestamps_ns[:t] * 1e-9)
        for i, track in enumerate(ref.tracks):
            assert scene.tracks.ids[i] == track.track_id
            assert int(scene.tracks.categories[i]) == track.category.value
            assert scene.tracks.object_types[i].value == track.object_type.value
            steps = [s.timestep for s in track.object_states]
            assert np.flatnonzero(scene.tracks.valid[i]).tolist() == steps
            assert np.array_equal(scene.tracks.positions[i, steps],
                                  np.array([s.position for s in track.object_states]))
            assert np.array_equal(scene.tracks.headings[i, steps],
                                  np.array([s.heading for s in track.object_states]))
            assert np.array_equal(scene.tracks.velocities[i, steps],
                                  np.array([s.velocity for s in track.object_states]))
        assert scene.map.lane_ids == [int(k) for k in ref_map.vector_lane_segments]
        for lane in scene.map.lanes:
            seg = ref_map.vector_lane_segments[lane.id]
            assert np.array_equal(lane.centerline,
                                  ref_map.get_lane_segment_centerline(lane.id)[:, :2])
            assert list(lane.successors) == seg.successors
            assert list(lane.predecessors) == seg.predecessors
            assert lane.left_neighbor == seg.left_neighbor_id
            assert lane.left_mark.value == seg.left_mark_type.value
            assert lane.is_intersection == seg.is_intersection
        assert len(scene.map.drivable_areas) == len(ref_map.vector_drivable_areas)
        assert len(scene.map.crossings) == len(ref_map.vector_pedestrian_crossings)


def test_fixture_variant_equals_its_val_twin(av2_root):
    adapter = Av2Adapter()
    variant = adapter.load(adapter.scenario_files(av2_root, "fixture-variant")[0], "val")
    twin_dir = av2_root / "val" / variant.meta.scenario_id
    twin = adapter.load(twin_dir / f"scenario_{variant.meta.scenario_id}.parquet", "val")
    assert variant.tracks.ids == twin.tracks.ids
    assert np.array_equal(variant.tracks.positions, twin.tracks.positions)
    assert variant.map.lane_ids == twin.map.lane_ids


def test_test_split_has_no_future(av2_root):
    scene = Av2Adapter().load(Av2Adapter().scenario_files(av2_root, "test")[0], "test")
    assert scene.tracks.valid.shape[1] == 50
    focal = scene.focal_index
    assert scene.tracks.categories[focal] == TrackCategory.FOCAL
    assert scene.tracks.valid[focal].all()


@pytest.fixture(scope="module")
def corpus(av2_root, tmp_path_factory):
    src = Av2Adapter().scenario_files(av2_root, "val")[0].parent
    return make_av2_corpus(src, tmp_path_factory.mktemp("bad-av2"))


@pytest.mark.parametrize("case", sorted(AV2_CASES))
def test_bad_input_gives_a_clear_error_naming_the_file(corpus, case):
    with pytest.raises(SceneError) as info:
        Av2Adapter().load(corpus[case], "val")
    assert AV2_CASES[case] in info.value.reason
    assert f"scenario_{case}.parquet" in str(info.value) or case in info.value.source


def test_one_lane_map_loads(corpus):
    scene = Av2Adapter().load(corpus["one-lane"], "val")
    assert len(scene.map.lanes) == 1 and scene.meta.map_available


def test_missing_split_folder_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no \\*/scenario_\\*.parquet"):
        Av2Adapter().scenario_files(tmp_path, "train")
