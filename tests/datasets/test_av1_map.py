"""AV1 map parsing on small map files written by the test in the official format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from trajbench.datasets import av1_map
from trajbench.datasets.av1_map import MapError, load_city_map, map_files, parse_vector_map
from trajbench.scene import LaneType, TurnDirection

# A query centred on (1000, 2000) with radius 30 covers the square [970, 1030] x [1970, 2030].
ORIGIN, RADIUS = (1000.0, 2000.0), 30.0
LANES = [
    {
        "id": 101,
        "centerline": [(1000.0, 2000.0), (1010.0, 2000.0), (1020.0, 2001.0)],
        "right": 102,
        "pred": [99],
        "succ": [103, 104],
    },
    {
        "id": 102,
        "centerline": [(1000.0, 1996.0), (1020.0, 1996.0)],
        "turn": "LEFT",
        "control": True,
        "intersection": True,
        "left": 101,
    },
    {
        "id": 103,
        "centerline": [(1020.0, 2001.0), (1030.0, 2010.0), (1035.0, 2020.0)],
        "turn": "RIGHT",
        "pred": [101],
    },
    {"id": 104, "centerline": [(1020.0, 2001.0), (1040.0, 2001.0)], "pred": [101, 102]},
    {"id": 99, "centerline": [(980.0, 2000.0), (1000.0, 2000.0)], "succ": [101]},
    # with the table's 2.5 m margin: bbox xmin 1029.9 (inside) / 1030.1 (outside) / 1030 (edge)
    {"id": 200, "centerline": [(1032.4, 2000.0), (1050.0, 2000.0)]},
    {"id": 201, "centerline": [(1032.6, 2005.0), (1050.0, 2005.0)]},
    {"id": 202, "centerline": [(1032.5, 2010.0), (1050.0, 2010.0)]},
    # the same in y: bbox ymin 2029.99 (inside) / 2030.01 (outside)
    {"id": 300, "centerline": [(990.0, 2032.49), (990.0, 2060.0)]},
    {"id": 301, "centerline": [(995.0, 2032.51), (995.0, 2060.0)]},
    # a long lane whose bbox contains the whole square, and one far away
    {"id": 400, "centerline": [(900.0, 1900.0), (1100.0, 2100.0)]},
    {"id": 500, "centerline": [(5000.0, 5000.0), (5010.0, 5000.0)]},
]
IN_TABLE_QUERY = [99, 101, 102, 103, 104, 200, 202, 300, 400]
#: the writer's table rows are the lanes in reverse order: lanes come back in that (row) order
TABLE_ORDER = [lane["id"] for lane in reversed(LANES)]
MASK = (np.arange(30 * 40).reshape(30, 40) % 7 < 3).astype(np.uint8)  # [H=30, W=40]
SE2 = np.array([[1.0, 0.0, 985.0], [0.0, 1.0, 1980.0], [0.0, 0.0, 1.0]])


@pytest.fixture(autouse=True)
def _fresh_cache():
    av1_map.clear_cache()
    yield
    av1_map.clear_cache()


@pytest.fixture
def city_dir(tmp_path: Path, av1_map_writer) -> Path:
    av1_map_writer(tmp_path / "map_files", LANES, raster=(MASK, SE2))
    return tmp_path / "map_files"


def test_parsed_fields_equal_what_was_written(city_dir: Path) -> None:
    city = load_city_map(city_dir, "PIT")
    by_id = {lane["id"]: lane for lane in LANES}
    assert city.city == "PIT"
    assert city.lane_ids.tolist() == TABLE_ORDER
    assert [lane.id for lane in city.lanes] == TABLE_ORDER
    for lane in city.lanes:
        spec = by_id[lane.id]
        np.testing.assert_array_equal(lane.centerline, np.asarray(spec["centerline"]))
        assert lane.centerline.dtype == np.float64 and lane.centerline.shape[1] == 2
        assert lane.lane_type is LaneType.VEHICLE
        assert lane.turn_direction is TurnDirection(spec.get("turn", "NONE"))
        assert lane.has_traffic_control is spec.get("control", False)
        assert lane.is_intersection is spec.get("intersection", False)
        assert lane.left_neighbor == spec.get("left")
        assert lane.right_neighbor == spec.get("right")
        assert lane.predecessors == tuple(spec.get("pred", ()))
        assert lane.successors == tuple(spec.get("succ", ()))
        assert lane.left_boundary is None and lane.right_boundary is None
        assert lane.left_mark is None and lane.right_mark is None
    # the table rows were written in reverse order; lanes and bboxes come back in row order
    assert city.bbox_source == "table"
    lane_101 = city.bboxes[city.lane_ids.tolist().index(101)]
    np.testing.assert_allclose(lane_101, [997.5, 1997.5, 1022.5, 2003.5])
    np.testing.assert_allclose(city.bboxes[-1], lane_101)


def test_centerlines_are_read_only(city_dir: Path) -> None:
    lane = load_city_map(city_dir, "PIT").lanes[0]
    with pytest.raises(ValueError):
        lane.centerline[0, 0] = 1.0


def test_bbox_query_returns_exactly_the_overlapping_lanes(city_dir: Path) -> None:
    city = load_city_map(city_dir, "PIT")
    lanes = city.lanes_in_xy_bbox(*ORIGIN, RADIUS)
    # in table-row order (argoverse-api's get_lane_ids_in_xy_bbox), not sorted by id
    assert [lane.id for lane in lanes] == [i for i in TABLE_ORDER if i in IN_TABLE_QUERY]
    assert [lane.id for lane in lanes] == [400, 300, 202, 200, 99, 104, 103, 102, 101]
    # independent brute force over the written geometry (table margin 2.5 m)
    expected = []
    for lane in sorted(LANES, key=lambda spec: spec["id"]):
        pts = np.asarray(lane["centerline"])
        lo, hi = pts.min(axis=0) - 2.5, pts.max(axis=0) + 2.5
        q_lo, q_hi = np.subtract(ORIGIN, RADIUS), np.add(ORIGIN, RADIUS)
        if np.all(lo <= q_hi) and np.all(hi >= q_lo):
            expected.append(lane["id"])
    assert expected == IN_TABLE_QUERY
    assert city.lanes_in_xy_bbox(0.0, 0.0, 10.0) == ()
    assert [lane.id for lane in city.lanes_in_xy_bbox(5005.0, 5000.0, 1.0)] == [500]


def test_raster_round_trip_and_is_drivable(city_dir: Path) -> None:
    raster = load_city_map(city_dir, "PIT").raster
    assert raster is not None
    np.testing.assert_array_equal(raster.mask, MASK)
    np.testing.assert_allclose(raster.city_to_image, np.linalg.inv(SE2))
    rows, cols = np.meshgrid(np.arange(30), np.arange(40), indexing="ij")
    centres = np.stack([cols.ravel() + 0.5 + 985.0, rows.ravel() + 0.5 + 1980.0], axis=1)
    np.testing.assert_array_equal(raster.is_drivable(centres), MASK.ravel() > 0)
    # cell (row 0, col 0) is drivable, (row 0, col 3) is not; outside the raster is not drivable
    assert raster.is_drivable(np.array([[985.2, 1980.7], [988.5, 1980.5]])).tolist() == [
        True,
        False,
    ]
    assert not raster.is_drivable(np.array([[985.0 + 41.0, 1990.0], [990.0, 1980.0 + 30.5]])).any()


def test_raster_with_rotation(tmp_path: Path, av1_map_writer) -> None:
    rot = np.array([[0.0, -1.0, 500.0], [1.0, 0.0, -200.0], [0.0, 0.0, 1.0]])
    av1_map_writer(tmp_path, LANES[:2], raster=(MASK, rot))
    raster = load_city_map(tmp_path, "PIT").raster
    rows, cols = np.meshgrid(np.arange(30), np.arange(40), indexing="ij")
    img = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5, np.ones(rows.size)], axis=1)
    city_pts = (img @ rot.T)[:, :2]
    np.testing.assert_array_equal(raster.is_drivable(city_pts), MASK.ravel() > 0)


def test_fallback_bboxes_without_table(tmp_path: Path, av1_map_writer) -> None:
    av1_map_writer(tmp_path, LANES, raster=None, bbox_margin=None)
    city = load_city_map(tmp_path, "PIT")
    assert city.bbox_source == "centerline"
    assert city.raster is None
    for lane, bbox in zip(city.lanes, city.bboxes, strict=True):
        pts = np.asarray(lane.centerline)
        np.testing.assert_allclose(bbox, [*(pts.min(0) - 1.9), *(pts.max(0) + 1.9)])
    # 1.9 m instead of 2.5 m: lanes 200 (xmin 1030.5) and 300 (ymin 2030.59) drop out
    ids = [lane.id for lane in city.lanes_in_xy_bbox(*ORIGIN, RADIUS)]
    assert ids == [99, 101, 102, 103, 104, 400]


def test_lanes_follow_a_shuffled_table_not_the_ids(tmp_path: Path, av1_map_writer) -> None:
    """A table whose rows are neither id-sorted nor in XML order, with its json keys written out
    of order: lanes, bboxes and query results follow the rows (json key = row index)."""
    paths = av1_map_writer(tmp_path, LANES)
    by_id = {lane["id"]: np.asarray(lane["centerline"]) for lane in LANES}
    rows = [202, 99, 500, 104, 400, 101, 301, 103, 200, 300, 102, 201]
    table = np.asarray([[*(by_id[i].min(0) - 2.5), *(by_id[i].max(0) + 2.5)] for i in rows])
    np.save(paths["table"], table)
    keys = [5, 0, 11, 3, 7, 1, 9, 2, 10, 4, 8, 6]  # json key order differs from the row order
    paths["json"].write_text("{" + ", ".join(f'"{k}": {rows[k]}' for k in keys) + "}")
    city = load_city_map(tmp_path, "PIT")
    assert city.lane_ids.tolist() == rows and [lane.id for lane in city.lanes] == rows
    np.testing.assert_array_equal(city.bboxes, table)
    for lane in city.lanes:
        np.testing.assert_array_equal(lane.centerline, by_id[lane.id])
    got = [lane.id for lane in city.lanes_in_xy_bbox(*ORIGIN, RADIUS)]
    assert got == [202, 99, 104, 400, 101, 103, 200, 300, 102]
    assert sorted(got) == IN_TABLE_QUERY
    # without a table: ascending lane id
    paths["table"].unlink()
    paths["json"].unlink()
    av1_map.clear_cache()
    assert load_city_map(tmp_path, "PIT").lane_ids.tolist() == sorted(by_id)


def test_city_names_are_codes_before_they_become_paths(tmp_path: Path, av1_map_writer) -> None:
    av1_map_writer(tmp_path / "maps", LANES[:2])
    (tmp_path / "pruned_argoverse_PIT_10314_vector_map.xml").write_text("<ArgoverseVectorMap/>")
    for bad in ("../../x", "PIT/../..", "pit", "", "PI*", "P[I]T", "PITT", "PIT\n"):
        with pytest.raises(MapError) as info:
            load_city_map(tmp_path / "maps", bad)
        assert str(info.value) == (
            f"{tmp_path / 'maps'}: city {bad!r} is not a city code "
            "(PIT, MIA or three capital letters A-Z)"
        )
        with pytest.raises(MapError):
            map_files(tmp_path / "maps", bad)
    assert load_city_map(tmp_path / "maps", "PIT").lane_ids.tolist() == [102, 101]


def test_cache_returns_the_same_object(city_dir: Path) -> None:
    first = load_city_map(city_dir, "PIT")
    assert load_city_map(str(city_dir) + "/", "PIT") is first
    av1_map.clear_cache()
    assert load_city_map(city_dir, "PIT") is not first


def test_other_city_found_by_pattern(tmp_path: Path, av1_map_writer) -> None:
    av1_map_writer(tmp_path, LANES[:3], city="MIA", city_id=10316)
    av1_map_writer(tmp_path, LANES[3:5], city="XYZ", city_id=42)
    assert load_city_map(tmp_path, "MIA").lane_ids.tolist() == [103, 102, 101]  # table rows
    assert map_files(tmp_path, "XYZ").vector_map.name == "pruned_argoverse_XYZ_42_vector_map.xml"
    assert load_city_map(tmp_path, "XYZ").lane_ids.tolist() == [99, 104]


# --- bad map files -------------------------------------------------------------------------


def _raises(path: Path, reason: str, func, *args) -> None:
    with pytest.raises(MapError) as info:
        func(*args)
    assert str(path) in str(info.value), info.value
    assert reason in str(info.value), info.value


def test_missing_city_names_the_expected_path(tmp_path: Path) -> None:
    expected = tmp_path / "pruned_argoverse_PIT_10314_vector_map.xml"
    _raises(expected, "not found", load_city_map, tmp_path, "PIT")
    _raises(tmp_path, "0 vector maps found for city 'ABC'", load_city_map, tmp_path, "ABC")


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        (
            '<ArgoverseVectorMap>\n  <node id="1" x="1.0" y="2.0"/>\n  <way lane_id="5">',
            "malformed XML",
        ),
        ("", "malformed XML"),
        ('<osm><node id="1" x="0" y="0"/></osm>', "root element is <osm>"),
        ('<ArgoverseVectorMap><node id="1" x="abc" y="0"/></ArgoverseVectorMap>', "bad value"),
        ('<ArgoverseVectorMap><node id="1" y="0"/></ArgoverseVectorMap>', "attribute 'x'"),
    ],
)
def test_malformed_xml(tmp_path: Path, text: str, reason: str) -> None:
    path = tmp_path / "map.xml"
    path.write_text(text)
    _raises(path, reason, parse_vector_map, path)


BOMB = """<?xml version="1.0"?>
<!DOCTYPE ArgoverseVectorMap [
  <!ENTITY a "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa">
  <!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">
  <!ENTITY c "&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;">
]>
<ArgoverseVectorMap><node id="1" x="0" y="0"/><way lane_id="&c;"/></ArgoverseVectorMap>
"""
EXTERNAL = """<?xml version="1.0"?>
<!DOCTYPE ArgoverseVectorMap [<!ENTITY secret SYSTEM "file:///etc/passwd">]>
<ArgoverseVectorMap><node id="1" x="0" y="0"/><way lane_id="&secret;"/></ArgoverseVectorMap>
"""


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        (BOMB, "refused: the XML declares entity 'a'; entity declarations are not allowed"),
        (EXTERNAL, "refused: the XML declares entity 'secret' (external: SYSTEM "),
    ],
)
def test_entities_are_refused(tmp_path: Path, av1_map_writer, text: str, reason: str) -> None:
    paths = av1_map_writer(tmp_path, LANES[:2])
    paths["xml"].write_text(text)
    _raises(paths["xml"], reason, load_city_map, tmp_path, "PIT")


def _edit_xml(paths: dict[str, Path], old: str, new: str) -> None:
    text = paths["xml"].read_text()
    assert old in text
    paths["xml"].write_text(text.replace(old, new, 1))


@pytest.mark.parametrize(
    ("old", "new", "reason"),
    [
        ('<nd ref="100"/>', '<nd ref="99999"/>', "lane 101 refers to unknown node 99999"),
        ('v="LEFT"', 'v="UTURN"', "turn_direction='UTURN'"),
        (
            '<tag k="has_traffic_control" v="False"/>',
            '<tag k="has_traffic_control" v="no"/>',
            "has_traffic_control='no'",
        ),
        ('<tag k="r_neighbor_id" v="102"/>', "", "lane 101 has no 'r_neighbor_id' tag"),
        ('<way lane_id="102">', '<way lane_id="101">', "duplicate lane id 101"),
        ('<nd ref="101"/>\n    <nd ref="102"/>', "", "lane 101 has 1 centerline nodes"),
    ],
)
def test_bad_lanes(tmp_path: Path, av1_map_writer, old: str, new: str, reason: str) -> None:
    paths = av1_map_writer(tmp_path, LANES[:4])
    _edit_xml(paths, old, new)
    _raises(paths["xml"], reason, load_city_map, tmp_path, "PIT")


def test_bad_bbox_files(tmp_path: Path, av1_map_writer) -> None:
    paths = av1_map_writer(tmp_path, LANES[:3])
    paths["json"].unlink()
    _raises(paths["json"], "not found", load_city_map, tmp_path, "PIT")
    paths["json"].write_text('{"0": 103, "1": 102, "2": 999}')
    _raises(paths["json"], "lane ids differ", load_city_map, tmp_path, "PIT")
    paths["json"].write_text("[1, 2")
    _raises(paths["json"], "json", load_city_map, tmp_path, "PIT")
    np.save(paths["table"], np.zeros((3, 3)))
    _raises(paths["table"], "[N, 4]", load_city_map, tmp_path, "PIT")
    paths["table"].write_bytes(b"not an npy file")
    _raises(paths["table"], "not a readable .npy", load_city_map, tmp_path, "PIT")


def test_bad_raster_files(tmp_path: Path, av1_map_writer) -> None:
    paths = av1_map_writer(tmp_path, LANES[:3], raster=(MASK, SE2))
    np.save(paths["se2"], SE2 * 2.0)
    _raises(paths["se2"], "not an SE(2) matrix", load_city_map, tmp_path, "PIT")
    np.save(paths["se2"], np.eye(2))
    _raises(paths["se2"], "[3, 3]", load_city_map, tmp_path, "PIT")
    paths["se2"].unlink()
    _raises(paths["se2"], "not found", load_city_map, tmp_path, "PIT")
    np.save(paths["se2"], SE2)
    np.save(paths["raster"], np.zeros((2, 3, 4), dtype=np.uint8))
    _raises(paths["raster"], "2-D integer raster", load_city_map, tmp_path, "PIT")
