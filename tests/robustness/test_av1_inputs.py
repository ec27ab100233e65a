"""Hostile or unusual AV1 inputs, one test per case: XML entity bombs and external entities in the
vector map, CITY_NAME values that would become paths, synthetic maps without node heights, and a
bbox table whose rows are not sorted by lane id. Each bad input is reported with its exact
message (naming the file), and the good scenarios around it still load."""

from __future__ import annotations

import json
import pathlib
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trajbench.datasets import av1_map
from trajbench.datasets.argoverse1 import Av1Adapter
from trajbench.datasets.av1_map import MapError
from trajbench.datasets.synthetic import generate
from trajbench.scene import SceneError

CITY_IDS = {"PIT": 10314, "MIA": 10316}
NOT_A_CODE = "is not a city code (PIT, MIA or three capital letters A-Z)"


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three synthetic AV1 val sequences and their city maps (``map_files/``)."""
    root = tmp_path_factory.mktemp("av1_inputs") / "data"
    generate("av1", root, 3, seed=5, split="val", progress=False)
    return root


@pytest.fixture(autouse=True)
def _fresh_cache():
    av1_map.clear_cache()
    yield
    av1_map.clear_cache()


def _city(synth: Path) -> str:
    return str(pd.read_csv(synth / "val" / "data" / "1.csv")["CITY_NAME"].iloc[0])


def _map_copy(synth: Path, dest: Path) -> Path:
    """A map folder like ``synth/map_files``: rasters linked, XML / table / json copied."""
    dest.mkdir(parents=True)
    for src in (synth / "map_files").iterdir():
        if src.suffix == ".npy" and "halluc_bbox_table" not in src.name:
            (dest / src.name).symlink_to(src)
        else:
            (dest / src.name).write_bytes(src.read_bytes())
    return dest


def _assert_good_scenes_load(synth: Path, map_dir: Path | None = None) -> None:
    """Every synthetic sequence loads, with lanes when a map folder is given."""
    av1_map.clear_cache()
    adapter = Av1Adapter(map_dir=map_dir if map_dir is not None else synth / "map_files")
    files = adapter.scenario_files(synth, "val")
    assert len(files) == 3
    for path in files:
        scene = adapter.load(path, "val")
        assert scene.meta.city in CITY_IDS and len(scene.map.lanes) > 5
        assert all(lane.centerline.shape[1] == 2 for lane in scene.map.lanes)


# --- the vector-map XML is parsed with defusedxml ------------------------------------------

BOMB = """<?xml version="1.0"?>
<!DOCTYPE ArgoverseVectorMap [
  <!ENTITY lol "lollollollollollollollollollollollollollollollollollollollollol">
  <!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
  <!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">
  <!ENTITY lol4 "&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;">
  <!ENTITY lol5 "&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;">
  <!ENTITY lol6 "&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;">
  <!ENTITY lol7 "&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;">
  <!ENTITY lol8 "&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;">
  <!ENTITY lol9 "&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;">
]>
<ArgoverseVectorMap>
  <node id="0" x="0.0" y="0.0"/>
  <way lane_id="1"><tag k="turn_direction" v="&lol9;"/></way>
</ArgoverseVectorMap>
"""


def _swap_xml(synth: Path, tmp_path: Path, text: str) -> tuple[Path, Path, bytes]:
    """``(map_dir, xml)``: a copy of the synthetic maps whose sequence-1 city XML is `text`."""
    city = _city(synth)
    map_dir = _map_copy(synth, tmp_path / "map_files")
    xml = map_dir / f"pruned_argoverse_{city}_{CITY_IDS[city]}_vector_map.xml"
    good = xml.read_bytes()
    xml.write_text(text)
    return map_dir, xml, good


def _refused(synth: Path, map_dir: Path, xml: Path, reason: str) -> None:
    """Loading sequence 1 with `map_dir` raises exactly ``MapError(xml, reason)``, which is a
    DatasetConfigError (preprocess stops on it instead of skipping every scene)."""
    from trajbench.adapter import DatasetConfigError

    with pytest.raises(MapError) as info:
        Av1Adapter(map_dir=map_dir).load(synth / "val" / "data" / "1.csv", "val")
    assert isinstance(info.value, DatasetConfigError)
    assert info.value.path == str(xml)
    assert str(info.value) == f"{xml}: {reason}"


def test_entity_bomb_map_is_refused(synth: Path, tmp_path: Path) -> None:
    map_dir, xml, good = _swap_xml(synth, tmp_path, BOMB)
    _refused(
        synth,
        map_dir,
        xml,
        "refused: the XML declares entity 'lol'; entity declarations are not allowed in a "
        "vector map (entity-expansion / external-entity protection)",
    )
    xml.write_bytes(good)
    _assert_good_scenes_load(synth, map_dir)


def test_external_entity_map_is_refused(synth: Path, tmp_path: Path) -> None:
    secret = tmp_path / "secret.txt"
    secret.write_text("42")
    text = f"""<?xml version="1.0"?>
<!DOCTYPE ArgoverseVectorMap [<!ENTITY leak SYSTEM "file://{secret}">]>
<ArgoverseVectorMap><node id="0" x="&leak;" y="0.0"/></ArgoverseVectorMap>
"""
    map_dir, xml, good = _swap_xml(synth, tmp_path, text)
    _refused(
        synth,
        map_dir,
        xml,
        f"refused: the XML declares entity 'leak' (external: SYSTEM 'file://{secret}'); entity "
        "declarations are not allowed in a vector map (entity-expansion / external-entity "
        "protection)",
    )
    xml.write_bytes(good)
    _assert_good_scenes_load(synth, map_dir)


def test_external_parameter_entity_map_is_refused(synth: Path, tmp_path: Path) -> None:
    dtd = tmp_path / "evil.dtd"
    dtd.write_text('<!ENTITY x "1.0">')
    text = f"""<?xml version="1.0"?>
<!DOCTYPE ArgoverseVectorMap [<!ENTITY % ext SYSTEM "file://{dtd}"> %ext;]>
<ArgoverseVectorMap><node id="0" x="&x;" y="0.0"/></ArgoverseVectorMap>
"""
    map_dir, xml, good = _swap_xml(synth, tmp_path, text)
    _refused(
        synth,
        map_dir,
        xml,
        f"refused: the XML declares entity 'ext' (external: SYSTEM 'file://{dtd}'); entity "
        "declarations are not allowed in a vector map (entity-expansion / external-entity "
        "protection)",
    )
    xml.write_bytes(good)
    _assert_good_scenes_load(synth, map_dir)


def test_external_dtd_is_never_read(synth: Path, tmp_path: Path) -> None:
    """An external DTD subset is not fetched: the entity it would define stays unexpanded (empty),
    so the node's x is empty and the map is refused as a bad value, not read with x = 1.0."""
    dtd = tmp_path / "external.dtd"
    dtd.write_text('<!ENTITY x "1.0">')
    text = f"""<?xml version="1.0"?>
<!DOCTYPE ArgoverseVectorMap SYSTEM "file://{dtd}">
<ArgoverseVectorMap><node id="0" x="&x;" y="0.0"/></ArgoverseVectorMap>
"""
    map_dir, xml, good = _swap_xml(synth, tmp_path, text)
    _refused(synth, map_dir, xml, "bad value: could not convert string to float: ''")
    xml.write_bytes(good)
    _assert_good_scenes_load(synth, map_dir)


# --- CITY_NAME is validated before it touches a path -----------------------------------------


@pytest.mark.parametrize(
    ("value", "reason"),
    [
        ("../../x", f"CITY_NAME '../../x' {NOT_A_CODE}"),
        ("PIT/../..", f"CITY_NAME 'PIT/../..' {NOT_A_CODE}"),
        ("pit", f"CITY_NAME 'pit' {NOT_A_CODE}"),
        ("", "column CITY_NAME: empty value at line 2"),
    ],
    ids=["traversal", "traversal_after_code", "lowercase", "empty"],
)
def test_bad_city_name_is_a_scene_error(
    synth: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, value: str, reason: str
) -> None:
    frame = pd.read_csv(synth / "val" / "data" / "1.csv", dtype={"TRACK_ID": str})
    bad = tmp_path / "data" / "1.csv"
    bad.parent.mkdir()
    frame.assign(CITY_NAME=value).to_csv(bad, index=False)
    # a decoy vector map that the traversal values would reach from map_dir
    decoy = tmp_path / "maps" / "pruned_argoverse_x_1_vector_map.xml"
    decoy.parent.mkdir()
    decoy.write_text("<ArgoverseVectorMap/>")
    globbed: list[str] = []
    real_glob = pathlib.Path.glob

    def spy(self: Path, pattern: str, *args, **kwargs):
        globbed.append(pattern)
        return real_glob(self, pattern, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "glob", spy)
    for map_dir in (None, synth / "map_files", tmp_path / "maps" / "sub"):
        with pytest.raises(SceneError) as info:
            Av1Adapter(map_dir=map_dir).load(bad, "val")
        assert info.value.source == str(bad)
        assert str(info.value) == f"{bad}: {reason}"
    # no map file was looked up with the bad value
    assert [p for p in globbed if "pruned_argoverse" in p] == []
    monkeypatch.undo()
    _assert_good_scenes_load(synth)


# --- synthetic maps are 2-D, like the released ones ------------------------------------------


def test_synthetic_maps_have_no_node_heights(synth: Path, tmp_path: Path) -> None:
    for city, cid in CITY_IDS.items():
        root = ET.parse(synth / "map_files" / f"pruned_argoverse_{city}_{cid}_vector_map.xml")
        nodes = list(root.getroot().iter("node"))
        assert len(nodes) > 1000
        assert [n for n in nodes if set(n.attrib) != {"id", "x", "y"}] == []
    _assert_good_scenes_load(synth)
    # a map that does carry heights (older synthetic data) still reads as 2-D centerlines
    city = _city(synth)
    map_dir = _map_copy(synth, tmp_path / "with_heights")
    xml = map_dir / f"pruned_argoverse_{city}_{CITY_IDS[city]}_vector_map.xml"
    xml.write_text(re.sub(r"(<node [^>]*?)\s*/>", r'\1 height="12.5"/>', xml.read_text()))
    assert xml.read_text().count('height="12.5"') > 1000
    with_heights = av1_map.load_city_map(map_dir, city)
    av1_map.clear_cache()
    plain = av1_map.load_city_map(synth / "map_files", city)
    assert with_heights.lane_ids.tolist() == plain.lane_ids.tolist()
    for a, b in zip(with_heights.lanes, plain.lanes, strict=True):
        np.testing.assert_array_equal(a.centerline, b.centerline)
    _assert_good_scenes_load(synth, map_dir)


# --- lanes come in the bbox table's row order ------------------------------------------------


def test_lanes_follow_a_table_not_sorted_by_id(synth: Path, tmp_path: Path) -> None:
    """The synthetic table is id-sorted; shuffle its rows (and the json) and the scene's lanes
    follow the new rows: exactly the rows whose bbox overlaps the AGENT's 80 m square, in row
    order, as argoverse-api's get_lane_ids_in_xy_bbox returns them."""
    city = _city(synth)
    stem = f"{city}_{CITY_IDS[city]}"
    map_dir = _map_copy(synth, tmp_path / "shuffled")
    table = np.load(map_dir / f"{stem}_halluc_bbox_table.npy")
    ids = json.loads((map_dir / f"{stem}_tableidx_to_laneid_map.json").read_text())
    row_ids = np.asarray([ids[str(r)] for r in range(len(table))])
    assert np.all(np.diff(row_ids) > 0)  # the generator writes an id-sorted table
    perm = np.random.default_rng(3).permutation(len(table))
    np.save(map_dir / f"{stem}_halluc_bbox_table.npy", table[perm])
    mapping = {str(r): int(row_ids[p]) for r, p in enumerate(perm)}
    (map_dir / f"{stem}_tableidx_to_laneid_map.json").write_text(json.dumps(mapping))

    csv = synth / "val" / "data" / "1.csv"
    sorted_scene = Av1Adapter(map_dir=synth / "map_files").load(csv, "val")
    av1_map.clear_cache()
    shuffled_scene = Av1Adapter(map_dir=map_dir).load(csv, "val")
    x, y = shuffled_scene.tracks.positions[0, 19]
    b = table[perm]
    hit = (b[:, 0] <= x + 80) & (b[:, 2] >= x - 80) & (b[:, 1] <= y + 80) & (b[:, 3] >= y - 80)
    expected = row_ids[perm][hit].tolist()
    assert shuffled_scene.map.lane_ids == expected
    assert expected != sorted(expected)
    assert sorted_scene.map.lane_ids == sorted(expected)  # same lanes; id order before
    by_id = {lane.id: lane for lane in sorted_scene.map.lanes}
    for lane in shuffled_scene.map.lanes:
        np.testing.assert_array_equal(lane.centerline, by_id[lane.id].centerline)
    _assert_good_scenes_load(synth, map_dir)
