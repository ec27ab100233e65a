"""`generate` in AV1 format: sequence CSVs, the shared city map files, and the AV1 adapter."""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trajbench.datasets.synthetic import SynthReport, generate

CITIES = {"PIT": 10314, "MIA": 10316}
UUID = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$")


def _read_map(map_dir: Path, city: str):
    cid = CITIES[city]
    root = ET.parse(map_dir / f"pruned_argoverse_{city}_{cid}_vector_map.xml").getroot()
    nodes = {int(n.get("id")): (float(n.get("x")), float(n.get("y"))) for n in root.iter("node")}
    lanes = {}
    for way in root.iter("way"):
        tags = [(t.get("k"), t.get("v")) for t in way.iter("tag")]
        single = {k: v for k, v in tags if k not in ("predecessor", "successor")}
        lanes[int(way.get("lane_id"))] = {
            **single,
            "pred": [int(v) for k, v in tags if k == "predecessor"],
            "succ": [int(v) for k, v in tags if k == "successor"],
            "xy": np.array([nodes[int(nd.get("ref"))] for nd in way.iter("nd")]),
        }
    return root, lanes


def test_av1_csv_shape_and_columns(av1_out: tuple[Path, SynthReport]) -> None:
    out, report = av1_out
    assert report.scenes_written == 10 and len(report.map_files) == 12
    for split, steps in (("train", 50), ("test", 20)):
        files = sorted((out / split / "data").glob("*.csv"), key=lambda p: int(p.stem))
        assert [int(p.stem) for p in files] == list(range(1, len(files) + 1))
        for path in files:
            df = pd.read_csv(path)
            assert list(df.columns) == [
                "TIMESTAMP",
                "TRACK_ID",
                "OBJECT_TYPE",
                "X",
                "Y",
                "CITY_NAME",
            ]
            assert df["TIMESTAMP"].is_monotonic_increasing
            stamps = np.unique(df["TIMESTAMP"])
            assert len(stamps) == steps
            assert np.all(np.abs(np.diff(stamps) - 0.1) < 0.011)
            assert df["CITY_NAME"].nunique() == 1 and df["CITY_NAME"].iloc[0] in CITIES
            assert df["TRACK_ID"].map(lambda s: bool(UUID.match(s))).all()
            roles = df.groupby("TRACK_ID")["OBJECT_TYPE"].agg(["first", "nunique", "size"])
            assert (roles["nunique"] == 1).all()
            assert (roles["first"] == "AGENT").sum() == 1 and (roles["first"] == "AV").sum() == 1
            assert roles.loc[roles["first"].isin(["AGENT", "AV"]), "size"].eq(steps).all()
            assert roles.loc["00000000-0000-0000-0000-000000000000", "first"] == "AV"
            assert (roles["size"] <= steps).all() and len(roles) >= 3
            # the first row of every timestamp is the AV, like the released files
            assert (df.groupby("TIMESTAMP")["OBJECT_TYPE"].first() == "AV").all()


def test_av1_vector_map_parses_and_is_consistent(av1_out: tuple[Path, SynthReport]) -> None:
    map_dir = av1_out[0] / "map_files"
    turns: set[str] = set()
    for city, cid in CITIES.items():
        root, lanes = _read_map(map_dir, city)
        assert root.tag == "ArgoverseVectorMap" and len(lanes) > 300
        for lane in lanes.values():
            assert lane["has_traffic_control"] in ("True", "False")
            assert lane["is_intersection"] in ("True", "False")
            assert lane["turn_direction"] in ("LEFT", "RIGHT", "NONE")
            for key in ("l_neighbor_id", "r_neighbor_id"):
                assert lane[key] == "None" or int(lane[key]) in lanes
            assert all(p in lanes for p in lane["pred"]) and all(s in lanes for s in lane["succ"])
            for s in lane["succ"]:
                assert np.hypot(*(lanes[s]["xy"][0] - lane["xy"][-1])) < 0.05
            assert len(lane["xy"]) >= 2
            if lane["turn_direction"] != "NONE":
                assert lane["is_intersection"] == "True"
            turns.add(lane["turn_direction"])
        table = json.loads((map_dir / f"{city}_{cid}_tableidx_to_laneid_map.json").read_text())
        bbox = np.load(map_dir / f"{city}_{cid}_halluc_bbox_table.npy")
        assert bbox.dtype == np.float64 and bbox.shape == (len(lanes), 4)
        assert sorted(table, key=int) == [str(i) for i in range(len(lanes))]
        assert set(table.values()) == set(lanes)
        for idx, lane_id in table.items():
            xy = lanes[lane_id]["xy"]
            want = [*(xy.min(0) - 1.9), *(xy.max(0) + 1.9)]
            np.testing.assert_allclose(bbox[int(idx)], want, atol=0.01)
    assert turns == {"LEFT", "RIGHT", "NONE"}


def test_av1_raster_and_se2_match_the_lanes(av1_out: tuple[Path, SynthReport]) -> None:
    map_dir = av1_out[0] / "map_files"
    for city, cid in CITIES.items():
        mask = np.load(map_dir / f"{city}_{cid}_driveable_area_mat_2019_05_28.npy")
        se2 = np.load(map_dir / f"{city}_{cid}_npyimage_to_city_se2_2019_05_28.npy")
        height = np.load(map_dir / f"{city}_{cid}_ground_height_mat_2019_05_28.npy")
        assert mask.dtype == np.uint8 and set(np.unique(mask)) == {0, 1}
        assert height.shape == mask.shape and np.issubdtype(height.dtype, np.floating)
        assert se2.shape == (3, 3) and se2.dtype == np.float64
        np.testing.assert_array_equal(se2[:2, :2], np.eye(2))
        assert 0.01 < mask.mean() < 0.3
        _, lanes = _read_map(map_dir, city)
        pts = np.concatenate([lane["xy"] for lane in lanes.values()])
        img = np.floor((se2 @ np.c_[pts, np.ones(len(pts))].T)[:2]).astype(int)  # city -> image
        cols, rows = img
        assert (cols >= 0).all() and (cols < mask.shape[1]).all()
        assert (rows >= 0).all() and (rows < mask.shape[0]).all()
        assert mask[rows, cols].all()  # every centerline node lies on a drivable cell
        # and the raster is not simply all drivable: 20 m beside a lane end it is mostly empty
        far = pts + np.array([25.0, 25.0])
        fimg = np.floor((se2 @ np.c_[far, np.ones(len(far))].T)[:2]).astype(int)
        inside = (fimg[0] < mask.shape[1]) & (fimg[1] < mask.shape[0])
        assert mask[fimg[1][inside], fimg[0][inside]].mean() < 0.6


def test_av1_maps_are_shared_and_depend_on_the_seed_only(
    av1_out: tuple[Path, SynthReport], tmp_path: Path
) -> None:
    out, _ = av1_out
    map_dir = out / "map_files"
    stamps = {p.name: p.stat().st_mtime_ns for p in map_dir.iterdir()}
    generate("av1", out, 2, seed=7, split="val", progress=False)  # same seed: maps untouched
    assert {p.name: p.stat().st_mtime_ns for p in map_dir.iterdir()} == stamps
    other = tmp_path / "other"
    generate("av1", other, 1, seed=7, split="val", progress=False)
    for name in stamps:
        assert (other / "map_files" / name).read_bytes() == (map_dir / name).read_bytes()
    with pytest.raises(FileExistsError, match="different content"):
        generate("av1", out, 1, seed=8, split="val", progress=False)


def test_av1_loads_with_the_av1_adapter(av1_out: tuple[Path, SynthReport]) -> None:
    av1 = pytest.importorskip("trajbench.datasets.argoverse1")
    out, _ = av1_out
    adapter = av1.Av1Adapter(map_dir=out / "map_files")
    for split, steps in (("train", 50), ("test", 20)):
        files = adapter.scenario_files(out, split)
        assert len(files) == (10 if split == "train" else 3)
        for path in files[:4]:
            scene = adapter.load(path, split)
            assert scene.num_steps == steps and scene.meta.city in CITIES
            assert scene.tracks.roles[scene.focal_index] == "AGENT"
            assert scene.tracks.valid[scene.focal_index].all()
            assert len(scene.map.lanes) > 5 and scene.map.raster is not None
            assert scene.map.raster.is_drivable(scene.tracks.positions[scene.focal_index]).all()


def _arc_midpoint(xy: np.ndarray) -> np.ndarray:
    """The point halfway along a polyline ``[P, 2]`` (by arc length)."""
    cum = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
    return np.array([np.interp(cum[-1] / 2, cum, xy[:, 0]), np.interp(cum[-1] / 2, cum, xy[:, 1])])


def test_av1_vector_map_follows_the_official_loader_conventions(
    av1_out: tuple[Path, SynthReport],
) -> None:
    """What argoverse-api's ``load_lane_segments_from_xml`` (and the reference preprocessing on
    top of it) relies on: root children are only ``node`` / ``way``, read in document order, so
    every node comes before the ways that use it; nodes are 2-D (``id``, ``x``, ``y``; a
    ``height`` would make every centerline ``[P, 3]``); a way's children are ``tag`` (``k`` then
    ``v``) or ``nd`` (``ref``); successors start where the lane ends; left / right neighbours lie
    on their side of the lane."""
    map_dir = av1_out[0] / "map_files"
    for city, cid in CITIES.items():
        root = ET.parse(map_dir / f"pruned_argoverse_{city}_{cid}_vector_map.xml").getroot()
        seen: dict[int, tuple[float, float]] = {}
        for child in root:
            assert child.tag in ("node", "way"), child.tag
            if child.tag == "node":
                assert list(child.attrib) == ["id", "x", "y"], child.attrib  # no height
                seen[int(child.get("id"))] = (float(child.get("x")), float(child.get("y")))
                continue
            for element in child:
                keys = [k for k, _ in element.items()]
                assert keys == (["k", "v"] if element.tag == "tag" else ["ref"]), element.items()
                if element.tag == "nd":
                    assert int(element.get("ref")) in seen  # defined before this way
        _, lanes = _read_map(map_dir, city)
        sides = {"l_neighbor_id": 1.0, "r_neighbor_id": -1.0}
        checked = {"succ": 0, "l_neighbor_id": 0, "r_neighbor_id": 0}
        for lane in lanes.values():
            assert lane["xy"].shape[1] == 2
            for s in lane["succ"]:
                np.testing.assert_allclose(lanes[s]["xy"][0], lane["xy"][-1], rtol=0, atol=1e-6)
                checked["succ"] += 1
            direction = lane["xy"][-1] - lane["xy"][0]
            direction /= np.hypot(*direction)
            for key, sign in sides.items():
                if lane[key] == "None":
                    continue
                offset = _arc_midpoint(lanes[int(lane[key])]["xy"]) - _arc_midpoint(lane["xy"])
                cross = direction[0] * offset[1] - direction[1] * offset[0]  # > 0: to the left
                assert sign * cross > 1.0, (city, key, cross)
                checked[key] += 1
        assert min(checked.values()) > 100, checked
