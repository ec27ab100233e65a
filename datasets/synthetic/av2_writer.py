"""Argoverse 2 serialisation: scenario parquet (same Arrow schema as the real files) + map JSON.

The parquet has one row per (track, timestep), tracks sorted by id (numeric strings of equal
length, the ego "AV" last), rows of a track by timestep, and the scenario-level columns repeated
on every row, exactly as in the released files. The test split keeps steps 0..49 with
``observed`` true everywhere while ``num_timestamps`` stays 110, as in the real test files. The
map JSON is written with sorted keys and coordinates rounded to centimetres, like the released
``log_map_archive_*.json`` files.

The table is built with pyarrow directly rather than with av2's
``serialize_argoverse_scenario_parquet``: under pandas >= 3 that writes ``large_string`` columns
(the released files use ``string``) and it is about 15 times slower.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.parquet as pq

from trajbench.datasets.synthetic.network import RoadNetwork
from trajbench.datasets.synthetic.scenes import SynthScene

CITIES = ("austin", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc")
#: rough city-frame extents (x range, y range) around which scenarios are placed, metres
CITY_AREAS = {
    "austin": ((-500.0, 5500.0), (-3000.0, 1500.0)),
    "dearborn": ((-1000.0, 5500.0), (500.0, 4500.0)),
    "miami": ((-1500.0, 6000.0), (-500.0, 4500.0)),
    "palo-alto": ((-1000.0, 3500.0), (-2500.0, 2000.0)),
    "pittsburgh": ((500.0, 8000.0), (-1000.0, 3500.0)),
    "washington-dc": ((0.0, 8000.0), (-500.0, 5000.0)),
}
TOTAL_STEPS = 110
OBSERVED_STEPS = 50
STEP_NS = 100_000_000

SCHEMA = pa.schema(
    [
        ("observed", pa.bool_()),
        ("track_id", pa.string()),
        ("object_type", pa.string()),
        ("object_category", pa.int64()),
        ("timestep", pa.int64()),
        ("position_x", pa.float64()),
        ("position_y", pa.float64()),
        ("heading", pa.float64()),
        ("velocity_x", pa.float64()),
        ("velocity_y", pa.float64()),
        ("scenario_id", pa.string()),
        ("start_timestamp", pa.float64()),
        ("end_timestamp", pa.float64()),
        ("num_timestamps", pa.int64()),
        ("focal_track_id", pa.string()),
        ("city", pa.string()),
    ]
)


def track_ids(scene: SynthScene) -> list[str]:
    """AV2 track ids of the scene's tracks: numeric strings, "AV" for the ego."""
    return ["AV" if n < 0 else str(int(n)) for n in scene.numbers]


def scenario_table(scene: SynthScene, scenario_id: str, city: str, start_ns: int) -> pa.Table:
    """The scenario as an Arrow table with the released files' schema (`SCHEMA`).

    String columns are gathered from the few distinct strings with Arrow's ``take`` rather than
    converted from Python objects row by row (the same arrays, about 4 times faster)."""
    ids = track_ids(scene)
    tr, ts = np.nonzero(scene.valid)  # row-major: by track, then by timestep
    n = len(tr)
    rows = pa.array(tr)
    same = pa.array(np.zeros(n, dtype=np.int32))

    def strings(values: list[str], index: pa.Array) -> pa.Array:
        return pa.array(values, type=pa.string()).take(index)

    columns = {
        "observed": ts < OBSERVED_STEPS,
        "track_id": strings(ids, rows),
        "object_type": strings(scene.object_types, rows),
        "object_category": scene.categories[tr].astype(np.int64),
        "timestep": ts.astype(np.int64),
        "position_x": scene.positions[tr, ts, 0],
        "position_y": scene.positions[tr, ts, 1],
        "heading": scene.headings[tr, ts],
        "velocity_x": scene.velocities[tr, ts, 0],
        "velocity_y": scene.velocities[tr, ts, 1],
        "scenario_id": strings([scenario_id], same),
        "start_timestamp": np.full(n, float(start_ns)),
        "end_timestamp": np.full(n, float(start_ns + (TOTAL_STEPS - 1) * STEP_NS)),
        "num_timestamps": np.full(n, TOTAL_STEPS, dtype=np.int64),
        "focal_track_id": strings([ids[scene.focal]], same),
        "city": strings([city], same),
    }
    return pa.Table.from_arrays(
        [pa.array(columns[f.name], type=f.type) for f in SCHEMA], schema=SCHEMA
    )


def parquet_bytes(table: pa.Table) -> bytes:
    """Serialise `table` as a single-row-group snappy parquet file."""
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="snappy")
    return sink.getvalue().to_pybytes()


def _point_lists(
    polylines: list[np.ndarray], flat: list[bool], height: Callable[[np.ndarray], np.ndarray]
) -> list[list[dict[str, float]]]:
    """The archive's point lists ``[{"x", "y", "z"}, ...]`` of `polylines`, coordinates rounded
    to centimetres; `flat` ones get z = 0, the others ``height(xy)``. All polylines are rounded
    and converted together (one ``np.round`` and one ``tolist``: the operations are
    element-wise, so every value is the one a per-polyline conversion gives)."""
    if not polylines:
        return []
    sizes = [len(p) for p in polylines]
    pts = np.empty((sum(sizes), 3))
    pts[:, :2] = np.concatenate(polylines)
    ends = np.cumsum(sizes)
    starts = ends - sizes
    z = pts[:, 2]
    z[:] = 0.0
    raised = np.repeat(~np.asarray(flat), sizes)
    z[raised] = height(pts[raised, :2])
    rows = np.round(pts, 2).tolist()
    dicts = [{"x": x, "y": y, "z": z_} for x, y, z_ in rows]
    return [dicts[a:b] for a, b in zip(starts.tolist(), ends.tolist(), strict=True)]


def map_archive(net: RoadNetwork, ground: tuple[float, float, float]) -> dict:
    """The ``log_map_archive`` dictionary; ``ground = (z0, dz/dx, dz/dy)`` gives boundary
    heights (lane centerlines carry z = 0, as in the released archives)."""

    def height(xy: np.ndarray) -> np.ndarray:
        return (
            ground[0]
            + ground[1] * (xy[:, 0] - net.centre[0])
            + ground[2] * (xy[:, 1] - net.centre[1])
        )

    lane_list = list(net.lanes.values())
    polylines: list[np.ndarray] = []
    flat: list[bool] = []
    for lane in lane_list:
        polylines += [lane.centerline, lane.left_boundary, lane.right_boundary]
        flat += [True, False, False]
    for poly in net.drivable:
        polylines.append(poly)
        flat.append(False)
    for c in net.crossings:
        polylines += [c.edge1, c.edge2]
        flat += [False, False]
    points = iter(_point_lists(polylines, flat, height))
    lanes = {}
    for lane in lane_list:
        centre, left, right = next(points), next(points), next(points)
        lanes[str(lane.id)] = {
            "centerline": centre,
            "id": lane.id,
            "is_intersection": lane.is_intersection,
            "lane_type": lane.lane_type,
            "left_lane_boundary": left,
            "left_lane_mark_type": lane.left_mark,
            "left_neighbor_id": lane.left_neighbor,
            "predecessors": list(lane.predecessors),
            "right_lane_boundary": right,
            "right_lane_mark_type": lane.right_mark,
            "right_neighbor_id": lane.right_neighbor,
            "successors": list(lane.successors),
        }
    areas = {}
    for k in range(len(net.drivable)):
        area_id = _area_id(net, k)
        areas[str(area_id)] = {"area_boundary": next(points), "id": area_id}
    crossings = {}
    for c in net.crossings:
        edge1, edge2 = next(points), next(points)
        crossings[str(c.id)] = {"edge1": edge1, "edge2": edge2, "id": c.id}
    return {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}


def _area_id(net: RoadNetwork, k: int) -> int:
    """Drivable-area ids: a block above the network's largest lane id (unique per network)."""
    return max(net.lanes) + 1000 + 7 * k


def map_json_bytes(archive: dict) -> bytes:
    """Serialise like the released archives: one line, sorted keys, ", " / ": " separators.

    The bytes are those of ``json.dumps(archive, sort_keys=True)``, written about ten times
    faster with orjson: its compact output differs only in the separators (no string of an
    archive contains "," or ":") and formats floats like ``repr`` in the archive's range
    (coordinates rounded to centimetres: 0 or 0.01 <= |x| < 1e16, where ``repr`` uses no
    exponent; tests/datasets/synthetic/test_generator.py compares the two)."""
    compact = orjson.dumps(archive, option=orjson.OPT_SORT_KEYS)
    return compact.replace(b",", b", ").replace(b":", b": ")
