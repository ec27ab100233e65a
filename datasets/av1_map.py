"""Argoverse 1 HD maps: parse a city's ``map_files/`` and query the lanes around a point.

A city's map is read once per process and cached (:func:`load_city_map`), keyed by the resolved
map folder and the city name. Per city (``PIT`` id 10314, ``MIA`` id 10316) the folder holds:

* ``pruned_argoverse_{CITY}_{ID}_vector_map.xml`` (required): ``node`` elements (id, x, y, optional
  height) and one ``way`` per lane segment (``lane_id``; ``tag`` children for the lane attributes
  and repeated ``predecessor`` / ``successor`` tags; ordered ``nd ref`` centerline nodes);
* ``{CITY}_{ID}_driveable_area_mat_2019_05_28.npy`` ``[H, W]`` and
  ``{CITY}_{ID}_npyimage_to_city_se2_2019_05_28.npy`` ``[3, 3]`` (optional, as a pair): the
  drivable-area raster;
* ``{CITY}_{ID}_halluc_bbox_table.npy`` ``[L, 4]`` and ``{CITY}_{ID}_tableidx_to_laneid_map.json``
  (optional, as a pair): each lane's hallucinated-polygon bounding box.

Everything is in the city frame (metres). The ground-height raster is not read. Errors in any of
these files raise :class:`MapError`, which names the file.

The XML comes from outside, so it is parsed with ``defusedxml``: a file that declares an entity
(an entity-expansion "billion laughs" bomb, or an external entity such as ``SYSTEM
"file:///etc/passwd"``) is refused with a `MapError` before anything is expanded or fetched, and
external DTDs are never read. City names must be `CITY_IDS` keys or three capital letters
(:func:`is_city_code`) before they become part of a file name or glob pattern.

Lane order: with a bbox table, lanes are in the table's row order (the rows of
``halluc_bbox_table.npy`` as ``tableidx_to_laneid_map.json`` names them), which is the order in
which argoverse-api's ``get_lane_ids_in_xy_bbox`` returns them to the reference preprocessing;
without a table, by ascending lane id.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from defusedxml import (
    DefusedXmlException,
    DTDForbidden,
    EntitiesForbidden,
    ExternalReferenceForbidden,
)
from defusedxml.ElementTree import ParseError, iterparse

from trajbench.adapter import DatasetConfigError
from trajbench.scene import DrivableRaster, LaneSegment, LaneType, TurnDirection

if TYPE_CHECKING:
    from xml.etree.ElementTree import Element

#: the official city ids used in the map file names
CITY_IDS: dict[str, int] = {"PIT": 10314, "MIA": 10316}
#: half of the 3.8 m lane width used for the bounding-box fallback
HALF_LANE_WIDTH = 1.9
#: what a city name must look like (besides the `CITY_IDS` keys) to be used in a file name
CITY_CODE = re.compile(r"[A-Z]{3}")

_CACHE: dict[tuple[Path, str], Av1CityMap] = {}


class MapError(DatasetConfigError, ValueError):
    """An AV1 map file that is missing or cannot be parsed; names the file and the reason."""

    def __init__(self, path: object, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


@dataclass(frozen=True)
class MapFiles:
    """The paths of one city's map files (they need not exist)."""

    vector_map: Path
    raster: Path
    image_to_city: Path
    bbox_table: Path
    bbox_lane_ids: Path


def is_city_code(city: object) -> bool:
    """True for a city name that may go into a map file name: PIT, MIA or three letters A-Z."""
    return isinstance(city, str) and (city in CITY_IDS or CITY_CODE.fullmatch(city) is not None)


def map_files(map_dir: str | Path, city: str) -> MapFiles:
    """Expected paths of `city`'s map files in `map_dir`.

    Cities other than PIT and MIA are looked up by the pattern
    ``pruned_argoverse_{CITY}_*_vector_map.xml`` (one match required). A `city` that is not a
    city code (:func:`is_city_code`) is a `MapError` naming `map_dir`; no path is built from it.
    """
    map_dir = Path(map_dir)
    if not is_city_code(city):
        raise MapError(
            map_dir, f"city {city!r} is not a city code (PIT, MIA or three capital letters A-Z)"
        )
    city_id = CITY_IDS.get(city)
    if city_id is None:
        found = sorted(map_dir.glob(f"pruned_argoverse_{city}_*_vector_map.xml"))
        suffix = f"pruned_argoverse_{city}_"
        ids = [p.name[len(suffix) : -len("_vector_map.xml")] for p in found]
        ids = [i for i in ids if i.isdigit()]
        if len(ids) != 1:
            pattern = map_dir / f"pruned_argoverse_{city}_<ID>_vector_map.xml"
            raise MapError(pattern, f"{len(ids)} vector maps found for city {city!r}, need one")
        city_id = int(ids[0])
    stem = f"{city}_{city_id}"
    return MapFiles(
        vector_map=map_dir / f"pruned_argoverse_{stem}_vector_map.xml",
        raster=map_dir / f"{stem}_driveable_area_mat_2019_05_28.npy",
        image_to_city=map_dir / f"{stem}_npyimage_to_city_se2_2019_05_28.npy",
        bbox_table=map_dir / f"{stem}_halluc_bbox_table.npy",
        bbox_lane_ids=map_dir / f"{stem}_tableidx_to_laneid_map.json",
    )


@dataclass(frozen=True, eq=False)
class Av1CityMap:
    """One city's lanes in query order, plus the drivable raster (city frame).

    Query order is the bbox table's row order when the city has a table (argoverse-api's
    ``get_lane_ids_in_xy_bbox`` order, which the reference preprocessing keeps), else ascending
    lane id.

    Attributes:
        city: city name (``PIT`` / ``MIA``).
        lane_ids: ``[L]`` int64 lane ids in query order.
        bboxes: ``[L, 4]`` float64 ``(xmin, ymin, xmax, ymax)`` of each lane's hallucinated polygon.
        lanes: ``[L]`` `LaneSegment`s in the same order (read-only centerlines ``[P, 2]``).
        raster: the drivable-area raster, or None when the city has no raster files.
        bbox_source: ``"table"`` (from the bbox files) or ``"centerline"`` (the fallback).
    """

    city: str
    lane_ids: np.ndarray
    bboxes: np.ndarray
    lanes: tuple[LaneSegment, ...]
    raster: DrivableRaster | None
    bbox_source: str

    def lane_indices_in_bbox(
        self, xmin: float, ymin: float, xmax: float, ymax: float
    ) -> np.ndarray:
        """``[K]`` ascending indices (query order) of lanes whose bbox overlaps the box (touching
        counts)."""
        b = self.bboxes
        hit = (b[:, 0] <= xmax) & (b[:, 2] >= xmin) & (b[:, 1] <= ymax) & (b[:, 3] >= ymin)
        return np.flatnonzero(hit)

    def lanes_in_xy_bbox(self, x: float, y: float, radius: float) -> tuple[LaneSegment, ...]:
        """Lanes whose bbox overlaps the axis-aligned square ``(x, y) ± radius``, in query order
        (table rows, as argoverse-api returns them; by id without a table)."""
        idx = self.lane_indices_in_bbox(x - radius, y - radius, x + radius, y + radius)
        return tuple(self.lanes[i] for i in idx)


def load_city_map(map_dir: str | Path, city: str) -> Av1CityMap:
    """`city`'s map from `map_dir`, parsed on first use and cached for the process.

    Raises `MapError` for a `city` that is not a city code (:func:`is_city_code`).
    """
    if not is_city_code(city):
        raise MapError(
            map_dir, f"city {city!r} is not a city code (PIT, MIA or three capital letters A-Z)"
        )
    key = (Path(map_dir).resolve(), city)
    cached = _CACHE.get(key)
    if cached is None:
        cached = _CACHE[key] = _load(map_files(key[0], city), city)
    return cached


def clear_cache() -> None:
    """Forget every cached city map (e.g. after rewriting map files)."""
    _CACHE.clear()


def _load(files: MapFiles, city: str) -> Av1CityMap:
    if not files.vector_map.is_file():
        raise MapError(files.vector_map, f"vector map for city {city!r} not found")
    lane_ids, lanes = parse_vector_map(files.vector_map)
    if files.bbox_table.is_file() or files.bbox_lane_ids.is_file():
        order, bboxes = _read_bbox_table(files, lane_ids)
        lane_ids = lane_ids[order]
        lanes = tuple(lanes[i] for i in order)
        source = "table"
    else:
        bboxes = centerline_bboxes(lanes)
        source = "centerline"
    raster = None
    if files.raster.is_file() or files.image_to_city.is_file():
        raster = read_raster(files.raster, files.image_to_city)
    return Av1CityMap(city, lane_ids, bboxes, lanes, raster, source)


def centerline_bboxes(lanes: tuple[LaneSegment, ...]) -> np.ndarray:
    """``[L, 4]`` fallback lane bboxes: each centerline's bbox expanded by 1.9 m on every side.

    Used when a city has no ``halluc_bbox_table``; it contains the 3.8 m wide hallucinated polygon.
    """
    if not lanes:
        return np.zeros((0, 4))
    lo = np.stack([lane.centerline.min(axis=0) for lane in lanes]) - HALF_LANE_WIDTH
    hi = np.stack([lane.centerline.max(axis=0) for lane in lanes]) + HALF_LANE_WIDTH
    return np.concatenate([lo, hi], axis=1)


_BOOL = {"True": True, "False": False}
#: one parsed ``way``: (lane_id, node refs, single-valued tags, predecessors, successors)
_Way = tuple[int, list[int], dict[str, str], list[int], list[int]]
_SINGLE_TAGS = ("has_traffic_control", "turn_direction", "is_intersection")
_NEIGHBOR_TAGS = ("l_neighbor_id", "r_neighbor_id")


def parse_vector_map(path: str | Path) -> tuple[np.ndarray, tuple[LaneSegment, ...]]:
    """Parse an AV1 vector-map XML into ``lane_ids [L]`` (ascending) and their `LaneSegment`s.

    Centerlines are the ``nd`` nodes' ``(x, y)`` in order (``[P, 2]`` float64, read-only; heights
    are dropped). Every lane is ``LaneType.VEHICLE`` with no boundaries or mark types. The file is
    read with ``defusedxml``: entity declarations (entity-expansion bombs, external entities) are
    a `MapError`, and external DTDs are not fetched.
    """
    path = Path(path)
    node_ids: list[int] = []
    node_xy: list[tuple[float, float]] = []
    ways: list[_Way] = []
    try:
        for _, elem in iterparse(path, events=("end",)):
            if elem.tag == "node":
                node_ids.append(int(elem.attrib["id"]))
                node_xy.append((float(elem.attrib["x"]), float(elem.attrib["y"])))
                elem.clear()
            elif elem.tag == "way":
                ways.append(_parse_way(elem))
                elem.clear()
    except ParseError as exc:
        raise MapError(path, f"malformed XML: {exc}") from None
    except DefusedXmlException as exc:
        raise MapError(path, _refusal(exc)) from None
    except KeyError as exc:
        raise MapError(path, f"element without attribute {exc}") from None
    except ValueError as exc:
        if isinstance(exc, MapError):
            raise
        raise MapError(path, f"bad value: {exc}") from None
    except OSError as exc:
        raise MapError(path, f"cannot read: {exc}") from None
    if elem.tag != "ArgoverseVectorMap":
        raise MapError(path, f"root element is <{elem.tag}>, expected <ArgoverseVectorMap>")
    return _build_lanes(path, node_ids, node_xy, ways)


def _refusal(exc: DefusedXmlException) -> str:
    """The reason a `MapError` gives for XML that defusedxml refused."""
    if isinstance(exc, EntitiesForbidden):
        where = f" (external: SYSTEM {exc.sysid!r})" if exc.sysid else ""
        return (
            f"refused: the XML declares entity {exc.name!r}{where}; entity declarations are not "
            "allowed in a vector map (entity-expansion / external-entity protection)"
        )
    if isinstance(exc, ExternalReferenceForbidden):
        return f"refused: the XML refers to the external resource {exc.sysid!r}"
    if isinstance(exc, DTDForbidden):
        return "refused: the XML has a DTD"
    return f"refused: {exc}"


def _parse_way(way: Element) -> _Way:
    """The parsed children of one ``way`` (tags by name, so child order does not matter)."""
    lane_id = int(way.attrib["lane_id"])
    refs: list[int] = []
    tags: dict[str, str] = {}
    pred: list[int] = []
    succ: list[int] = []
    for child in way:
        if child.tag == "nd":
            refs.append(int(child.attrib["ref"]))
        elif child.tag == "tag":
            k, v = child.attrib["k"], child.attrib["v"]
            if k == "predecessor":
                pred.append(int(v))
            elif k == "successor":
                succ.append(int(v))
            else:
                tags[k] = v
    return lane_id, refs, tags, pred, succ


def _build_lanes(
    path: Path, node_ids: list[int], node_xy: list[tuple[float, float]], ways: list[_Way]
) -> tuple[np.ndarray, tuple[LaneSegment, ...]]:
    """Resolve every lane's node refs at once; lanes sorted by id."""
    ids = np.asarray(node_ids, dtype=np.int64)
    xy = np.asarray(node_xy, dtype=np.float64).reshape(-1, 2)
    order = np.argsort(ids, kind="stable")
    ids, xy = ids[order], xy[order]
    if len(ids) > 1 and np.any(ids[1:] == ids[:-1]):
        raise MapError(path, f"duplicate node id {ids[1:][ids[1:] == ids[:-1]][0]}")
    if not np.all(np.isfinite(xy)):
        raise MapError(path, "a node has a NaN or inf coordinate")
    ways = sorted(ways, key=lambda w: w[0])
    lane_ids = np.asarray([w[0] for w in ways], dtype=np.int64)
    if len(lane_ids) > 1 and np.any(lane_ids[1:] == lane_ids[:-1]):
        raise MapError(path, f"duplicate lane id {lane_ids[1:][lane_ids[1:] == lane_ids[:-1]][0]}")
    counts = np.asarray([len(w[1]) for w in ways], dtype=np.int64)
    refs = np.asarray([r for w in ways for r in w[1]], dtype=np.int64)
    pos = np.searchsorted(ids, refs).clip(max=max(len(ids) - 1, 0))
    found = (ids[pos] == refs) if len(ids) else np.zeros(len(refs), dtype=bool)
    if not found.all():
        lane = lane_ids[np.searchsorted(np.cumsum(counts), np.argmin(found), side="right")]
        raise MapError(path, f"lane {lane} refers to unknown node {refs[np.argmin(found)]}")
    points = xy[pos]
    points.flags.writeable = False
    ends = np.cumsum(counts)
    lanes = []
    for (lane_id, _, tags, pred, succ), start, end in zip(ways, ends - counts, ends, strict=True):
        if end - start < 2:
            raise MapError(path, f"lane {lane_id} has {end - start} centerline nodes, need 2+")
        lanes.append(_lane(path, lane_id, points[start:end], tags, pred, succ))
    return lane_ids, tuple(lanes)


def _lane(
    path: Path,
    lane_id: int,
    centerline: np.ndarray,
    tags: dict[str, str],
    pred: list[int],
    succ: list[int],
) -> LaneSegment:
    for key in (*_SINGLE_TAGS, *_NEIGHBOR_TAGS):
        if key not in tags:
            raise MapError(path, f"lane {lane_id} has no {key!r} tag")
    flags = {}
    for key in ("has_traffic_control", "is_intersection"):
        if tags[key] not in _BOOL:
            raise MapError(path, f"lane {lane_id}: {key}={tags[key]!r}, expected True or False")
        flags[key] = _BOOL[tags[key]]
    try:
        turn = TurnDirection(tags["turn_direction"])
    except ValueError:
        raise MapError(
            path,
            f"lane {lane_id}: turn_direction={tags['turn_direction']!r}, "
            "expected LEFT, RIGHT or NONE",
        ) from None
    left, right = (None if tags[k] == "None" else int(tags[k]) for k in _NEIGHBOR_TAGS)
    return LaneSegment(
        id=lane_id,
        centerline=centerline,
        lane_type=LaneType.VEHICLE,
        is_intersection=flags["is_intersection"],
        turn_direction=turn,
        has_traffic_control=flags["has_traffic_control"],
        left_neighbor=left,
        right_neighbor=right,
        predecessors=tuple(pred),
        successors=tuple(succ),
    )


def _load_npy(path: Path) -> np.ndarray:
    if not path.is_file():
        raise MapError(path, "map file not found")
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise MapError(path, f"not a readable .npy array: {exc}") from None


def read_raster(mask_path: str | Path, se2_path: str | Path) -> DrivableRaster:
    """The drivable raster ``[H, W]`` (``[row, col]``, 1 m cells) and its SE(2) matrix.

    The matrix file is called ``npyimage_to_city`` but maps city to image coordinates, as
    argoverse-api uses it (see `DrivableRaster`).
    """
    mask_path, se2_path = Path(mask_path), Path(se2_path)
    mask = _load_npy(mask_path)
    if mask.ndim != 2 or not (mask.dtype == bool or np.issubdtype(mask.dtype, np.integer)):
        raise MapError(mask_path, f"expected a 2-D integer raster, got {mask.dtype} {mask.shape}")
    se2 = _load_npy(se2_path)
    if se2.shape != (3, 3) or not np.issubdtype(se2.dtype, np.number):
        raise MapError(se2_path, f"expected a numeric [3, 3] SE(2) matrix, got shape {se2.shape}")
    se2 = se2.astype(np.float64)
    rot = se2[:2, :2]
    if (
        not np.all(np.isfinite(se2))
        or not np.allclose(se2[2], [0.0, 0.0, 1.0])
        or not np.allclose(rot @ rot.T, np.eye(2), atol=1e-4)
    ):
        raise MapError(se2_path, "not an SE(2) matrix (rotation, translation, last row 0 0 1)")
    return DrivableRaster(mask=mask, city_to_image=se2)


def _read_bbox_table(files: MapFiles, lane_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(order [L], bboxes [L, 4])`` from the table and its index-to-lane-id json.

    Row ``r`` of the table is the lane ``lane_ids[order[r]]`` (`lane_ids` ascending): the table's
    row order is the query order.
    """
    table = _load_npy(files.bbox_table)
    if table.ndim != 2 or table.shape[1] != 4 or not np.issubdtype(table.dtype, np.number):
        raise MapError(files.bbox_table, f"expected a numeric [N, 4] table, got {table.shape}")
    table = table.astype(np.float64)
    if not np.all(np.isfinite(table)):
        raise MapError(files.bbox_table, "bounding boxes contain NaN or inf")
    if not files.bbox_lane_ids.is_file():
        raise MapError(files.bbox_lane_ids, "map file not found (the bbox table needs it)")
    try:
        mapping = json.loads(files.bbox_lane_ids.read_text())
        rows = np.asarray([int(k) for k in mapping], dtype=np.int64)
        ids = np.asarray([int(v) for v in mapping.values()], dtype=np.int64)
    except (OSError, ValueError, TypeError, AttributeError) as exc:
        raise MapError(files.bbox_lane_ids, f'expected {{"index": lane_id}} json: {exc}') from None
    if sorted(rows.tolist()) != list(range(len(table))):
        raise MapError(files.bbox_lane_ids, f"keys must be the table rows 0..{len(table) - 1}")
    row_ids = np.empty(len(table), dtype=np.int64)
    row_ids[rows] = ids
    if not np.array_equal(np.sort(row_ids), lane_ids):
        missing = np.setdiff1d(lane_ids, ids)
        extra = np.setdiff1d(ids, lane_ids)
        raise MapError(
            files.bbox_lane_ids,
            f"lane ids differ from the vector map ({len(missing)} lanes without a bbox, "
            f"{len(extra)} unknown or repeated; e.g. {(missing.tolist() + extra.tolist())[:3]})",
        )
    return np.searchsorted(lane_ids, row_ids), table
