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

import json

import numpy as np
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
    """The scenario as an Arrow table with the released files' schema (`SCHEMA`)."""
    ids = track_ids(scene)
    tr, ts = np.nonzero(scene.valid)  # row-major: by track, then by timestep
    n = len(tr)
    ids_arr = np.array(ids, dtype=object)
    cat = scene.categories[tr].astype(np.int64)
    types = np.array(scene.object_types, dtype=object)[tr]
    columns = {
        "observed": ts < OBSERVED_STEPS,
        "track_id": ids_arr[tr],
        "object_type": types,
        "object_category": cat,
        "timestep": ts.astype(np.int64),
        "position_x": scene.positions[tr, ts, 0],
        "position_y": scene.positions[tr, ts, 1],
        "heading": scene.headings[tr, ts],
        "velocity_x": scene.velocities[tr, ts, 0],
        "velocity_y": scene.velocities[tr, ts, 1],
        "scenario_id": np.full(n, scenario_id, dtype=object),
        "start_timestamp": np.full(n, float(start_ns)),
        "end_timestamp": np.full(n, float(start_ns + (TOTAL_STEPS - 1) * STEP_NS)),
        "num_timestamps": np.full(n, TOTAL_STEPS, dtype=np.int64),
        "focal_track_id": np.full(n, ids[scene.focal], dtype=object),
        "city": np.full(n, city, dtype=object),
    }
    return pa.Table.from_arrays(
        [pa.array(columns[f.name], type=f.type) for f in SCHEMA], schema=SCHEMA
    )


def parquet_bytes(table: pa.Table) -> bytes:
    """Serialise `table` as a single-row-group snappy parquet file."""
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="snappy")
    return sink.getvalue().to_pybytes()


def _points(xy: np.ndarray, z: np.ndarray | float) -> list[dict[str, float]]:
    zz = np.broadcast_to(np.asarray(z, dtype=np.float64), xy.shape[:1])
    arr = np.round(np.column_stack([xy, zz]), 2).tolist()
    return [{"x": x, "y": y, "z": z_} for x, y, z_ in arr]


def map_archive(net: RoadNetwork, ground: tuple[float, float, float]) -> dict:
    """The ``log_map_archive`` dictionary; ``ground = (z0, dz/dx, dz/dy)`` gives boundary
    heights (lane centerlines carry z = 0, as in the released archives)."""

    def height(xy: np.ndarray) -> np.ndarray:
        return (
            ground[0]
            + ground[1] * (xy[:, 0] - net.centre[0])
            + ground[2] * (xy[:, 1] - net.centre[1])
        )

    lanes = {}
    for lane in net.lanes.values():
        lanes[str(lane.id)] = {
            "centerline": _points(lane.centerline, 0.0),
            "id": lane.id,
            "is_intersection": lane.is_intersection,
            "lane_type": lane.lane_type,
            "left_lane_boundary": _points(lane.left_boundary, height(lane.left_boundary)),
            "left_lane_mark_type": lane.left_mark,
            "left_neighbor_id": lane.left_neighbor,
            "predecessors": list(lane.predecessors),
            "right_lane_boundary": _points(lane.right_boundary, height(lane.right_boundary)),
            "right_lane_mark_type": lane.right_mark,
            "right_neighbor_id": lane.right_neighbor,
            "successors": list(lane.successors),
        }
    areas = {}
    for k, poly in enumerate(net.drivable):
        area_id = _area_id(net, k)
        areas[str(area_id)] = {"area_boundary": _points(poly, height(poly)), "id": area_id}
    crossings = {
        str(c.id): {
            "edge1": _points(c.edge1, height(c.edge1)),
            "edge2": _points(c.edge2, height(c.edge2)),
            "id": c.id,
        }
        for c in net.crossings
    }
    return {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}


def _area_id(net: RoadNetwork, k: int) -> int:
    """Drivable-area ids: a block above the network's largest lane id (unique per network)."""
    return max(net.lanes) + 1000 + 7 * k


def map_json_bytes(archive: dict) -> bytes:
    """Serialise like the released archives: one line, sorted keys, ", " / ": " separators."""
    return json.dumps(archive, sort_keys=True).encode("utf-8")
