"""Fixtures for dataset-adapter tests (``shared_data`` itself comes from tests/conftest.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="session")
def av1_root(shared_data: Path) -> Path:
    """``<shared>/av1``, holding the splits ``sample`` and ``forecasting_sample``."""
    root = shared_data / "av1"
    if not (root / "sample" / "data").is_dir():
        pytest.skip(f"AV1 sample CSVs not found under {root}")
    return root


# --- a tiny writer of AV1 map files (the official map_files/ layout) -------------------------


def _xml_lane(lane: dict, first_node: int, children_first: bool) -> tuple[str, list[str]]:
    """One ``way`` element and its ``node`` elements; `children_first` varies the child order."""
    nodes, refs = [], []
    for k, (x, y) in enumerate(lane["centerline"]):
        node_id = first_node + k
        height = f' height="{0.5 * k}"' if k % 2 else ""
        nodes.append(f'  <node id="{node_id}" x="{float(x)!r}" y="{float(y)!r}"{height}/>')
        refs.append(f'    <nd ref="{node_id}"/>')
    tags = [
        f'    <tag k="has_traffic_control" v="{lane.get("control", False)}"/>',
        f'    <tag k="turn_direction" v="{lane.get("turn", "NONE")}"/>',
        f'    <tag k="is_intersection" v="{lane.get("intersection", False)}"/>',
        f'    <tag k="l_neighbor_id" v="{lane.get("left")}"/>',
        f'    <tag k="r_neighbor_id" v="{lane.get("right")}"/>',
    ]
    links = [f'    <tag k="predecessor" v="{p}"/>' for p in lane.get("pred", ())]
    links += [f'    <tag k="successor" v="{s}"/>' for s in lane.get("succ", ())]
    body = links + refs + tags if children_first else tags + refs + links
    way = "\n".join([f'  <way lane_id="{lane["id"]}">', *body, "  </way>"])
    return way, nodes


def write_av1_map(
    map_dir: Path,
    lanes: list[dict],
    *,
    city: str = "PIT",
    city_id: int = 10314,
    raster: tuple[np.ndarray, np.ndarray] | None = None,
    bbox_margin: float | None = 2.5,
) -> dict[str, Path]:
    """Write `city`'s map files into `map_dir`; return their paths by kind.

    `lanes`: dicts with ``id``, ``centerline`` [(x, y), ...] and optional ``control``, ``turn``,
    ``intersection``, ``left``, ``right``, ``pred``, ``succ``. ``raster``: ``(mask, image_to_city)``
    or None (no raster files). ``bbox_margin``: the bbox table holds each centerline's bbox grown
    by this margin, rows in reverse lane order; None writes no bbox files.
    """
    map_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{city}_{city_id}"
    paths = {"xml": map_dir / f"pruned_argoverse_{stem}_vector_map.xml"}
    ways, nodes, next_node = [], [], 100
    for i, lane in enumerate(lanes):
        way, lane_nodes = _xml_lane(lane, next_node, children_first=bool(i % 2))
        ways.append(way)
        nodes += lane_nodes
        next_node += len(lane_nodes) + 7
    # nodes first for even lane counts, interleaved after the ways otherwise (order may vary)
    body = nodes + ways if len(lanes) % 2 == 0 else ways + nodes
    text = '<?xml version="1.0" encoding="UTF-8"?>\n<ArgoverseVectorMap>\n'
    paths["xml"].write_text(text + "\n".join(body) + "\n</ArgoverseVectorMap>\n")
    if raster is not None:
        paths["raster"] = map_dir / f"{stem}_driveable_area_mat_2019_05_28.npy"
        paths["se2"] = map_dir / f"{stem}_npyimage_to_city_se2_2019_05_28.npy"
        np.save(paths["raster"], raster[0])
        # the test gives image -> city; the file holds city -> image (argoverse-api's usage)
        np.save(paths["se2"], np.linalg.inv(raster[1]))
    if bbox_margin is not None:
        paths["table"] = map_dir / f"{stem}_halluc_bbox_table.npy"
        paths["json"] = map_dir / f"{stem}_tableidx_to_laneid_map.json"
        rows = list(reversed(lanes))
        table = np.asarray(
            [
                [
                    *np.min(r["centerline"], axis=0) - bbox_margin,
                    *np.max(r["centerline"], axis=0) + bbox_margin,
                ]
                for r in rows
            ],
            dtype=np.float64,
        ).reshape(-1, 4)
        np.save(paths["table"], table)
        paths["json"].write_text(json.dumps({str(i): r["id"] for i, r in enumerate(rows)}))
    return paths


@pytest.fixture
def av1_map_writer():
    """The function :func:`write_av1_map` (conftest modules are not importable by tests)."""
    return write_av1_map
