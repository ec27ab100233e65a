"""The fast AV2 reader against av2's loaders: equal scenes, features, cache items and errors.

The reference is ``Av2Adapter(reader="av2")``: av2's ``load_argoverse_scenario_parquet`` and
``ArgoverseStaticMap.from_json`` followed by the adapter's conversion. Equality is exact: every
array of the same dtype and shape with the same bytes, ids equal in value and type. Files
outside the official schema go through av2's loaders on the fast path too (`OutsideFastPath`);
the tests check both that the real samples take the fast path and that odd files behave alike.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from av2.geometry.interpolate import compute_midpoint_line, interp_arc
from bad_inputs import AV2_CASES, AV2_VALID_CASES, make_av2_corpus

from trajbench.data.batch import SceneDataset
from trajbench.data.preprocess import preprocess
from trajbench.datasets.argoverse2 import Av2Adapter, load_columnar
from trajbench.datasets.av2_columnar import midpoint_centerlines, resample_by_arc
from trajbench.features.builder import build_features
from trajbench.registry import DATASETS
from trajbench.scene import Scene, SceneError

SPLITS = ("val", "test", "fixture-variant")
FAST, REFERENCE = Av2Adapter("fast"), Av2Adapter("av2")


def real_files(root: Path) -> list[tuple[str, Path]]:
    """(split to load as, file) for every real AV2 sample."""
    return [("test" if split == "test" else "val", path) for split in SPLITS
            for path in FAST.scenario_files(root, split)]


def same_array(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Same dtype, shape and bytes (so -0.0 against 0.0 and NaN payloads count)."""
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def typed(values) -> list:
    return [(type(v), v) for v in values]


def assert_same_scene(a: Scene, b: Scene) -> None:
    """Every field of two scenes equal (arrays exactly, NaN where both have it)."""
    assert a.meta == b.meta
    assert same_array(a.timestamps, b.timestamps)
    ta, tb = a.tracks, b.tracks
    assert typed(ta.ids) == typed(tb.ids) and ta.object_types == tb.object_types
    assert ta.roles == tb.roles
    assert (a.meta.scenario_id, a.meta.city) == (b.meta.scenario_id, b.meta.city)
    for name in ("categories", "positions", "valid", "headings", "velocities"):
        assert same_array(getattr(ta, name), getattr(tb, name)), name
    assert len(a.map.lanes) == len(b.map.lanes)
    for la, lb in zip(a.map.lanes, b.map.lanes, strict=True):
        for name in ("id", "lane_type", "is_intersection", "turn_direction", "has_traffic_control",
                     "left_neighbor", "right_neighbor", "predecessors", "successors",
                     "left_mark", "right_mark"):
            x, y = getattr(la, name), getattr(lb, name)
            assert (type(x), x) == (type(y), y), (la.id, name)
        assert typed(la.predecessors + la.successors) == typed(lb.predecessors + lb.successors)
        for name in ("centerline", "left_boundary", "right_boundary"):
            assert same_array(getattr(la, name), getattr(lb, name)), (la.id, name)
    assert [d.id for d in a.map.drivable_areas] == [d.id for d in b.map.drivable_areas]
    for da, db in zip(a.map.drivable_areas, b.map.drivable_areas, strict=True):
        assert same_array(da.polygon, db.polygon)
    assert [c.id for c in a.map.crossings] == [c.id for c in b.map.crossings]
    for ca, cb in zip(a.map.crossings, b.map.crossings, strict=True):
        assert same_array(ca.edge1, cb.edge1) and same_array(ca.edge2, cb.edge2)


def assert_same_outcome(path: Path, split: str = "val") -> Scene | None:
    """Both readers give equal scenes, or `SceneError`s with the same source and reason."""
    try:
        reference = REFERENCE.load(path, split)
    except SceneError as exc:
        with pytest.raises(SceneError) as info:
            FAST.load(path, split)
        assert (info.value.source, info.value.reason) == (exc.source, exc.reason)
        return None
    scene = FAST.load(path, split)
    assert_same_scene(scene, reference)
    return scene


def test_every_real_scene_is_equal_on_both_paths(av2_root):
    files = real_files(av2_root)
    assert len(files) == 21
    for split, path in files:
        scene = assert_same_outcome(path, split)
        assert scene is not None
        # and the real files take the fast path itself (OutsideFastPath would raise here)
        columnar = load_columnar(path, path.with_name(
            f"log_map_archive_{path.stem.removeprefix('scenario_')}.json"), split)
        assert_same_scene(columnar, scene)


def test_every_real_scene_has_equal_features(av2_root):
    for split, path in real_files(av2_root):
        fast = build_features(FAST.load(path, split))
        reference = build_features(REFERENCE.load(path, split))
        assert fast.meta == reference.meta
        assert list(fast.arrays) == list(reference.arrays)
        for key, value in reference.arrays.items():
            got = fast.arrays[key]
            assert got.dtype == value.dtype and same_array(got, value), (path.name, key)


def test_cache_items_are_equal_on_both_paths(av2_root, tmp_path):
    caches = {}
    for reader in ("fast", "av2"):
        adapter = DATASETS.get("av2").build(reader=reader)
        report = preprocess(adapter, av2_root, "val", tmp_path / reader, shard_size=8,
                            progress=False)
        assert report.succeeded == 19 and report.failed == 0
        caches[reader] = SceneDataset(report.cache_dir)
    # the reader is part of the cache version: the two runs do not share a cache
    assert caches["fast"].cache.path.name != caches["av2"].cache.path.name
    for i in range(19):
        (meta_a, a), (meta_b, b) = caches["fast"][i], caches["av2"][i]
        assert meta_a == meta_b and list(a) == list(b)
        for key, value in b.items():
            assert a[key].dtype == value.dtype and same_array(a[key], value), key


def test_reader_option_selects_the_loader():
    assert DATASETS.get("av2").build().reader == "fast"
    assert DATASETS.get("av2").build(reader="av2").reader == "av2"
    assert FAST.fingerprint() != REFERENCE.fingerprint()
    with pytest.raises(ValueError, match="reader must be one of fast, av2"):
        Av2Adapter("pandas")  # type: ignore[arg-type]


# --- the robustness corpus and edge cases: the same outcome on both paths ---------------------


@pytest.fixture(scope="module")
def corpus(av2_root, tmp_path_factory):
    src = FAST.scenario_files(av2_root, "val")[0].parent
    return make_av2_corpus(src, tmp_path_factory.mktemp("bad-av2"))


@pytest.mark.parametrize("case", sorted(AV2_CASES) + list(AV2_VALID_CASES))
def test_robustness_corpus_behaves_the_same(corpus, case):
    scene = assert_same_outcome(corpus[case])
    assert (scene is not None) == (case in AV2_VALID_CASES)


@pytest.fixture(scope="module")
def source(av2_root, tmp_path_factory) -> tuple[pd.DataFrame, dict, Path]:
    """The first real val sample as a DataFrame and a map dict, and a folder for variants."""
    folder = FAST.scenario_files(av2_root, "val")[0].parent
    frame = pd.read_parquet(next(folder.glob("scenario_*.parquet")))
    archive = json.loads(next(folder.glob("log_map_archive_*.json")).read_text())
    return frame, archive, tmp_path_factory.mktemp("av2-edge")


def write_variant(out: Path, name: str, frame: pd.DataFrame, archive: dict | str,
                  index: bool = False) -> Path:
    folder = out / name
    folder.mkdir()
    path = folder / f"scenario_{name}.parquet"
    frame.to_parquet(path, index=index)
    text = archive if isinstance(archive, str) else json.dumps(archive)
    (folder / f"log_map_archive_{name}.json").write_text(text)
    return path


def _first_lane(archive: dict) -> tuple[str, dict]:
    key = next(iter(archive["lane_segments"]))
    return key, archive["lane_segments"][key]


def _frame_edits(frame: pd.DataFrame) -> dict[str, pd.DataFrame]:
    focal = frame["track_id"] == frame["focal_track_id"]
    others = frame[~focal]["track_id"].unique()
    shuffled = frame.sample(frac=1.0, random_state=0)
    repeated = pd.concat([frame, frame[frame["track_id"] == others[0]].head(3)
                          .assign(position_x=lambda d: d["position_x"] + 1.0)])
    null_id = frame.copy()
    null_id["track_id"] = null_id["track_id"].astype(object)
    null_id.loc[null_id["track_id"] == others[1], "track_id"] = None
    bad_step = frame.copy()
    bad_step.loc[bad_step.index[bad_step["track_id"] == others[2]][:1], "timestep"] = 500
    no_focal = frame[~focal]
    not_focal = frame.copy()
    not_focal.loc[focal, "object_category"] = 2
    float32 = frame.astype({"position_x": "float32", "heading": "float32"})
    bad_category = frame.copy()
    bad_category.loc[bad_category["track_id"].isin(others[3:5]), "object_category"] = 9
    null_category = frame.astype({"object_category": "Int64"})
    later_row = null_category.index[null_category["track_id"] == others[5]][1:2]
    null_category.loc[later_row, "object_category"] = pd.NA
    categorical = frame.copy()
    categorical["track_id"] = pd.Categorical(
        frame["track_id"], categories=["zzz-unused", *sorted(frame["track_id"].unique())[::-1]])
    numeric_ids = frame.copy()
    numeric_ids["track_id"] = pd.factorize(frame["track_id"])[0] * 7 + 3
    numeric_ids["focal_track_id"] = int(numeric_ids.loc[focal, "track_id"].iloc[0])
    null_step = frame.astype({"timestep": "Int64"})
    null_step.loc[null_step.index[7], "timestep"] = pd.NA
    null_city = frame.copy()
    null_city["city"] = null_city["city"].astype(object)
    null_city.loc[null_city.index[0], "city"] = None
    return {"bad-category": bad_category, "null-category-later-row": null_category,
            "string-category": frame.astype({"object_category": str}),
            "categorical-track-ids": categorical, "integer-track-ids": numeric_ids,
            "negative-num-timestamps": frame.assign(num_timestamps=-5), "null-city": null_city,
            "string-coordinates": frame.astype({"position_x": str}), "null-timestep": null_step,
            "shuffled-rows": shuffled, "repeated-timestep": repeated, "null-track-id": null_id,
            "timestep-out-of-range": bad_step, "no-focal-states": no_focal,
            "focal-not-focal": not_focal, "float32-columns": float32, "short-grid":
            frame[frame["timestep"] < 100].assign(num_timestamps=100)}


def _map_edits(archive: dict) -> dict[str, dict | str]:
    key, lane = _first_lane(archive)
    lanes = archive["lane_segments"]
    one_point = dict(lane, left_lane_boundary=lane["left_lane_boundary"][:1])
    flat = dict(lane, right_lane_boundary=[lane["right_lane_boundary"][0]] * 3)
    repeated_point = dict(lane, left_lane_boundary=[lane["left_lane_boundary"][0]]
                          + lane["left_lane_boundary"])
    duplicate = {**lanes, "copy": dict(lane, is_intersection=not lane["is_intersection"])}
    no_crossings = {k: v for k, v in archive.items() if k != "pedestrian_crossings"}
    nan_text = json.dumps({**archive, "lane_segments": {
        **lanes, key: dict(lane, left_lane_boundary=[{"x": float("nan"), "y": 0.0, "z": 0.0}]
                           + lane["left_lane_boundary"][1:])}})
    bad_type = {**archive, "lane_segments": {**lanes, key: dict(lane, lane_type="TRAM")}}
    long_boundary = dict(lane, left_lane_boundary=[
        {"x": float(x), "y": float(np.sin(x / 7.0)), "z": 0.01 * x} for x in range(300)])
    missing_key = dict(lane)
    del missing_key["successors"]
    invalid_earlier = {"first": dict(lane, lane_type="TRAM"), **lanes}
    as_ints = json.loads(json.dumps(archive), parse_float=lambda v: int(float(v)))
    none_point = dict(lane, left_lane_boundary=[{"x": None, "y": 0.0, "z": 0.0}]
                      + lane["left_lane_boundary"][1:])
    crossing = next(iter(archive["pedestrian_crossings"].values()))
    return {
        "missing-successors": {**archive, "lane_segments": {**lanes, key: missing_key}},
        "repeated-id-invalid-first": {**archive, "lane_segments": invalid_earlier},
        "integer-coordinates": as_ints,
        "none-coordinate": {**archive, "lane_segments": {**lanes, key: none_point}},
        "empty-crossing-edge": {**archive, "pedestrian_crossings": {
            **archive["pedestrian_crossings"], "x": dict(crossing, id=5, edge1=[])}},
        "huge-lane-id": json.dumps(archive).replace(f'"id": {lane["id"]},',
                                                    f'"id": {2 ** 70},', 1),
        "no-drivable-areas": {k: v for k, v in archive.items() if k != "drivable_areas"},
        "one-point-boundary": {**archive, "lane_segments": {**lanes, key: one_point}},
        "zero-length-boundary": {**archive, "lane_segments": {**lanes, key: flat}},
        "repeated-boundary-point": {**archive, "lane_segments": {**lanes, key: repeated_point}},
        "duplicate-lane-id": {**archive, "lane_segments": duplicate},
        "no-crossings-key": no_crossings,
        "nan-literal": nan_text,
        "unknown-lane-type": bad_type,
        "long-boundary": {**archive, "lane_segments": {**lanes, key: long_boundary}},
        "empty-drivable-area": {**archive, "drivable_areas": {
            **archive["drivable_areas"], "x": {"id": 7, "area_boundary": []}}},
    }


def test_frame_edge_cases_behave_the_same(source):
    frame, archive, out = source
    for name, edited in _frame_edits(frame).items():
        path = write_variant(out, name, edited, archive)
        assert_same_outcome(path, "val")
        assert_same_outcome(path, "test")
    shifted = frame.set_axis(np.arange(len(frame))[::-1] + 3)  # label 0 is not row 0 (or absent)
    for name, edited in {"reversed-index": shifted, "range-index-from-5": frame.set_axis(
            pd.RangeIndex(5, 5 + len(frame)))}.items():
        assert_same_outcome(write_variant(out, name, edited, archive, index=True))


def test_map_edge_cases_behave_the_same(source):
    frame, archive, out = source
    for name, edited in _map_edits(archive).items():
        assert_same_outcome(write_variant(out, name, frame, edited))


# --- the vectorised centerline against av2's functions ----------------------------------------


def test_resampling_equals_interp_arc_bit_for_bit():
    rng = np.random.default_rng(0)
    sizes = np.array([2, 3, 5, 7, 8, 9, 16, 17, 63, 128, 129, 200, 257, 2, 9, 129])
    polylines = [np.cumsum(rng.normal(size=(n, 3)) * [3.0, 3.0, 0.1], axis=0) + 1000.0
                 for n in sizes]
    n_max = sizes.max()
    padded = np.stack([np.concatenate([p, np.repeat(p[-1:], n_max - len(p), 0)])
                       for p in polylines])
    got = resample_by_arc(padded, sizes, 10)
    for row, polyline in zip(got, polylines, strict=True):
        assert np.array_equal(row, interp_arc(10, polyline))


def test_centerlines_equal_compute_midpoint_line():
    rng = np.random.default_rng(1)
    lanes = []
    for n, m in [(2, 2), (10, 3), (1, 5), (4, 1), (30, 140), (3, 3)]:
        left = np.cumsum(rng.normal(size=(n, 3)), axis=0)
        lanes.append((left, left + rng.normal(size=(1, 3)) if n == m else
                      np.cumsum(rng.normal(size=(m, 3)), axis=0)))
    points = np.concatenate([p for pair in lanes for p in pair])
    starts = np.concatenate([[0], np.cumsum([len(p) for pair in lanes for p in pair])])
    got = midpoint_centerlines(points, starts)
    for centerline, (left, right) in zip(got, lanes, strict=True):
        expected, _ = compute_midpoint_line(left, right, 10)
        assert np.array_equal(centerline, expected[:, :2])


def test_synthetic_av2_scenes_are_equal_on_both_paths(tmp_path):
    from trajbench.datasets.synthetic import generate

    generate("av2", tmp_path, 6, seed=2, split="val", progress=False)
    for path in FAST.scenario_files(tmp_path, "val"):
        assert assert_same_outcome(path) is not None

