"""Columnar Argoverse 2 reader: scenario parquet and map JSON straight into the arrays of a `Scene`.

The fast path of `trajbench.datasets.argoverse2.Av2Adapter` (``reader="fast"``, the default).
It produces exactly what av2's own loaders (``load_argoverse_scenario_parquet``,
``ArgoverseStaticMap.from_json``, ``get_lane_segment_centerline``) followed by the adapter's
conversion produce, without building one Python object per object state or map point:

* **Scenario.** ``pyarrow`` reads the needed columns into arrays; tracks are the groups of
  ``track_id`` sorted by id (as pandas' ``groupby`` orders them), each group's rows in file
  order; a track's object type and category are those of its first row; the scenario id, focal
  id, city and the timestamp grid (``np.linspace(start, end, num)``) come from the first row.
  Rows are scattered onto the ``[N, T]`` grid in one assignment (a repeated timestep keeps the
  later row, as the per-track assignment of the av2 path does).
* **Map.** ``orjson`` parses the JSON (2.2x faster than ``json`` on the real map archives, the
  same values); lanes, drivable areas and crossings in file order; drivable-area polygons are
  closed by repeating their first vertex, as av2 does.
* **Centerlines.** av2's midpoint line of the two 3-D boundaries, each resampled to 10 points
  by chordal arc length (``interp_arc``), computed for all boundaries at once: the same
  floating-point operations in the same order (row-wise norms, pairwise sums per point count,
  cumulative sums), so the result is equal bit for bit (tested on numpy 2.4). Degenerate
  boundaries (one point, zero or non-finite length) go through av2's own
  ``compute_midpoint_line``, so they give what av2 gives (a NaN from a zero-length chord inside
  a usable boundary comes out the same, without numpy's RuntimeWarning).

The fast path takes the AV2 schema as the official files hold it. Anything else raises
`OutsideFastPath`, and the adapter reads that file with av2's loaders instead, so that odd files
behave exactly as on the av2 path (values, dtypes, errors): a column of another type (e.g.
categorical or integer track ids, string coordinates), a null in a used column, a pandas index
other than the default range, an invalid category in a track's first row, a negative
``num_timestamps``, an unreadable data page; a map archive that orjson refuses (NaN literals),
that lacks a field, repeats an id, has an empty polyline, a coordinate that is not a number or a
whole map of integer coordinates, an id or link that is not an integer, no
``pedestrian_crossings`` entry, an unknown lane or mark type. One difference is left: a single
polyline of integer-only coordinates in a map of floats is float64 here and int64 on the av2
path (the same values).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import NoneType
from typing import Any

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from av2.geometry.interpolate import NUM_CENTERLINE_INTERP_PTS, compute_midpoint_line

from trajbench.scene import (
    DrivableArea,
    LaneMarkType,
    LaneSegment,
    LaneType,
    ObjectType,
    PedestrianCrossing,
    SceneError,
    SceneMap,
    TrackCategory,
    Tracks,
)

#: columns of the AV2 scenario schema that a `Scene` needs (others, e.g. map_id, are ignored)
REQUIRED_COLUMNS = (
    "observed", "track_id", "object_type", "object_category", "timestep", "position_x",
    "position_y", "heading", "velocity_x", "velocity_y", "scenario_id", "start_timestamp",
    "end_timestamp", "num_timestamps", "focal_track_id", "city",
)
#: the columns read (``observed`` is required by the schema but not used)
READ_COLUMNS = tuple(c for c in REQUIRED_COLUMNS if c != "observed")
OBJECT_TYPES = frozenset(t.value for t in ObjectType)
CATEGORIES = frozenset(int(c) for c in TrackCategory)
#: arrow types the fast path reads for each column (others go to av2's loaders)
_STRING, _INTEGER, _FLOAT = "string", "integer", "float"
COLUMN_KINDS = {
    "track_id": _STRING, "object_type": _STRING, "object_category": _INTEGER,
    "timestep": _INTEGER, "position_x": _FLOAT, "position_y": _FLOAT, "heading": _FLOAT,
    "velocity_x": _FLOAT, "velocity_y": _FLOAT, "scenario_id": _STRING,
    "start_timestamp": _FLOAT + "|" + _INTEGER, "end_timestamp": _FLOAT + "|" + _INTEGER,
    "num_timestamps": _INTEGER, "focal_track_id": _STRING, "city": _STRING,
}
_LANE_TYPES = {t.value: t for t in LaneType}
_MARKS = {m.value: m for m in LaneMarkType}


class OutsideFastPath(Exception):
    """A file the columnar reader does not take (see the module docstring); av2's loaders read it.

    Never reaches a user: `trajbench.datasets.argoverse2.load_columnar` catches it.
    """


def _kind(arrow_type: pa.DataType) -> str:
    if pa.types.is_string(arrow_type) or pa.types.is_large_string(arrow_type):
        return _STRING
    if pa.types.is_integer(arrow_type):
        return _INTEGER
    if pa.types.is_floating(arrow_type):
        return _FLOAT
    return str(arrow_type)


def check_fast_schema(parquet: pq.ParquetFile) -> None:
    """`OutsideFastPath` unless every used column has the official type and pandas' index (if the
    file records one) is the default range, so that row 0 is what av2's ``df[col][0]`` reads."""
    schema = parquet.schema_arrow
    for name, kinds in COLUMN_KINDS.items():
        kind = _kind(schema.field(name).type)
        if kind not in kinds.split("|"):
            raise OutsideFastPath(f"column {name} is {schema.field(name).type}")
    pandas_meta = (schema.metadata or {}).get(b"pandas")
    if pandas_meta is not None:
        index = json.loads(pandas_meta).get("index_columns", [])
        default = [{"kind": "range", "name": None, "start": 0, "step": 1}]
        if index and [{k: i.get(k) for k in ("kind", "name", "start", "step")}
                      if isinstance(i, dict) else i for i in index] != default:
            raise OutsideFastPath(f"pandas index {index}")


def open_parquet(path: Path) -> pq.ParquetFile:
    """The scenario file's parquet handle, or `SceneError` naming what is wrong with it.

    Checks the footer only: readable, every `REQUIRED_COLUMNS` present, at least one row.
    """
    try:
        parquet = pq.ParquetFile(path)
    except Exception as exc:  # pyarrow raises a zoo of errors on damaged files
        raise SceneError(path, f"unreadable parquet ({type(exc).__name__}: {exc})") from exc
    columns = set(parquet.schema_arrow.names)
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise SceneError(path, f"parquet lacks a required column: {', '.join(missing)}")
    if parquet.metadata.num_rows == 0:
        raise SceneError(path, "missing focal track: the scenario has no rows")
    return parquet


def check_object_types(path: Path, object_types: Sequence[Any]) -> None:
    """`SceneError` naming any object type outside av2's `ObjectType` values."""
    unknown = sorted(str(t) for t in set(object_types) - OBJECT_TYPES)
    if unknown:
        raise SceneError(path, f"unknown object type(s) {', '.join(map(repr, unknown))}")


@dataclass(frozen=True)
class ScenarioColumns:
    """One scenario file's content: track states ``[R]`` per row and the scenario fields.

    ``group [R]`` is each row's track index in ``track_ids`` order (sorted ids); ``first_row
    [N]`` is each track's first row (file order).
    """

    scenario_id: str
    focal_track_id: Any
    city: str
    timestamps_ns: np.ndarray
    track_ids: tuple[Any, ...]
    group: np.ndarray
    first_row: np.ndarray
    object_type_codes: np.ndarray
    object_type_names: tuple[str, ...]
    categories: np.ndarray
    timestep: np.ndarray
    position: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray


def _floats(table: pa.Table, name: str) -> np.ndarray:
    return np.asarray(table.column(name).to_numpy(), dtype=np.float64)


def read_scenario(path: Path) -> ScenarioColumns:
    """Read an AV2 scenario parquet into `ScenarioColumns` (one columnar read, no per-row work).

    Raises `SceneError` naming `path` for what av2's path rejects first (unreadable file,
    missing columns, no rows, unknown object types: `open_parquet`, `check_object_types`) and
    `OutsideFastPath` for a file outside the official schema (module docstring).
    """
    parquet = open_parquet(path)
    check_fast_schema(parquet)
    try:
        table = parquet.read(columns=list(READ_COLUMNS), use_threads=False)
    except Exception as exc:  # a damaged data page: av2's path says what it says
        raise OutsideFastPath(f"unreadable data ({type(exc).__name__})") from exc
    if any(column.null_count for column in table.columns):
        raise OutsideFastPath("null values")
    types = pc.dictionary_encode(table.column("object_type").combine_chunks())
    type_names = types.dictionary.to_pylist()
    check_object_types(path, type_names)

    ids = pc.dictionary_encode(table.column("track_id").combine_chunks())
    # pandas' groupby: groups sorted by id (code point order = UTF-8 byte order)
    order = np.asarray(pc.array_sort_indices(ids.dictionary).to_numpy(), dtype=np.int64)
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    group = rank[np.asarray(ids.indices.to_numpy(), dtype=np.int64)]
    dictionary = ids.dictionary.to_pylist()
    track_ids = tuple(dictionary[i] for i in order)
    # a track's first row in file order (rows are in file order; stable sort by group)
    by_group = np.argsort(group, kind="stable")
    starts = np.searchsorted(group[by_group], np.arange(len(track_ids)))
    first_row = by_group[starts]

    categories = np.asarray(table.column("object_category").to_numpy(), dtype=np.int64)
    # av2 reads each track's category from its first row only
    if set(categories[first_row].tolist()) - CATEGORIES:
        raise OutsideFastPath("invalid track category")
    first = table.slice(0, 1)
    start = first.column("start_timestamp").to_numpy()[0]
    end = first.column("end_timestamp").to_numpy()[0]
    num = first.column("num_timestamps").to_numpy()[0]
    if num < 0:
        raise OutsideFastPath("negative num_timestamps")
    return ScenarioColumns(
        scenario_id=first.column("scenario_id")[0].as_py(),
        focal_track_id=first.column("focal_track_id")[0].as_py(),
        city=first.column("city")[0].as_py(),
        timestamps_ns=np.linspace(start, end, num=num),
        track_ids=track_ids,
        group=group,
        first_row=first_row,
        object_type_codes=np.asarray(types.indices.to_numpy()),
        object_type_names=tuple(type_names),
        categories=categories,
        timestep=np.asarray(table.column("timestep").to_numpy(), dtype=np.int64),
        position=np.stack([_floats(table, "position_x"), _floats(table, "position_y")], -1),
        heading=_floats(table, "heading"),
        velocity=np.stack([_floats(table, "velocity_x"), _floats(table, "velocity_y")], -1),
    )


def scenario_tracks(cols: ScenarioColumns, num_steps: int, source: Path | str) -> Tracks:
    """Scatter the rows onto the ``[N, num_steps]`` grid (city frame), as the av2 path does.

    Raises `SceneError` for a timestep outside the scenario's grid (naming the first such track
    in id order), a focal id whose track is not FOCAL, or a focal id without states.
    """
    n, grid = len(cols.track_ids), len(cols.timestamps_ns)
    steps, group = cols.timestep, cols.group
    out_of_range = (steps < 0) | (steps >= grid)
    if out_of_range.any():
        track = cols.track_ids[int(group[out_of_range].min())]
        raise SceneError(source, f"track {track!r} has a timestep out of range")
    categories = cols.categories[cols.first_row].astype(np.int8)
    focal = cols.focal_track_id
    index = {track_id: i for i, track_id in enumerate(cols.track_ids)}
    if focal in index and categories[index[focal]] != TrackCategory.FOCAL:
        raise SceneError(source, f"focal_track_id {focal!r} is not in category FOCAL_TRACK")
    if focal not in index:
        raise SceneError(source, f"missing focal track: focal_track_id {focal!r} has no states")
    kept = np.flatnonzero(steps < num_steps)
    rows, cols_t = group[kept], steps[kept]
    positions = np.zeros((n, num_steps, 2))
    headings = np.zeros((n, num_steps))
    velocities = np.zeros((n, num_steps, 2))
    valid = np.zeros((n, num_steps), dtype=bool)
    positions[rows, cols_t] = cols.position[kept]
    headings[rows, cols_t] = cols.heading[kept]
    velocities[rows, cols_t] = cols.velocity[kept]
    valid[rows, cols_t] = True
    type_of = [ObjectType(name) for name in cols.object_type_names]
    return Tracks(
        ids=cols.track_ids,
        object_types=tuple(type_of[c] for c in cols.object_type_codes[cols.first_row].tolist()),
        categories=categories,
        positions=positions,
        valid=valid,
        headings=headings,
        velocities=velocities,
    )


# ---------------------------------------------------------------------------------------- map


def _by_id(entries: Any, what: str) -> list[dict[str, Any]]:
    """The entries in file order; `OutsideFastPath` if ids repeat or are not integers."""
    values = list(entries.values())
    ids = [entry["id"] for entry in values]
    if len(set(ids)) != len(ids) or not set(map(type, ids)) <= {int}:
        raise OutsideFastPath(f"{what} ids repeat or are not integers")
    return values


def _polyline_points(polylines: list[list[dict[str, float]]]) -> tuple[np.ndarray, np.ndarray]:
    """All points ``[P, 3]`` float64 of `polylines` (lists of {x, y, z}); where each starts
    ``[L + 1]``. `OutsideFastPath` for an empty polyline or coordinates that are not all
    numbers with at least one float among them (numpy's inference says which)."""
    counts = np.fromiter((len(p) for p in polylines), dtype=np.int64, count=len(polylines))
    if len(counts) and counts.min() == 0:
        raise OutsideFastPath("an empty polyline")
    starts = np.concatenate([[0], np.cumsum(counts)])
    flat = [(v["x"], v["y"], v["z"]) for p in polylines for v in p]
    points = np.array(flat) if flat else np.zeros((0, 3))
    if points.dtype != np.float64:
        raise OutsideFastPath(f"coordinates of type {points.dtype}")
    return points.reshape(-1, 3), starts


@dataclass(frozen=True)
class MapArrays:
    """A parsed map archive: the entries (av2's dict semantics) and their points as arrays.

    ``points [P, 3]`` holds every lane's left then right boundary one after the other (polyline
    ``2 i`` / ``2 i + 1`` of lane ``i`` at ``starts[k] : starts[k + 1]``); ``area_points`` and
    ``edge_points`` the drivable-area polygons and the crossings' two edges, likewise.
    """

    lanes: list[dict[str, Any]]
    lane_types: list[LaneType]
    marks: list[tuple[LaneMarkType, LaneMarkType]]
    intersections: list[bool]
    points: np.ndarray
    starts: np.ndarray
    areas: list[dict[str, Any]]
    area_points: np.ndarray
    area_starts: np.ndarray
    crossings: list[dict[str, Any]]
    edge_points: np.ndarray
    edge_starts: np.ndarray


def parse_map(path: Path) -> MapArrays:
    """Parse an AV2 map archive into `MapArrays`; `OutsideFastPath` for any archive outside the
    fast path (module docstring), whatever is wrong with it: av2's loader then says what."""
    try:
        data = orjson.loads(Path(path).read_bytes())
        if "pedestrian_crossings" not in data:
            raise OutsideFastPath("no pedestrian_crossings")  # av2 logs an error and goes on
        lanes = _by_id(data["lane_segments"], "lane")
        areas = _by_id(data["drivable_areas"], "drivable area")
        crossings = _by_id(data["pedestrian_crossings"], "crossing")
        links = [j for lane in lanes for key in ("predecessors", "successors") for j in lane[key]]
        neighbours = [lane[key] for lane in lanes
                      for key in ("left_neighbor_id", "right_neighbor_id")]
        if not (set(map(type, links)) <= {int} and set(map(type, neighbours)) <= {int, NoneType}):
            raise OutsideFastPath("links that are not integers")
        intersections = [bool(lane["is_intersection"]) for lane in lanes]
        sides = [lane[side] for lane in lanes
                 for side in ("left_lane_boundary", "right_lane_boundary")]
        points, starts = _polyline_points(sides)
        area_points, area_starts = _polyline_points([a["area_boundary"] for a in areas])
        edge_points, edge_starts = _polyline_points(
            [c[edge] for c in crossings for edge in ("edge1", "edge2")])
        lane_types = [_LANE_TYPES[lane["lane_type"]] for lane in lanes]
        marks = [(_MARKS[lane["left_lane_mark_type"]], _MARKS[lane["right_lane_mark_type"]])
                 for lane in lanes]
    except OutsideFastPath:
        raise
    except Exception as exc:  # not what the official archives hold: av2's loader decides
        raise OutsideFastPath(f"{type(exc).__name__}: {exc}") from exc
    return MapArrays(lanes, lane_types, marks, intersections, points, starts, areas, area_points,
                     area_starts, crossings, edge_points, edge_starts)


def map_content(arrays: MapArrays, centerlines: list[np.ndarray]) -> SceneMap:
    """The `Scene`'s map (city frame) from `parse_map`'s arrays and `lane_centerlines`."""
    points, starts = arrays.points, arrays.starts
    lane_segments = tuple(
        LaneSegment(
            id=int(lane["id"]),
            centerline=centerlines[i],
            lane_type=arrays.lane_types[i],
            is_intersection=arrays.intersections[i],
            left_boundary=points[starts[2 * i] : starts[2 * i + 1], :2],
            right_boundary=points[starts[2 * i + 1] : starts[2 * i + 2], :2],
            left_neighbor=lane["left_neighbor_id"],
            right_neighbor=lane["right_neighbor_id"],
            predecessors=tuple(lane["predecessors"]),
            successors=tuple(lane["successors"]),
            left_mark=arrays.marks[i][0],
            right_mark=arrays.marks[i][1],
        )
        for i, lane in enumerate(arrays.lanes)
    )
    drivable = []
    for i, area in enumerate(arrays.areas):
        polygon = arrays.area_points[arrays.area_starts[i] : arrays.area_starts[i + 1], :2]
        drivable.append(DrivableArea(int(area["id"]), np.concatenate([polygon, polygon[:1]])))
    e, es = arrays.edge_points, arrays.edge_starts
    cross = tuple(PedestrianCrossing(int(c["id"]), e[es[2 * i] : es[2 * i + 1], :2],
                                     e[es[2 * i + 1] : es[2 * i + 2], :2])
                  for i, c in enumerate(arrays.crossings))
    return SceneMap(lanes=lane_segments, drivable_areas=tuple(drivable), crossings=cross)


def lane_centerlines(arrays: MapArrays) -> list[np.ndarray]:
    """`midpoint_centerlines` of the parsed lanes; `OutsideFastPath` where av2's own function
    fails on a degenerate lane (the av2 path then reports it)."""
    try:
        return midpoint_centerlines(arrays.points, arrays.starts)
    except Exception as exc:
        raise OutsideFastPath(f"centerlines: {type(exc).__name__}") from exc


def read_map(path: Path) -> SceneMap:
    """Read an AV2 map archive: `parse_map`, `lane_centerlines`, `map_content`.

    Raises `OutsideFastPath` for an archive the fast path does not take.
    """
    arrays = parse_map(path)
    return map_content(arrays, lane_centerlines(arrays))


# -------------------------------------------------------------------------------- centerlines


def resample_by_arc(points: np.ndarray, sizes: np.ndarray, num: int) -> np.ndarray:
    """av2's ``interp_arc(num, p)`` for every polyline of a padded batch at once.

    Args:
        points: ``[B, n_max, 3]``, row ``b`` holds a polyline of ``sizes[b] >= 2`` points, padded
            by repeating its last point. Each polyline must have a positive, finite length
            (callers route the others to av2).
        sizes: ``[B]`` point counts.
        num: samples per polyline.

    Returns ``[B, num, 3]``, equal bit for bit to ``interp_arc`` row by row: the chord norms
    reduce each chord's 3 coordinates; the normalising total is numpy's pairwise sum over
    exactly the row's chords (one reduction per point count, as the pairwise tree depends on
    the length); cumulative sums are sequential, so padding (zero chords) leaves a row's prefix
    unchanged; the bin of a sample counts the row's own cumulative arc lengths at or below it
    (``np.digitize`` on increasing bins).
    """
    b, n_max, _ = points.shape
    eq = np.linspace(0, 1, num)
    chordlen = np.linalg.norm(np.diff(points, axis=1), axis=-1)  # [B, n_max - 1]
    total = np.empty(b)
    for size in np.unique(sizes).tolist():
        rows = np.flatnonzero(sizes == size)
        total[rows] = np.sum(chordlen[rows, : size - 1], axis=1)
    chordlen = chordlen / total[:, None]
    cumarc = np.zeros((b, n_max))
    cumarc[:, 1:] = np.cumsum(chordlen, axis=1)
    own = np.arange(n_max)[None, :] < sizes[:, None]  # [B, n_max]: the row's real points
    tbins = ((cumarc[:, None, :] <= eq[None, :, None]) & own[:, None, :]).sum(axis=-1)
    last = (sizes - 1)[:, None]
    tbins[(tbins <= 0) | (eq <= 0)[None]] = 1
    tbins = np.where((tbins >= sizes[:, None]) | (eq >= 1)[None], last, tbins)  # [B, num]
    lo = tbins - 1
    rows = np.arange(b)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):  # as interp_arc: 0/0 -> nan
        s = (eq[None] - cumarc[rows, lo]) / chordlen[rows, lo]
    anchors = points[rows, lo]
    return anchors + (points[rows, tbins] - anchors) * s[..., None]


def _resample_all(points: np.ndarray, starts: np.ndarray, num: int) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    """`resample_by_arc` of every polyline that allows it.

    `points [P, 3]` holds the polylines one after the other, polyline ``i`` at
    ``starts[i] : starts[i + 1]``. Returns ``[L, num, 3]`` (rows of the others left zero) and a
    bool ``[L]``: resampled here (at least 2 points, finite, positive length).
    """
    sizes = np.diff(starts)
    out = np.zeros((len(sizes), num, 3))
    done = np.zeros(len(sizes), dtype=bool)
    usable = np.flatnonzero(sizes >= 2)
    if not len(usable):
        return out, done
    n_max = int(sizes[usable].max())
    index = starts[usable, None] + np.minimum(np.arange(n_max)[None], sizes[usable, None] - 1)
    padded = points[index]  # [U, n_max, 3], each row padded with its last point
    length = np.linalg.norm(np.diff(padded, axis=1), axis=-1).sum(axis=1)
    fine = np.isfinite(length) & (length > 0) & np.isfinite(padded).all(axis=(1, 2))
    if fine.any():
        out[usable[fine]] = resample_by_arc(padded[fine], sizes[usable[fine]], num)
        done[usable[fine]] = True
    return out, done


def midpoint_centerlines(
    points: np.ndarray, starts: np.ndarray, num: int = NUM_CENTERLINE_INTERP_PTS
) -> list[np.ndarray]:
    """av2's ``get_lane_segment_centerline(...)[:, :2]`` for every lane (city frame).

    `points [P, 3]` / `starts [2 L + 1]`: the lanes' boundaries one after the other (left of
    lane ``i`` is polyline ``2 i``, right ``2 i + 1``). The midpoint of the two boundaries each
    resampled to `num` points; lanes with a degenerate boundary go through av2's own
    ``compute_midpoint_line``. Returns ``[num, 2]`` per lane (``[max(M, N), 2]`` in av2's
    one-point-boundary case).
    """
    resampled, done = _resample_all(points, starts, num)
    middle = ((resampled[0::2] + resampled[1::2]) / 2.0)[:, :, :2]
    both = done[0::2] & done[1::2]
    out = []
    for i in range(len(middle)):
        if both[i]:
            out.append(middle[i])
        else:
            left = points[starts[2 * i] : starts[2 * i + 1]]
            right = points[starts[2 * i + 1] : starts[2 * i + 2]]
            centerline, _ = compute_midpoint_line(left, right, num)
            out.append(np.asarray(centerline)[:, :2])
    return out
