"""Argoverse 1 serialisation: forecasting CSVs and the city-wide map files.

AV1 maps are per city, shared by all splits. A synthetic city is a grid of `TILES` independent
road networks (`roads.build_network`, each within a disk of radius `REACH` around its tile's
centre, randomly rotated), laid out in one city frame; every sequence is placed on one tile. Map
files of a city (PIT 10314, MIA 10316), written into ``map_files/``:

- ``pruned_argoverse_{CITY}_{ID}_vector_map.xml``: nodes (centerline points, 2-D: ``id``, ``x``,
  ``y`` and no ``height``, like the released maps; argoverse-api's loader makes 3-D centerlines
  from nodes with heights) and ways (lanes), every node before the ways that use it;
- ``{CITY}_{ID}_driveable_area_mat_2019_05_28.npy``: uint8 ``[H, W]`` 1 m raster, ``[row, col]``;
- ``{CITY}_{ID}_npyimage_to_city_se2_2019_05_28.npy``: float64 ``[3, 3]``, pure translation,
  ``[col, row, 1] = M @ [x, y, 1]`` (city to image, as argoverse-api applies it);
- ``{CITY}_{ID}_ground_height_mat_2019_05_28.npy``: float32 ``[H, W]`` zeros;
- ``{CITY}_{ID}_halluc_bbox_table.npy``: float64 ``[L, 4]`` (xmin, ymin, xmax, ymax) of each lane's
  centerline grown by half of a 3.8 m lane width, rows in XML order, and
  ``{CITY}_{ID}_tableidx_to_laneid_map.json`` ``{"0": lane_id, ...}``.
"""

from __future__ import annotations

import io
import json
from functools import lru_cache

import numpy as np

from trajbench.datasets.synthetic import polylines as pl
from trajbench.datasets.synthetic.network import IdSource, RoadNetwork
from trajbench.datasets.synthetic.roads import build_network
from trajbench.datasets.synthetic.scenes import SynthScene

CITY_IDS = {"PIT": 10314, "MIA": 10316}
#: lower-left corner of each city's tile grid, city frame (m)
CITY_ORIGINS = {"PIT": (1800.0, 400.0), "MIA": (-400.0, 900.0)}
LANE_ID_BASE = {"PIT": 9_600_000, "MIA": 3_100_000}
TILES = 32
TILE_COLUMNS = 8
TILE_SIZE = 320.0
REACH = 150.0
HALLUC_WIDTH = 3.8
AV_TRACK = "00000000-0000-0000-0000-000000000000"


@lru_cache(maxsize=4)
def city_tiles(seed: int, city: str, tiles: int = TILES) -> tuple[RoadNetwork, ...]:
    """The city's tile networks (city frame), deterministic from `seed` and `city` only."""
    rng = np.random.default_rng([seed, 0xA1, CITY_IDS[city]])
    ids = IdSource(rng, LANE_ID_BASE[city])
    x0, y0 = CITY_ORIGINS[city]
    nets = []
    for k in range(tiles):
        net = build_network(rng, ids, bikes=False, reach=REACH)
        centre = np.array(
            [x0 + (k % TILE_COLUMNS + 0.5) * TILE_SIZE, y0 + (k // TILE_COLUMNS + 0.5) * TILE_SIZE]
        )
        nets.append(net.transformed(float(rng.uniform(-np.pi, np.pi)), centre))
    return tuple(nets)


def grid_shape(tiles: int = TILES) -> tuple[int, int]:
    """Raster ``(H, W)`` in cells (1 m) covering the tile grid."""
    rows = -(-tiles // TILE_COLUMNS)
    return int(rows * TILE_SIZE), int(min(tiles, TILE_COLUMNS) * TILE_SIZE)


def city_map_files(seed: int, city: str, tiles: int = TILES) -> dict[str, bytes]:
    """File name → content of every map file of `city`."""
    nets = city_tiles(seed, city, tiles)
    cid = CITY_IDS[city]
    lanes = [lane for net in nets for lane in net.lanes.values()]
    x0, y0 = CITY_ORIGINS[city]
    h, w = grid_shape(tiles)
    mask = pl.rasterize([p for net in nets for p in net.drivable], x0, y0, w, h)
    # the file named "npyimage_to_city" holds the city -> image matrix (argoverse-api's usage)
    se2 = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    half = 0.5 * HALLUC_WIDTH
    bbox = np.array(
        [[*(lane.centerline.min(0) - half), *(lane.centerline.max(0) + half)] for lane in lanes]
    )
    table = {str(i): lane.id for i, lane in enumerate(lanes)}
    return {
        f"pruned_argoverse_{city}_{cid}_vector_map.xml": vector_map_xml(nets).encode("utf-8"),
        f"{city}_{cid}_driveable_area_mat_2019_05_28.npy": _npy(mask),
        f"{city}_{cid}_npyimage_to_city_se2_2019_05_28.npy": _npy(se2),
        f"{city}_{cid}_ground_height_mat_2019_05_28.npy": _npy(np.zeros((h, w), np.float32)),
        f"{city}_{cid}_halluc_bbox_table.npy": _npy(bbox.astype(np.float64)),
        f"{city}_{cid}_tableidx_to_laneid_map.json": json.dumps(table).encode("utf-8"),
    }


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def vector_map_xml(nets: tuple[RoadNetwork, ...]) -> str:
    """The ``ArgoverseVectorMap`` XML of all lanes of `nets` (centerline points as 2-D nodes)."""
    nodes: list[str] = []
    ways: list[str] = []
    node_id = 0
    for net in nets:
        for lane in net.lanes.values():
            refs = []
            for x, y in np.round(lane.centerline, 2).tolist():
                nodes.append(f'  <node id="{node_id}" x="{x!r}" y="{y!r}"/>')
                refs.append(f'    <nd ref="{node_id}"/>')
                node_id += 1
            tags = [
                f'  <way lane_id="{lane.id}">',
                f'    <tag k="has_traffic_control" v="{lane.has_traffic_control}"/>',
                f'    <tag k="turn_direction" v="{lane.turn_direction}"/>',
                f'    <tag k="is_intersection" v="{lane.is_intersection}"/>',
                f'    <tag k="l_neighbor_id" v="{lane.left_neighbor}"/>',
                f'    <tag k="r_neighbor_id" v="{lane.right_neighbor}"/>',
                *refs,
                *(f'    <tag k="predecessor" v="{p}"/>' for p in lane.predecessors),
                *(f'    <tag k="successor" v="{s}"/>' for s in lane.successors),
                "  </way>",
            ]
            ways.append("\n".join(tags))
    head = '<?xml version="1.0" encoding="UTF-8"?>\n<ArgoverseVectorMap>'
    return "\n".join([head, *nodes, *ways, "</ArgoverseVectorMap>"]) + "\n"


def av1_track_id(number: int) -> str:
    """UUID-like AV1 track id; the ego (number < 0) is all zeros."""
    return AV_TRACK if number < 0 else f"00000000-0000-0000-0000-{int(number):012d}"


def csv_text(scene: SynthScene, city: str, start_s: float) -> str:
    """The sequence CSV: rows by timestamp, within a timestamp the AV first, then by track id."""
    order = [scene.av, *[i for i in range(len(scene.numbers)) if i != scene.av]]
    ids = [av1_track_id(n) for n in scene.numbers]
    roles = ["OTHERS"] * len(ids)
    roles[scene.av], roles[scene.focal] = "AV", "AGENT"
    stamps = [repr(float(x)) for x in start_s + scene.times]
    xy = scene.positions.tolist()
    lines = ["TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"]
    valid = scene.valid
    for t, stamp in enumerate(stamps):
        for i in order:
            if valid[i, t]:
                x, y = xy[i][t]
                lines.append(f"{stamp},{ids[i]},{roles[i]},{x!r},{y!r},{city}")
    return "\n".join(lines) + "\n"
