"""The ``av1`` adapter on the 125 real Argoverse 1.1 CSVs and on broken copies of them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trajbench.datasets import av1_map
from trajbench.datasets.argoverse1 import Av1Adapter, Av1Config
from trajbench.datasets.av1_map import MapError
from trajbench.registry import DATASETS
from trajbench.scene import ObjectType, SceneError, TrackCategory

SPLITS = {"sample": 120, "forecasting_sample": 5}


@pytest.fixture(autouse=True)
def _fresh_cache():
    av1_map.clear_cache()
    yield
    av1_map.clear_cache()


@pytest.fixture(scope="module")
def real_files(av1_root: Path) -> list[Path]:
    adapter = Av1Adapter()
    files = [f for split in SPLITS for f in adapter.scenario_files(av1_root, split)]
    assert len(files) == sum(SPLITS.values())
    return files


@pytest.fixture
def sample_csv(av1_root: Path) -> Path:
    return av1_root / "sample" / "data" / "1.csv"


def test_scenario_files_sorted_by_sequence_id(av1_root: Path) -> None:
    adapter = Av1Adapter()
    for split, count in SPLITS.items():
        files = adapter.scenario_files(av1_root, split)
        assert len(files) == count
        ids = [int(f.stem) for f in files]
        assert ids == sorted(ids)
        assert all(f.parent == av1_root / split / "data" for f in files)
    assert [int(f.stem) for f in adapter.scenario_files(av1_root, "forecasting_sample")] == [
        2645,
        3700,
        3828,
        3861,
        4791,
    ]


def test_scenario_files_fallback_and_order(tmp_path: Path) -> None:
    for name in ("10.csv", "9.csv", "b.csv", "100.csv", "a.csv", "notes.txt"):
        (tmp_path / "val" / name).parent.mkdir(exist_ok=True)
        (tmp_path / "val" / name).write_text("")
    files = Av1Adapter().scenario_files(tmp_path, "val")
    assert [f.name for f in files] == ["9.csv", "10.csv", "100.csv", "a.csv", "b.csv"]
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "test" / "data")):
        Av1Adapter().scenario_files(tmp_path, "test")


def _independent(path: Path) -> dict:
    """The facts of one CSV, read with plain pandas (no adapter code)."""
    df = pd.read_csv(path, dtype={"TRACK_ID": str})
    grid = np.sort(df["TIMESTAMP"].unique())
    first_seen = df.assign(step=np.searchsorted(grid, df["TIMESTAMP"]))
    first_seen = first_seen.sort_values("step", kind="stable").drop_duplicates("TRACK_ID")
    others = first_seen.loc[first_seen["OBJECT_TYPE"] == "OTHERS", "TRACK_ID"].tolist()
    agent = df.loc[df["OBJECT_TYPE"] == "AGENT", "TRACK_ID"].unique()
    av = df.loc[df["OBJECT_TYPE"] == "AV", "TRACK_ID"].unique()
    assert len(agent) == 1 and len(av) == 1
    return {"df": df, "grid": grid, "order": [agent[0], av[0], *others]}


def test_every_real_csv_matches_an_independent_reading(real_files: list[Path]) -> None:
    adapter = Av1Adapter()
    tracks_with_gaps = 0
    for path in real_files:
        scene = adapter.load(path, "val")
        ref = _independent(path)
        df, grid = ref["df"], ref["grid"]
        tr, meta = scene.tracks, scene.meta
        assert meta.dataset == "av1" and meta.split == "val" and meta.scenario_id == path.stem
        assert meta.city == df["CITY_NAME"].iloc[0] and meta.city in ("PIT", "MIA")
        assert meta.source == str(path) and not meta.map_available and not scene.map.lanes
        assert (meta.observed_steps, meta.future_steps) == (20, 30)
        assert scene.num_steps == len(grid) == 50
        np.testing.assert_array_equal(scene.timestamps, grid)
        assert len(tr) == df["TRACK_ID"].nunique()
        assert list(tr.ids) == ref["order"], path
        assert scene.focal_index == 0 and scene.focal_id == ref["order"][0]
        assert tr.roles[:2] == ("AGENT", "AV") and set(tr.roles[2:]) <= {"OTHERS"}
        assert tr.categories.tolist() == [TrackCategory.FOCAL] + [TrackCategory.UNSCORED] * (
            len(tr) - 1
        )
        assert tr.object_types[:2] == (ObjectType.VEHICLE, ObjectType.VEHICLE)
        assert set(tr.object_types[2:]) <= {ObjectType.UNKNOWN}
        assert tr.headings is None and tr.velocities is None
        assert tr.positions.dtype == np.float64 and tr.positions.shape == (len(tr), 50, 2)
        # AGENT at every step, straight from the file
        agent_rows = df[df["OBJECT_TYPE"] == "AGENT"].sort_values("TIMESTAMP")
        np.testing.assert_array_equal(tr.positions[0], agent_rows[["X", "Y"]].to_numpy())
        assert tr.valid[:2].all()
        # every track, built row group by row group: valid where it has a row, zeros elsewhere
        row_of = {track_id: i for i, track_id in enumerate(tr.ids)}
        expect_valid = np.zeros((len(tr), 50), dtype=bool)
        expect_pos = np.zeros((len(tr), 50, 2))
        ts, xy = df["TIMESTAMP"].to_numpy(), df[["X", "Y"]].to_numpy()
        for track_id, rows in df.groupby("TRACK_ID", sort=False).indices.items():
            steps = np.searchsorted(grid, ts[rows])
            expect_valid[row_of[track_id], steps] = True
            expect_pos[row_of[track_id], steps] = xy[rows]
            if steps.max() - steps.min() + 1 != len(steps):
                tracks_with_gaps += 1
                assert not tr.valid[row_of[track_id], steps.min() : steps.max() + 1].all()
        np.testing.assert_array_equal(tr.valid, expect_valid, err_msg=str(path))
        np.testing.assert_array_equal(tr.positions, expect_pos, err_msg=str(path))
    assert tracks_with_gaps == 77  # counted once by hand over the 125 files


def test_track_with_a_gap(av1_root: Path) -> None:
    path = av1_root / "sample" / "data" / "99.csv"
    scene = Av1Adapter().load(path, "train")
    i = scene.tracks.ids.index("00000000-0000-0000-0000-000000120606")
    valid = scene.tracks.valid[i]
    assert valid.sum() == 8
    steps = np.flatnonzero(valid)
    assert steps.max() - steps.min() + 1 > 8
    assert scene.meta.split == "train"


def test_test_split_has_no_future(tmp_path: Path, sample_csv: Path) -> None:
    df = pd.read_csv(sample_csv, dtype={"TRACK_ID": str})
    grid = np.sort(df["TIMESTAMP"].unique())
    path = tmp_path / "7.csv"
    df[df["TIMESTAMP"] <= grid[19]].to_csv(path, index=False)
    scene = Av1Adapter().load(path, "test")
    assert scene.num_steps == 20
    assert (scene.meta.observed_steps, scene.meta.future_steps) == (20, 0)
    assert scene.meta.split == "test" and scene.meta.scenario_id == "7"


def test_registry_builds_the_adapter(tmp_path: Path) -> None:
    entry = DATASETS.get("av1")
    assert entry.config is Av1Config
    assert entry.description.startswith("Argoverse 1.1")
    adapter = entry.build()
    assert isinstance(adapter, Av1Adapter) and adapter.map_dir is None
    assert (adapter.observed_steps, adapter.future_steps) == (20, 30)
    other = entry.build(map_dir=str(tmp_path), map_radius=50)
    assert other.map_dir == tmp_path and other.map_radius == 50.0
    assert other.fingerprint() != adapter.fingerprint()
    with pytest.raises(ValueError, match="map_radius"):
        Av1Adapter(map_radius=-1)
    assert adapter.reference_float32 is False
    f32 = entry.build(reference_float32=True)
    assert f32.reference_float32 is True and f32.fingerprint() == adapter.fingerprint() + ":f32"
    with pytest.raises(ValueError, match="reference_float32 must be true or false, got 'yes'"):
        Av1Adapter(reference_float32="yes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="reference_float32"):
        entry.build(reference_float32="yes")


def test_reference_float32_rounds_positions_only(real_files: list[Path]) -> None:
    """``reference_float32=true``: positions become float32 values (the reference's cast), moved
    by at most half a float32 step; nothing else changes."""
    plain, cast = Av1Adapter(), Av1Adapter(reference_float32=True)
    moved = 0
    for path in real_files:
        a, b = plain.load(path, "val"), cast.load(path, "val")
        pa, pb = a.tracks.positions, b.tracks.positions
        assert pb.dtype == np.float64
        np.testing.assert_array_equal(pb, pa.astype(np.float32).astype(np.float64))
        half_step = np.spacing(np.abs(pa).astype(np.float32)).astype(np.float64) / 2
        assert np.all(np.abs(pb - pa) <= half_step)
        moved += int((pb != pa)[a.tracks.valid].any())
        assert a.tracks.ids == b.tracks.ids and a.meta == b.meta
        np.testing.assert_array_equal(a.tracks.valid, b.tracks.valid)
        np.testing.assert_array_equal(a.timestamps, b.timestamps)
    assert moved == len(real_files)  # the released CSVs carry more than float32 precision


# --- with a map ------------------------------------------------------------------------------


def test_lanes_around_the_agent(tmp_path: Path, sample_csv: Path, av1_map_writer) -> None:
    df = pd.read_csv(sample_csv)
    city = df["CITY_NAME"].iloc[0]
    agent = df[df["OBJECT_TYPE"] == "AGENT"].sort_values("TIMESTAMP")
    ox, oy = agent[["X", "Y"]].to_numpy()[19]
    lanes = [  # with the writer's 2.5 m bbox margin and radius 20
        {"id": 7, "centerline": [(ox - 5, oy), (ox + 5, oy)], "succ": [8]},
        {"id": 8, "centerline": [(ox + 22.4, oy), (ox + 40, oy)], "pred": [7]},  # just inside
        {"id": 9, "centerline": [(ox - 40, oy + 22.6), (ox, oy + 40)]},  # just outside
        {"id": 3, "centerline": [(ox - 10, oy - 10), (ox - 10, oy + 10)], "turn": "LEFT"},
    ]
    mask, se2 = np.ones((4, 4), np.uint8), np.array([[1, 0, ox - 2], [0, 1, oy - 2], [0, 0, 1.0]])
    city_id = {"PIT": 10314, "MIA": 10316}[city]
    av1_map_writer(tmp_path, lanes, city=city, city_id=city_id, raster=(mask, se2))
    scene = Av1Adapter(map_dir=tmp_path, map_radius=20.0).load(sample_csv, "val")
    assert scene.meta.map_available
    assert scene.map.lane_ids == [3, 8, 7]  # the bbox table's row order (written reversed)
    assert scene.map.lanes[2].successors == (8,)
    assert scene.map.raster is not None
    assert scene.map.raster.is_drivable(np.array([[ox, oy], [ox + 3, oy]])).tolist() == [
        True,
        False,
    ]
    # a 1 m square only meets lane 7's bbox (x in ox -7.5..+7.5, y in oy -2.5..+2.5)
    small = Av1Adapter(map_dir=tmp_path, map_radius=1.0).load(sample_csv, "val")
    assert small.map.lane_ids == [7]
    other, other_id = {"PIT": ("MIA", 10316), "MIA": ("PIT", 10314)}[city]
    expected = tmp_path / f"pruned_argoverse_{other}_{other_id}_vector_map.xml"
    other_csv = tmp_path / "other.csv"
    df.assign(CITY_NAME=other).to_csv(other_csv, index=False)
    with pytest.raises(MapError, match=str(expected)):
        Av1Adapter(map_dir=tmp_path).load(other_csv, "val")


def test_map_dir_without_nearby_lanes(tmp_path: Path, sample_csv: Path, av1_map_writer) -> None:
    city = pd.read_csv(sample_csv)["CITY_NAME"].iloc[0]
    lanes = [{"id": 1, "centerline": [(-1e5, -1e5), (-1e5 + 10, -1e5)]}]
    av1_map_writer(tmp_path, lanes, city=city, city_id={"PIT": 10314, "MIA": 10316}[city])
    scene = Av1Adapter(map_dir=tmp_path).load(sample_csv, "val")
    assert not scene.meta.map_available and scene.map.lanes == ()


# --- bad input ---------------------------------------------------------------------------------


def _mutations(df: pd.DataFrame) -> dict[str, tuple[object, str]]:
    """name -> (new frame or raw text, expected reason)."""
    grid = np.sort(df["TIMESTAMP"].unique())
    agent = df["OBJECT_TYPE"] == "AGENT"
    other_id = df.loc[df["OBJECT_TYPE"] == "OTHERS", "TRACK_ID"].iloc[0]
    nan_xy = df.copy()
    nan_xy.loc[nan_xy.index[5], "X"] = np.nan
    inf_xy = df.copy()
    inf_xy.loc[inf_xy.index[3], "Y"] = np.inf
    bad_num = df.astype({"X": object})
    bad_num.loc[bad_num.index[4], "X"] = "12.3.4"
    mixed = df.copy()
    mixed.loc[df.index[df["TRACK_ID"] == other_id][-1], "OBJECT_TYPE"] = "AV"
    return {
        "missing_column": (df.drop(columns=["Y"]), "missing column(s) Y"),
        "empty": ("", "empty file"),
        "header_only": (df.iloc[:0], "no data rows"),
        "nan_position": (nan_xy, "column X: NaN, inf or empty coordinate at line 7"),
        "inf_position": (inf_xy, "column Y: NaN, inf or empty coordinate at line 5"),
        "unparsable": (bad_num, "column X: unparsable number '12.3.4' at line 6"),
        "no_agent": (
            df.assign(OBJECT_TYPE=df["OBJECT_TYPE"].replace("AGENT", "OTHERS")),
            "no AGENT track",
        ),
        "two_agents": (
            df.assign(OBJECT_TYPE=np.where(df["TRACK_ID"] == other_id, "AGENT", df["OBJECT_TYPE"])),
            "2 AGENT tracks",
        ),
        "unknown_type": (
            df.assign(OBJECT_TYPE=df["OBJECT_TYPE"].replace("OTHERS", "CAR")),
            "unknown OBJECT_TYPE ['CAR']",
        ),
        "37_timestamps": (df[df["TIMESTAMP"] <= grid[36]], "37 distinct timestamps"),
        "duplicate_row": (pd.concat([df, df.iloc[[10]]]), "duplicate rows for track"),
        "agent_gap": (
            df[~(agent & (df["TIMESTAMP"] == grid[30]))],
            "AGENT track '00000000-0000-0000-0000-000000070324' is missing 1 of 50 "
            "timestamps (first missing step 30)",
        ),
        "av_gap": (
            df[~((df["OBJECT_TYPE"] == "AV") & (df["TIMESTAMP"] == grid[0]))],
            "AV track '00000000-0000-0000-0000-000000000000' is missing 1",
        ),
        "no_av": (df[df["OBJECT_TYPE"] != "AV"], "no AV track"),
        "two_cities": (df.assign(CITY_NAME=np.where(agent, "MIA", "PIT")), "2 cities"),
        "city_path": (
            df.assign(CITY_NAME="../../x"),
            "CITY_NAME '../../x' is not a city code (PIT, MIA or three capital letters A-Z)",
        ),
        "city_lowercase": (df.assign(CITY_NAME="pit"), "CITY_NAME 'pit' is not a city code"),
        "city_empty": (df.assign(CITY_NAME=""), "column CITY_NAME: empty value at line 2"),
        "mixed_types": (mixed, f"track {other_id!r} has several OBJECT_TYPEs"),
        "empty_track_id": (
            df.assign(TRACK_ID=np.where(agent, "", df["TRACK_ID"])),
            "column TRACK_ID: empty value",
        ),
        "ragged": (
            "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1,a,AGENT,1,2,PIT,9,9\n",
            "malformed CSV",
        ),
    }


CASES = [
    "missing_column",
    "empty",
    "header_only",
    "nan_position",
    "inf_position",
    "unparsable",
    "no_agent",
    "two_agents",
    "unknown_type",
    "37_timestamps",
    "duplicate_row",
    "agent_gap",
    "av_gap",
    "no_av",
    "two_cities",
    "city_path",
    "city_lowercase",
    "city_empty",
    "mixed_types",
    "empty_track_id",
    "ragged",
]


@pytest.mark.parametrize("case", CASES)
def test_bad_csv_raises_scene_error(tmp_path: Path, sample_csv: Path, case: str) -> None:
    df = pd.read_csv(sample_csv, dtype={"TRACK_ID": str})
    content, reason = _mutations(df)[case]
    path = tmp_path / f"{case}.csv"
    if isinstance(content, str):
        path.write_text(content)
    else:
        content.to_csv(path, index=False)
    with pytest.raises(SceneError) as info:
        Av1Adapter().load(path, "val")
    assert info.value.source == str(path)
    assert str(path) in str(info.value) and reason in str(info.value), str(info.value)


def test_missing_file_raises_scene_error(tmp_path: Path) -> None:
    path = tmp_path / "nope.csv"
    with pytest.raises(SceneError, match="cannot read"):
        Av1Adapter().load(path, "val")
