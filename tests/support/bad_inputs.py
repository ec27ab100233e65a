"""A corpus of broken (and edge-case) scenario files, generated from one real sample.

`make_av2_corpus` writes ``ROOT/val/<name>/scenario_<name>.parquet`` (+ map JSON) for every
case in `AV2_CASES`; `make_av1_corpus` writes ``ROOT/val/data/<n>.csv``. Each bad case maps to
a phrase its error message must contain.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

#: bad AV2 case -> fragment of the expected error reason
AV2_CASES = {
    "truncated": "unreadable parquet",
    "wrong-schema": "lacks a required column",
    "missing-map": "missing map archive",
    "nan-positions": "NaN or inf position",
    "empty": "missing focal track",
    "zero-lanes": "no lane segments",
    "unknown-type": "unknown object type",
}
#: AV2 edge cases that must load
AV2_VALID_CASES = ("one-lane",)


def _write(out: Path, name: str, frame: pd.DataFrame | None, map_json: dict | None) -> Path:
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    parquet = folder / f"scenario_{name}.parquet"
    if frame is not None:
        frame.to_parquet(parquet, index=False)
    if map_json is not None:
        (folder / f"log_map_archive_{name}.json").write_text(json.dumps(map_json))
    return parquet


def make_av2_corpus(source_dir: Path, root: Path, split: str = "val") -> dict[str, Path]:
    """Write every AV2 case (bad and edge) under ``root/split``; return name -> parquet path."""
    parquet = next(Path(source_dir).glob("scenario_*.parquet"))
    map_path = next(Path(source_dir).glob("log_map_archive_*.json"))
    df = pd.read_parquet(parquet)
    map_json = json.loads(map_path.read_text())
    out = Path(root) / split
    paths: dict[str, Path] = {}

    good = _write(out, "truncated", df, map_json)
    data = good.read_bytes()
    good.write_bytes(data[: len(data) // 2])
    paths["truncated"] = good

    paths["wrong-schema"] = _write(out, "wrong-schema", df.rename(columns={"position_x": "px"}),
                                   map_json)
    paths["missing-map"] = _write(out, "missing-map", df, None)

    nan = df.copy()
    focal = nan["track_id"] == nan["focal_track_id"]
    nan.loc[focal & (nan["timestep"] == 10), "position_x"] = np.nan
    paths["nan-positions"] = _write(out, "nan-positions", nan, map_json)

    paths["empty"] = _write(out, "empty", df.iloc[:0], map_json)

    no_lanes = {**map_json, "lane_segments": {}}
    paths["zero-lanes"] = _write(out, "zero-lanes", df, no_lanes)

    first = next(iter(map_json["lane_segments"]))
    one = dict(map_json["lane_segments"][first])
    one.update(predecessors=[], successors=[], left_neighbor_id=None, right_neighbor_id=None)
    paths["one-lane"] = _write(out, "one-lane", df, {**map_json,
                                                     "lane_segments": {first: one}})

    odd = df.copy()
    odd.loc[odd["track_id"] != odd["focal_track_id"], "object_type"] = "hovercraft"
    paths["unknown-type"] = _write(out, "unknown-type", odd, map_json)
    return paths


def make_av1_corpus(source_csv: Path, root: Path, split: str = "val") -> dict[str, Path]:
    """AV1 cases: a CSV without its Y column, and the untouched CSV as a control."""
    out = Path(root) / split / "data"
    out.mkdir(parents=True, exist_ok=True)
    df = pd.read_csv(source_csv)
    paths = {"missing-column": out / "900001.csv", "good": out / "900002.csv"}
    df.drop(columns=["Y"]).to_csv(paths["missing-column"], index=False)
    shutil.copy(source_csv, paths["good"])
    return paths
