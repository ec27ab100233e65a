"""Columnar Argoverse 2 reader: scenario parquet and map JSON straight into the arrays of a `Scene`.

The fast path of `trajbench.datasets.argoverse2.Av2Adapter` (``reader="fast"``, the default).
It produces exactly what av2's own loaders (``load_argoverse_scenario_parquet``,
``ArgoverseStaticMap.from_json``, ``get_lane_segment_centerline``) followed by the adapter's
conversion produce, without building one Python object per object state or map point:

* **Scenario.** ``pyarrow`` reads the needed columns into arrays; tracks are the groups of
  ``track_id`` sorted by id (as pandas' ``groupby`` orders them; null ids are dropped, as
  ``groupby`` drops them), each group's rows in file order; a track's object type and category
  are those of its first row; the scenario id, focal id, city and the timestamp grid
  (``np.linspace(start, end, num)``) come from the first row. Rows are scattered onto the
  ``[N, T]`` grid in one assignment (a repeated timestep keeps the later row, as the per-track
  assignment of the av2 path does).
* **Map.** ``orjson`` parses the JSON (2.2x faster than ``json`` on the real map archives; a
  file orjson rejects, such as one with ``NaN`` literals, is parsed again with ``json``, which
  is what av2 uses, so the two paths accept the same files; see `parse_json`); lanes, drivable
  areas and crossings keep av2's dictionary semantics (file order, the last entry of a repeated
  id wins, at the first entry's place); drivable-area polygons are closed by repeating their
  first vertex, as av2 does.
* **Centerlines.** av2's midpoint line of the two 3-D boundaries, each resampled to 10 points
  by chordal arc length (``interp_arc``), computed for all boundaries of one point count at once:
  the same floating-point operations in the same order (row-wise norms, pairwise sums, cumulative
  sums), so the result is equal bit for bit. Degenerate boundaries (one point, zero or
  non-finite length) go through av2's own ``compute_midpoint_line``, so they give what av2
  gives, warnings and errors included.

Errors name the file and the reason in the same words as the av2 path for the cases of the
robustness suite (unreadable parquet, missing columns, no rows, unknown object types, missing
focal track, NaN positions, no lanes).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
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
_LANE_TYPES = {t.value: t for t in LaneType}
_MARKS = {m.value: m for m in LaneMarkType}


def _lane_type(value: Any) -> LaneType:
    """``LaneType(value)`` by a dict lookup (the enum call, and its error, where that misses)."""
    found = _LANE_TYPES.get(value) if isinstance(value, str) else None
    return found if found is not None else LaneType(value)


def _mark(value: Any) -> LaneMarkType:
    """``LaneMarkType(value)`` by a dict lookup (the enum call, and its error, on a miss)."""
    found = _MARKS.get(value) if isinstance(value, str) else None
    return found if found is not None else LaneMarkType(value)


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

    ``group [R]`` is each row's track index in ``track_ids`` order (sorted ids); rows of a null
    track id are already dropped. ``first_row [N]`` is each track's first row (file order).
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

    Raises `SceneError` naming `path`: unreadable file, missing columns, no rows, unknown object
    types, a null timestep or an object category that is not a `TrackCategory`.
    """
    parquet = open_parquet(path)
    try:
        table = parquet.read(columns=list(READ_COLUMNS), use_threads=False)
    except Exception as exc:
        raise SceneError(path, f"unreadable parquet ({type(exc).__name__}: {exc})") from exc
    types = pc.dictionary_encode(table.column("object_type").combine_chunks())
    type_names = types.dictionary.to_pylist()
    check_object_types(path, type_names + ([None] if types.null_count else []))

    ids = pc.dictionary_encode(table.column("track_id").combine_chunks())
    # pandas' groupby: null ids are dropped, groups come sorted by id
    keep = np.asarray(ids.indices.is_valid().to_numpy(zero_copy_only=False), dtype=bool)
    order = np.asarray(pc.array_sort_indices(ids.dictionary).to_numpy(), dtype=np.int64)
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    codes = np.asarray(ids.indices.fill_null(0).to_numpy(), dtype=np.int64)
    rows = np.flatnonzero(keep)
    group = rank[codes[rows]]
    dictionary = ids.dictionary.to_pylist()
    track_ids = tuple(dictionary[i] for i in order)
    # a track's first row in file order (rows are in file order; stable sort by group)
    by_group = np.argsort(group, kind="stable")
    starts = np.searchsorted(group[by_group], np.arange(len(track_ids)))
    first_row = by_group[starts]

    timestep_col = table.column("timestep")
    if timestep_col.null_count:
        raise SceneError(path, "invalid scenario content (timestep has null values)")
    category_col = table.column("object_category")
    if category_col.null_count:
        raise SceneError(path, "invalid scenario content (object_category has null values)")
    categories = np.asarray(category_col.to_numpy(), dtype=np.int64)[rows]
    # av2 reads each track's category from its first row only
    bad = sorted(set(categories[first_row].tolist()) - CATEGORIES)
    if bad:
        raise SceneError(path, f"invalid scenario content ({bad[0]!r} is not a valid "
                               "TrackCategory)")
    first = table.slice(0, 1)
    start = first.column("start_timestamp").to_numpy()[0]
    end = first.column("end_timestamp").to_numpy()[0]
    num = first.column("num_timestamps").to_numpy()[0]
    return ScenarioColumns(
        scenario_id=first.column("scenario_id")[0].as_py(),
        focal_track_id=first.column("focal_track_id")[0].as_py(),
        city=first.column("city")[0].as_py(),
        timestamps_ns=np.linspace(start, end, num=num),
        track_ids=track_ids,
        group=group,
        first_row=first_row,
        object_type_codes=np.asarray(types.indices.to_numpy(zero_copy_only=False))[rows],
        object_type_names=tuple(type_names),
        categories=categories,
        timestep=np.asarray(timestep_col.to_numpy(), dtype=np.int64)[rows],
        position=np.stack([_floats(table, "position_x"), _floats(table, "position_y")], -1)[rows],
        heading=_floats(table, "heading")[rows],
        velocity=np.stack([_floats(table, "velocity_x"), _floats(table, "velocity_y")], -1)[rows],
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


@dataclass(frozen=True)
class MapContent:
    """The parts of an AV2 map archive a `Scene` holds (city frame)."""

    lanes: tuple[LaneSegment, ...]
    drivable_areas: tuple[DrivableArea, ...]
    crossings: tuple[PedestrianCrossing, ...]


def parse_json(data: bytes) -> Any:
    """orjson's parse, or the standard library's where orjson refuses (NaN / Infinity literals).

    Numbers parse to the same values either way (both round decimals correctly), except integers
    beyond 64 bits, which orjson reads as floats (no AV2 archive holds one; ids are 32-bit).
    """
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


def _by_id(entries: Any) -> list[dict[str, Any]]:
    """av2's ``{e["id"]: e for e in entries.values()}``: file order, the last of an id wins."""
    table: dict[Any, dict[str, Any]] = {}
    for entry in entries.values():
        table[entry["id"]] = entry
    return list(table.values())


def _polyline_points(polylines: list[list[dict[str, float]]]) -> tuple[np.ndarray, np.ndarray]:
    """All points ``[P, 3]`` of `polylines` (lists of {x, y, z}); where each starts ``[L + 1]``."""
    counts = np.fromiter((len(p) for p in polylines), dtype=np.int64, count=len(polylines))
    starts = np.concatenate([[0], np.cumsum(counts)])
    flat = [(v["x"], v["y"], v["z"]) for p in polylines for v in p]
    return np.array(flat, dtype=np.float64).reshape(-1, 3), starts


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
    points: np.ndarray
    starts: np.ndarray
    areas: list[dict[str, Any]]
    area_points: np.ndarray
    area_starts: np.ndarray
    crossings: list[dict[str, Any]]
    edge_points: np.ndarray
    edge_starts: np.ndarray


def parse_map(path: Path) -> MapArrays:
    """Parse an AV2 map archive into `MapArrays` (`SceneError` naming `path` if unreadable)."""
    try:
        data = parse_json(Path(path).read_bytes())
        lanes = _by_id(data["lane_segments"])
        areas = _by_id(data["drivable_areas"])
        crossings = _by_id(data.get("pedestrian_crossings", {}))
        sides = [lane[side] for lane in lanes
                 for side in ("left_lane_boundary", "right_lane_boundary")]
        points, starts = _polyline_points(sides)
        area_points, area_starts = _polyline_points([a["area_boundary"] for a in areas])
        edge_points, edge_starts = _polyline_points(
            [c[edge] for c in crossings for edge in ("edge1", "edge2")])
        if any(not area["area_boundary"] for area in areas):
            # av2 closes each polygon with its first vertex, which an empty one lacks
            raise IndexError("list index out of range")
        lane_types = [_lane_type(lane["lane_type"]) for lane in lanes]
        marks = [(_mark(lane["left_lane_mark_type"]), _mark(lane["right_lane_mark_type"]))
                 for lane in lanes]
    except Exception as exc:
        raise SceneError(path, f"unreadable map archive ({type(exc).__name__}: {exc})") from exc
    return MapArrays(lanes, lane_types, marks, points, starts, areas, area_points, area_starts,
                     crossings, edge_points, edge_starts)


def map_content(arrays: MapArrays, centerlines: list[np.ndarray]) -> MapContent:
    """The `Scene` map objects from `parse_map`'s arrays and `midpoint_centerlines`' output."""
    points, starts = arrays.points, arrays.starts
    lane_segments = tuple(
        LaneSegment(
            id=int(lane["id"]),
            centerline=centerlines[i],
            lane_type=arrays.lane_types[i],
            is_intersection=bool(lane["is_intersection"]),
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
    return MapContent(lanes=lane_segments, drivable_areas=tuple(drivable), crossings=cross)


def read_map(path: Path) -> MapContent:
    """Read an AV2 map archive: `parse_map`, `midpoint_centerlines`, `map_content`.

    Raises `SceneError` naming `path` when the file is not a readable map archive.
    """
    arrays = parse_map(path)
    return map_content(arrays, midpoint_centerlines(arrays.points, arrays.starts))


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
