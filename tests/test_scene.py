"""Scene validation: every invalid input raises SceneError naming the source and the reason."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scene_factory import make_scene, straight

from trajbench.scene import LaneSegment, Scene, SceneError, SceneMap, TrackCategory


def good(**kwargs) -> Scene:
    t = 110
    return make_scene([straight(t), straight(t, start=(5.0, 0.0))], **kwargs)


def rebuild(scene: Scene, **changes) -> Scene:
    fields = {f.name: getattr(scene, f.name) for f in dataclasses.fields(scene) if f.init}
    fields.update(changes)
    return Scene(**fields)


def test_valid_scene_has_its_focal_index():
    scene = good()
    assert scene.focal_index == 0 and scene.focal_id == "0" and scene.num_steps == 110


def test_nan_position_at_a_valid_step():
    scene = good()
    pos = scene.tracks.positions.copy()
    pos[1, 7, 0] = np.nan
    with pytest.raises(SceneError, match=r"hand-built: track '1' has a NaN or inf position at "
                                         r"step 7"):
        rebuild(scene, tracks=dataclasses.replace(scene.tracks, positions=pos))


def test_nan_at_an_invalid_step_is_ignored():
    t = 110
    valid = np.ones(t, bool)
    valid[7] = False
    scene = make_scene([straight(t), straight(t)], valid=[np.ones(t, bool), valid])
    pos = scene.tracks.positions.copy()
    pos[1, 7] = np.nan
    rebuild(scene, tracks=dataclasses.replace(scene.tracks, positions=pos))


def test_inf_heading():
    t = 110
    heads = [np.zeros(t), np.zeros(t)]
    heads[0][3] = np.inf
    with pytest.raises(SceneError, match="NaN or inf heading"):
        make_scene([straight(t), straight(t)], headings=heads)


def test_non_monotonic_timestamps():
    ts = np.arange(110) * 0.1
    ts[40] = ts[39]
    with pytest.raises(SceneError, match=r"not strictly increasing \(step 39 -> 40\)"):
        rebuild(good(), timestamps=ts)


def test_missing_and_duplicate_focal():
    with pytest.raises(SceneError, match="missing focal track"):
        good(categories=[TrackCategory.SCORED, TrackCategory.UNSCORED])
    with pytest.raises(SceneError, match="2 focal tracks"):
        good(categories=[TrackCategory.FOCAL, TrackCategory.FOCAL])


def test_focal_or_scored_track_shorter_than_the_window():
    t = 110
    short = np.arange(t) >= 3
    with pytest.raises(SceneError, match="focal track '0' is missing 3 of 110 steps"):
        make_scene([straight(t), straight(t)], valid=[short, np.ones(t, bool)])
    with pytest.raises(SceneError, match="scored track '1'"):
        make_scene([straight(t), straight(t)], valid=[np.ones(t, bool), short],
                   categories=[TrackCategory.FOCAL, TrackCategory.SCORED])
    # an unscored track may be short
    make_scene([straight(t), straight(t)], valid=[np.ones(t, bool), short])


def test_step_count_must_match_metadata():
    with pytest.raises(SceneError, match="timestamps but observed_steps"):
        rebuild(good(), timestamps=np.arange(100) * 0.1)


def test_bad_lane_geometry_and_map_flag():
    bad = LaneSegment(id=4, centerline=np.array([[0.0, 0.0], [np.nan, 1.0]]))
    with pytest.raises(SceneError, match="lane 4 centerline contains NaN"):
        good(lanes=(bad,))
    with pytest.raises(SceneError, match=r"expected \[P>=2, 2\]"):
        good(lanes=(LaneSegment(id=5, centerline=np.zeros((1, 2))),))
    scene = good()
    with pytest.raises(SceneError, match="map_available is True"):
        rebuild(scene, meta=dataclasses.replace(scene.meta, map_available=True), map=SceneMap())
