"""Argoverse 1.1 motion forecasting: one CSV per sequence -> a validated `Scene` (city frame).

A sequence CSV has the columns ``TIMESTAMP, TRACK_ID, OBJECT_TYPE, X, Y, CITY_NAME`` (one row per
track and 10 Hz timestamp; ``OBJECT_TYPE`` is ``AGENT``, ``AV`` or ``OTHERS``). Its time grid is the
sorted set of unique timestamps: 50 steps for train/val (20 observed + 30 future), 20 for test
(observed only). With a ``map_dir`` (the official ``map_files/`` folder) the scene also gets the
lanes around the AGENT, read by :mod:`trajbench.datasets.av1_map`, in the order the reference
preprocessing takes them (argoverse-api's bbox query: the ``halluc_bbox_table`` row order).

``CITY_NAME`` must be ``PIT``, ``MIA`` or three capital letters (it becomes part of the map file
names); anything else (``../x``, ``pit``, an empty value) is a `SceneError` naming the file and
the value.

Option ``reference_float32`` (default false): round every position to float32, as the reference
preprocessing does (its ``get_trajectories`` casts the padded tracks to float32) before its scene
and agent-local frame transforms. Positions stay float64 arrays holding float32 values, and the
frame arithmetic that follows stays in float64 where the reference works in float32: the option
reproduces the cast, so expect agreement to float32 rounding, not bit for bit. Size of the
effect, measured with trajbench's own pipeline (option on against off; NOT against the authors'
pickles, since argoverse-api cannot be installed here) on the 125 real AV1 sample sequences and
40 synthetic scenes with maps: city-frame positions move by at most 2.4e-4 m, the scene angle by
at most 5.5e-4 rad (median 3e-6), scene-frame actor centres by at most 0.033 m and lane anchors
by at most 0.061 m; headings of actors moving at least 1 m in 2 s by at most 1.5e-4 rad (city
frame). Near-stationary actors are the exception: their displacement heading can change by up to
2.8 rad and their agent-local tracks by up to 0.9 m. Against a float32 re-implementation of the
reference's actor transforms (written from the spec; real samples) the option brings scene-frame
centres from 0.021 m to 1.3e-5 m and the worst heading from 2.8 rad to 5.3e-3 rad. See the
guide's section 9.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from trajbench.adapter import DatasetAdapter
from trajbench.registry import DATASETS
from trajbench.scene import (
    ObjectType,
    Scene,
    SceneError,
    SceneMap,
    SceneMetadata,
    TrackCategory,
    Tracks,
)

from . import av1_map
from .av1_map import load_city_map

COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
ROLES = ("AGENT", "AV", "OTHERS")
_AGENT, _AV, _OTHERS = range(3)
_CATEGORY = {
    _AGENT: TrackCategory.FOCAL,
    _AV: TrackCategory.UNSCORED,
    _OTHERS: TrackCategory.UNSCORED,
}
_OBJECT_TYPE = {_AGENT: ObjectType.VEHICLE, _AV: ObjectType.VEHICLE, _OTHERS: ObjectType.UNKNOWN}
_STRINGS = {"TRACK_ID": object, "OBJECT_TYPE": object, "CITY_NAME": object}
#: bump whenever the Scenes produced for the same files change
_FORMAT_VERSION = 2


@dataclass(frozen=True)
class Av1Config:
    """Options of the ``av1`` adapter.

    ``map_dir``: the folder with the official AV1 map files (None: scenes without a map);
    ``map_radius``: half side (m) of the AGENT-centred square whose lanes are kept;
    ``reference_float32``: round positions to float32 like the reference preprocessing (see the
    module docstring for the size of the effect).
    """

    map_dir: str | Path | None = None
    map_radius: float = 80.0
    reference_float32: bool = False


class Av1Adapter(DatasetAdapter):
    """Reads Argoverse 1.1 forecasting CSVs (``<root>/<split>/data/<seq_id>.csv``) into `Scene`s."""

    name = "av1"
    observed_steps = 20
    future_steps = 30

    def __init__(
        self,
        map_dir: str | Path | None = None,
        map_radius: float = 80.0,
        reference_float32: bool = False,
    ) -> None:
        self.map_dir = None if map_dir in (None, "") else Path(map_dir)
        self.map_radius = float(map_radius)
        if not (math.isfinite(self.map_radius) and self.map_radius > 0):
            raise ValueError(f"map_radius must be a positive number, got {map_radius!r}")
        if not isinstance(reference_float32, bool):
            raise ValueError(f"reference_float32 must be true or false, got {reference_float32!r}")
        self.reference_float32 = reference_float32

    def fingerprint_modules(self) -> tuple:
        return (av1_map,)

    def fingerprint(self) -> str:
        maps = "no-map" if self.map_dir is None else f"map={self.map_dir.resolve()}"
        f32 = ":f32" if self.reference_float32 else ""
        return f"{super().fingerprint()}:v{_FORMAT_VERSION}:{maps}:r={self.map_radius:g}{f32}"

    def scenario_files(self, root: Path, split: str) -> list[Path]:
        """``root/split/data/*.csv`` (else ``root/split/*.csv``), by integer sequence id.

        Stems that are not integers come after the integer ones, sorted by name.
        """
        folders = [Path(root) / split / "data", Path(root) / split]
        for folder in folders:
            files = [p for p in folder.glob("*.csv") if p.is_file()]
            if files:
                return sorted(files, key=_sequence_sort_key)
        raise FileNotFoundError(
            f"no AV1 sequence CSVs for split {split!r}: neither {folders[0]} nor {folders[1]} "
            "contains *.csv files"
        )

    def handles(self, path: Path) -> bool:
        """An AV1 sequence file: ``<seq_id>.csv``."""
        return Path(path).suffix == ".csv"

    def scenario_id(self, path: Path, split: str | None = None) -> str:
        """The sequence id: the stem of ``.../data/<seq_id>.csv``."""
        return Path(path).stem

    def load(self, path: Path, split: str) -> Scene:
        """Load one sequence CSV; raise `SceneError` naming `path` when it is unusable.

        Raises `trajbench.datasets.av1_map.MapError` when the city's map files are missing or
        broken (a configuration error, not a bad scene).
        """
        path = Path(path)
        frame = _read_csv(path)
        timestamps, tracks, city = _tracks(path, frame, self.reference_float32)
        observed = self.observed_steps
        future = len(timestamps) - observed
        scene_map = SceneMap()
        if self.map_dir is not None:
            city_map = load_city_map(self.map_dir, city)
            x, y = tracks.positions[0, observed - 1]
            lanes = city_map.lanes_in_xy_bbox(float(x), float(y), self.map_radius)
            scene_map = SceneMap(lanes=lanes, raster=city_map.raster)
        meta = SceneMetadata(
            dataset=self.name,
            split=split,
            scenario_id=self.scenario_id(path),
            city=city,
            observed_steps=observed,
            future_steps=future,
            map_available=bool(scene_map.lanes),
            source=str(path),
        )
        return Scene(meta=meta, tracks=tracks, map=scene_map, timestamps=timestamps)


@DATASETS.register("av1", config=Av1Config)
def av1_adapter(config: Av1Config) -> Av1Adapter:
    """Argoverse 1.1 motion forecasting CSVs (20 + 30 steps at 10 Hz), optional HD map."""
    return Av1Adapter(
        map_dir=config.map_dir,
        map_radius=config.map_radius,
        reference_float32=config.reference_float32,
    )


def _sequence_sort_key(path: Path) -> tuple[int, int, str]:
    stem = path.stem
    if re.fullmatch(r"[0-9]+", stem):
        return (0, int(stem), path.name)
    return (1, 0, path.name)


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    """The required columns as arrays: float64 TIMESTAMP / X / Y (finite), object id columns."""
    try:
        frame = pd.read_csv(path, dtype=_STRINGS)
    except pd.errors.EmptyDataError:
        raise SceneError(path, "empty file (no header, no rows)") from None
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise SceneError(path, f"malformed CSV: {exc}") from None
    except OSError as exc:
        raise SceneError(path, f"cannot read: {exc}") from None
    if not isinstance(frame.index, pd.RangeIndex):  # pandas made extra leading fields an index
        raise SceneError(path, "malformed CSV: data rows have more fields than the header")
    missing = [c for c in COLUMNS if c not in frame.columns]
    if missing:
        found = ", ".join(map(str, frame.columns))
        raise SceneError(path, f"missing column(s) {', '.join(missing)}; found {found}")
    if frame.empty:
        raise SceneError(path, "no data rows (header only)")
    columns = {c: frame[c].to_numpy() for c in COLUMNS}
    for col in ("TIMESTAMP", "X", "Y"):
        values = columns[col]
        if values.dtype.kind not in "fiu":
            numbers = pd.to_numeric(pd.Series(values), errors="coerce").to_numpy(np.float64)
            bad = np.flatnonzero(np.isnan(numbers) & ~pd.isna(values))
            if len(bad):
                raise SceneError(
                    path,
                    f"column {col}: unparsable number {values[bad[0]]!r} "
                    f"at line {bad[0] + 2} ({len(bad)} in all)",
                )
            values = numbers
        values = columns[col] = values.astype(np.float64, copy=False)
        finite = np.isfinite(values)
        if not finite.all():
            what = "coordinate" if col != "TIMESTAMP" else "timestamp"
            raise SceneError(
                path,
                f"column {col}: NaN, inf or empty {what} at line {int(np.argmin(finite)) + 2} "
                f"({int((~finite).sum())} in all)",
            )
    for col in ("TRACK_ID", "OBJECT_TYPE", "CITY_NAME"):
        empty = pd.isna(columns[col])
        if empty.any():
            raise SceneError(path, f"column {col}: empty value at line {int(np.argmax(empty)) + 2}")
    return columns


def _tracks(
    path: Path, frame: dict[str, np.ndarray], float32: bool = False
) -> tuple[np.ndarray, Tracks, str]:
    """``(timestamps [T], tracks, city)``; tracks ordered AGENT, AV, then OTHERS by first seen.

    `float32`: round positions to float32 values (the reference's cast).
    """
    cities = pd.unique(frame["CITY_NAME"])
    if len(cities) != 1:
        raise SceneError(path, f"{len(cities)} cities in one sequence: {sorted(map(str, cities))}")
    city = cities[0]
    if not av1_map.is_city_code(city):
        raise SceneError(
            path,
            f"CITY_NAME {city!r} is not a city code (PIT, MIA or three capital letters A-Z)",
        )
    city = str(city)

    ts = frame["TIMESTAMP"]
    grid, step = np.unique(ts, return_inverse=True)
    num_steps = len(grid)
    if num_steps not in (50, 20):
        raise SceneError(
            path, f"{num_steps} distinct timestamps; expected 50 (train/val) or 20 (test)"
        )

    role_codes, role_names = pd.factorize(frame["OBJECT_TYPE"])
    unknown = sorted(str(r) for r in role_names if r not in ROLES)
    if unknown:
        raise SceneError(path, f"unknown OBJECT_TYPE {unknown}; expected one of {list(ROLES)}")
    row_role = np.asarray([ROLES.index(r) for r in role_names], dtype=np.int64)[role_codes]

    # tracks numbered by first appearance in time (ties: file order)
    order = np.argsort(step, kind="stable")
    first_codes, track_names = pd.factorize(frame["TRACK_ID"][order])
    track = np.empty(len(ts), dtype=np.int64)
    track[order] = first_codes
    num_tracks = len(track_names)

    track_role = np.full(num_tracks, -1, dtype=np.int64)
    track_role[track] = row_role
    mixed = np.flatnonzero(track_role[track] != row_role)
    if len(mixed):
        name = track_names[track[mixed[0]]]
        raise SceneError(path, f"track {str(name)!r} has several OBJECT_TYPEs")

    special = []
    for role in (_AGENT, _AV):
        found = np.flatnonzero(track_role == role)
        if len(found) == 0:
            raise SceneError(path, f"no {ROLES[role]} track")
        if len(found) > 1:
            ids = [str(track_names[i]) for i in found]
            raise SceneError(path, f"{len(found)} {ROLES[role]} tracks {ids}, expected one")
        special.append(int(found[0]))
    others = np.flatnonzero(track_role == _OTHERS)
    perm = np.concatenate([np.asarray(special, dtype=np.int64), others])
    rank = np.empty(num_tracks, dtype=np.int64)
    rank[perm] = np.arange(num_tracks)
    track = rank[track]

    cell = track * num_steps + step
    counts = np.bincount(cell, minlength=num_tracks * num_steps)
    if counts.max() > 1:
        first = int(np.argmax(counts))
        name = track_names[perm[first // num_steps]]
        raise SceneError(
            path,
            f"duplicate rows for track {str(name)!r} at timestamp {float(grid[first % num_steps])}"
            f" ({int((counts > 1).sum())} (timestamp, track) pairs)",
        )
    valid = (counts > 0).reshape(num_tracks, num_steps)
    for i in (0, 1):
        missing = np.flatnonzero(~valid[i])
        if len(missing):
            raise SceneError(
                path,
                f"{ROLES[i]} track {str(track_names[perm[i]])!r} is missing {len(missing)} "
                f"of {num_steps} timestamps (first missing step {missing[0]})",
            )
    positions = np.zeros((num_tracks, num_steps, 2), dtype=np.float64)
    positions[track, step, 0] = frame["X"]
    positions[track, step, 1] = frame["Y"]
    if float32:
        positions = positions.astype(np.float32).astype(np.float64)

    roles = track_role[perm]
    tracks = Tracks(
        ids=tuple(str(track_names[i]) for i in perm),
        object_types=tuple(_OBJECT_TYPE[int(r)] for r in roles),
        categories=np.asarray([_CATEGORY[int(r)] for r in roles], dtype=np.int8),
        positions=positions,
        valid=valid,
        roles=tuple(ROLES[int(r)] for r in roles),
    )
    return grid, tracks, city
