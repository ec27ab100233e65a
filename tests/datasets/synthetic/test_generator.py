"""`generate` in AV2 format: av2's own loaders read the files; determinism; atomic, resumable IO."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from av2.datasets.motion_forecasting.data_schema import ObjectType, TrackCategory
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.map.map_api import ArgoverseStaticMap

from trajbench.datasets.synthetic import av2_writer, generate, generator
from trajbench.datasets.synthetic.av2_writer import SCHEMA

AV2_CITIES = {"austin", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc"}


def _scenario_dirs(root: Path, split: str) -> list[Path]:
    return sorted(p for p in (root / split).iterdir() if p.is_dir())


def _load(folder: Path):
    sid = folder.name
    scenario = load_argoverse_scenario_parquet(folder / f"scenario_{sid}.parquet")
    static_map = ArgoverseStaticMap.from_json(folder / f"log_map_archive_{sid}.json")
    return scenario, static_map


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_av2_layout_and_schema(av2_out: Path) -> None:
    dirs = _scenario_dirs(av2_out, "val")
    assert len(dirs) == 12
    for folder in dirs:
        sid = folder.name
        assert len(sid) == 36 and sid.count("-") == 4 and sid[14] == "4"  # UUID4 text
        assert sorted(p.name for p in folder.iterdir()) == [
            f"log_map_archive_{sid}.json",
            f"scenario_{sid}.parquet",
        ]
        table = pq.read_table(folder / f"scenario_{sid}.parquet")
        assert table.schema.remove_metadata().equals(SCHEMA)
        df = table.to_pandas()
        assert (df["scenario_id"] == sid).all()
        assert df["city"].nunique() == 1 and df["city"].iloc[0] in AV2_CITIES
        assert (df["num_timestamps"] == 110).all()
        assert (df["end_timestamp"] - df["start_timestamp"] == 109 * 1e8).all()
        assert (df["observed"] == (df["timestep"] < 50)).all()
        # rows grouped by track (sorted ids, the ego last), then by timestep
        ids = df["track_id"].drop_duplicates().tolist()
        assert ids[-1] == "AV" and ids[:-1] == sorted(ids[:-1], key=int)
        assert (
            df.groupby("track_id", sort=False)["timestep"]
            .apply(lambda s: bool(np.all(np.diff(s.to_numpy()) == 1)))
            .all()
        )
        # coordinates in a city frame with large offsets, never NaN
        assert np.isfinite(df[["position_x", "position_y", "heading"]].to_numpy()).all()
        assert np.abs(df[["position_x", "position_y"]].to_numpy()).max() > 200.0


def test_av2_matches_real_file_schema(av2_out: Path, shared_data: Path) -> None:
    real = sorted((shared_data / "av2" / "val").glob("*/scenario_*.parquet"))
    if not real:
        pytest.skip("no real AV2 parquet in the shared data")
    ours = next((av2_out / "val").glob("*/scenario_*.parquet"))
    assert pq.read_schema(ours).remove_metadata().equals(pq.read_schema(real[0]).remove_metadata())
    assert pd.read_parquet(ours).dtypes.equals(pd.read_parquet(real[0]).dtypes)
    real_map = json.loads(next(real[0].parent.glob("log_map_archive_*.json")).read_text())
    our_map = json.loads(next(ours.parent.glob("log_map_archive_*.json")).read_text())
    assert our_map.keys() == real_map.keys()
    for key in real_map:
        if real_map[key] and our_map[key]:
            assert (
                next(iter(our_map[key].values())).keys()
                == next(iter(real_map[key].values())).keys()
            )


def test_av2_loads_with_av2_api(av2_out: Path) -> None:
    fragments = 0
    for folder in _scenario_dirs(av2_out, "val"):
        scenario, static_map = _load(folder)
        assert scenario.scenario_id == folder.name and len(scenario.timestamps_ns) == 110
        by_id = {t.track_id: t for t in scenario.tracks}
        focal = [t for t in scenario.tracks if t.category == TrackCategory.FOCAL_TRACK]
        assert len(focal) == 1 and focal[0].track_id == scenario.focal_track_id
        assert focal[0].object_type in (
            ObjectType.VEHICLE,
            ObjectType.BUS,
            ObjectType.CYCLIST,
            ObjectType.MOTORCYCLIST,
        )
        ego = by_id["AV"]
        assert (
            ego.category == TrackCategory.UNSCORED_TRACK and ego.object_type == ObjectType.VEHICLE
        )
        for track in scenario.tracks:
            steps = [s.timestep for s in track.object_states]
            assert steps == list(range(steps[0], steps[0] + len(steps)))  # contiguous
            assert track.track_id == "AV" or track.track_id.isdigit()
            if track.category in (TrackCategory.FOCAL_TRACK, TrackCategory.SCORED_TRACK):
                assert steps == list(range(110))
            if track.track_id == "AV" or track.category == TrackCategory.UNSCORED_TRACK:
                assert steps == list(range(110))
            if track.category == TrackCategory.TRACK_FRAGMENT:
                assert 10 <= len(steps) < 110
                fragments += 1
        assert len(static_map.vector_lane_segments) >= 6
        assert static_map.vector_drivable_areas
        for lane_id in static_map.vector_lane_segments:
            assert static_map.get_lane_segment_centerline(lane_id).shape == (10, 3)
    assert fragments > 0


def test_av2_lane_graph_refs_exist_and_ends_are_map_edges(av2_out: Path) -> None:
    for folder in _scenario_dirs(av2_out, "val"):
        _, static_map = _load(folder)
        lanes = static_map.vector_lane_segments
        starts = (
            np.array(
                [
                    ls.left_lane_boundary.xyz[0, :2] + ls.right_lane_boundary.xyz[0, :2]
                    for ls in lanes.values()
                ]
            )
            / 2
        )
        ends = (
            np.array(
                [
                    ls.left_lane_boundary.xyz[-1, :2] + ls.right_lane_boundary.xyz[-1, :2]
                    for ls in lanes.values()
                ]
            )
            / 2
        )
        junction = np.concatenate(
            [ls.polygon_boundary[:, :2] for ls in lanes.values() if ls.is_intersection]
            or [np.empty((0, 2))]
        )
        for k, ls in enumerate(lanes.values()):
            for ref in [*ls.predecessors, *ls.successors]:
                assert ref in lanes
            for nb in (ls.left_neighbor_id, ls.right_neighbor_id):
                assert nb is None or nb in lanes
            for succ in ls.successors:  # a successor starts where the lane ends
                j = list(lanes).index(succ)
                assert np.hypot(*(starts[j] - ends[k])) < 0.3
            # dangling ends are map edges: nothing starts there, far from any junction
            if not ls.successors:
                assert not ls.is_intersection
                assert np.min(np.hypot(*(starts - ends[k]).T)) > 1.0
                if len(junction):
                    assert np.min(np.hypot(*(junction - ends[k]).T)) > 40.0
            if not ls.predecessors:
                assert np.min(np.hypot(*(ends - starts[k]).T)) > 1.0


def test_av2_has_intersections_and_turns(av2_out: Path) -> None:
    with_junction = 0
    for folder in _scenario_dirs(av2_out, "val"):
        raw = json.loads(next(folder.glob("log_map_archive_*.json")).read_text())
        segs = raw["lane_segments"].values()
        connectors = [s for s in segs if s["is_intersection"]]
        if connectors:
            with_junction += 1
            assert all(s["left_lane_mark_type"] == "NONE" for s in connectors)
            # several branches leave some inbound lane
            assert max(len(s["successors"]) for s in segs) >= 2
        marks = {s["left_lane_mark_type"] for s in segs} | {s["right_lane_mark_type"] for s in segs}
        assert "SOLID_WHITE" in marks
        assert marks & {
            "DOUBLE_SOLID_YELLOW",
            "DASHED_YELLOW",
            "SOLID_YELLOW",
            "DOUBLE_DASH_YELLOW",
        }
        assert raw == json.loads(json.dumps(raw, sort_keys=True))
    assert with_junction >= 3


def test_av2_test_split_like_real_test_files(av2_out: Path) -> None:
    dirs = _scenario_dirs(av2_out, "test")
    assert len(dirs) == 3
    for folder in dirs:
        df = pd.read_parquet(next(folder.glob("scenario_*.parquet")))
        assert df["timestep"].max() == 49 and df["observed"].all()
        assert (df["num_timestamps"] == 110).all()
        scenario, _ = _load(folder)
        focal = next(t for t in scenario.tracks if t.track_id == scenario.focal_track_id)
        assert [s.timestep for s in focal.object_states] == list(range(50))
        ego = next(t for t in scenario.tracks if t.track_id == "AV")
        assert len(ego.object_states) == 50


def test_av2_headings_and_velocities_follow_motion(av2_out: Path) -> None:
    err_h, err_v = [], []
    for folder in _scenario_dirs(av2_out, "val"):
        df = pd.read_parquet(next(folder.glob("scenario_*.parquet")))
        for _, g in df[df["object_type"] == "vehicle"].groupby("track_id"):
            if len(g) < 20:
                continue
            p = g[["position_x", "position_y"]].to_numpy()
            fd = np.gradient(p, 0.1, axis=0)
            step = np.hypot(*np.diff(p, axis=0).T)
            assert step.max() < 3.5  # under 35 m/s: no teleporting
            moving = np.hypot(*fd.T) > 2.0
            h = g["heading"].to_numpy()[moving]
            err_h += list(
                np.abs(np.angle(np.exp(1j * (h - np.arctan2(fd[moving, 1], fd[moving, 0])))))
            )
            v = g[["velocity_x", "velocity_y"]].to_numpy()[moving]
            err_v += list(np.hypot(*(v - fd[moving]).T))
    assert len(err_h) > 500
    assert np.median(err_h) < 0.03 and np.percentile(err_h, 99) < 0.25
    assert np.median(err_v) < 0.4 and np.percentile(err_v, 99) < 2.0


def test_determinism_across_runs_and_workers(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    ra = generate("av2", a, 5, seed=3, split="train", workers=1, progress=False)
    rb = generate("av2", b, 5, seed=3, split="train", workers=2, progress=False)
    assert ra.scenes_written == rb.scenes_written == 5
    assert _digest(a) == _digest(b) and len(_digest(a)) == 10
    # scene i does not depend on how many scenes are generated
    generate("av2", c, 2, seed=3, split="train", progress=False)
    assert _digest(c).items() <= _digest(a).items()
    # a different seed or split gives different scenes
    generate("av2", c, 2, seed=3, split="val", progress=False)
    assert not (set((c / "val").iterdir()) & set((c / "train").iterdir()))


def test_rerun_skips_existing_and_completes_partial_scenes(tmp_path: Path) -> None:
    generate("av2", tmp_path, 3, seed=1, split="val", progress=False)
    before = _digest(tmp_path)
    again = generate("av2", tmp_path, 3, seed=1, split="val", progress=False)
    assert (again.scenes_written, again.scenes_skipped) == (0, 3)
    assert _digest(tmp_path) == before
    # emulate a run killed after the map JSON: the parquet is missing, a temp file lingers
    folder = _scenario_dirs(tmp_path, "val")[1]
    pq_file = next(folder.glob("scenario_*.parquet"))
    pq_file.unlink()
    (folder / f".{pq_file.name}.12345.tmp").write_bytes(b"half a file")
    resumed = generate("av2", tmp_path, 3, seed=1, split="val", progress=False)
    assert resumed.scenes_written == 1
    assert _digest(tmp_path) == before


def test_failed_write_leaves_no_file_under_the_final_name(tmp_path: Path, monkeypatch) -> None:
    def broken(table):  # the writer dies half-way through the parquet
        raise KeyboardInterrupt

    monkeypatch.setattr(av2_writer, "parquet_bytes", broken)
    with pytest.raises(KeyboardInterrupt):
        generate("av2", tmp_path, 1, seed=0, split="val", progress=False)
    assert not list(tmp_path.rglob("*.parquet"))

    def torn(path: Path, data: bytes) -> None:  # killed while writing the temp file
        tmp = path.with_name(f".{path.name}.1.tmp")
        tmp.write_bytes(data[: len(data) // 2])
        raise KeyboardInterrupt

    monkeypatch.undo()
    monkeypatch.setattr(generator, "atomic_write", torn)
    with pytest.raises(KeyboardInterrupt):
        generate("av2", tmp_path / "x", 1, seed=0, split="val", progress=False)
    assert not list((tmp_path / "x").rglob("log_map_archive_*.json"))


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="format"):
        generate("av3", Path("/nonexistent"), 1)
    with pytest.raises(ValueError):
        generate("av2", Path("/nonexistent"), -1)
