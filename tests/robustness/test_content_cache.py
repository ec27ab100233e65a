"""A changed scenario file is never served from the old feature cache (issue 23, item 1): the
cache keys each shard on its files' sizes and modification times, so editing one AV1 CSV
between two ``eval --cache C`` runs gives the number a fresh cache gives, and the summary names
the changed file. AV2's map JSON beside a scenario counts as its input too."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from trajbench.cli import main
from trajbench.data.cache import read_shard_metadata, shard_path
from trajbench.data.preprocess import preprocess
from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter


def _eval(root: Path, out: Path, cache: Path) -> float:
    code = main(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic",
                 "--root", str(root), "--option", "map_radius=20", "--split", "val",
                 "--out", str(out), "--cache", str(cache), "--device", "cpu", "--no-progress"])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    return metrics["metrics"]["min_fde_k6"]


def _speed_up_the_focal_history(csv: Path) -> None:
    """The focal agent's observed track stretched along x (its last velocity changes, so a
    constant-velocity forecast moves); the future is left as it was."""
    frame = pd.read_csv(csv)
    times = sorted(frame["TIMESTAMP"].unique())[:20]
    rows = (frame["OBJECT_TYPE"] == "AGENT") & frame["TIMESTAMP"].isin(times)
    step = frame.loc[rows, "TIMESTAMP"].map({t: i for i, t in enumerate(times)})
    frame.loc[rows, "X"] = frame.loc[rows, "X"] - 0.8 * (19 - step)
    frame.to_csv(csv, index=False)


def test_an_edited_csv_is_preprocessed_again(tmp_path, capsys):
    root = tmp_path / "data"
    generate("av1", root, 3, seed=2, split="val", progress=False)
    cache = tmp_path / "cache"
    before = _eval(root, tmp_path / "before", cache)
    csv = sorted((root / "val" / "data").glob("*.csv"))[1]
    _speed_up_the_focal_history(csv)
    capsys.readouterr()
    again = _eval(root, tmp_path / "again", cache)
    out = capsys.readouterr().out
    fresh = _eval(root, tmp_path / "fresh", tmp_path / "fresh-cache")
    assert again == pytest.approx(fresh, abs=1e-12) and abs(again - before) > 1e-3
    assert "inputs changed since the cache was written, their shards rebuilt: 1 file(s): " \
        f"{csv.name}" in out, out


def test_av2_scenarios_are_keyed_on_their_map_too(tmp_path):
    root = tmp_path / "data"
    generate("av2", root, 2, seed=1, split="val", progress=False)
    parquet = sorted((root / "val").glob("*/scenario_*.parquet"))[0]
    inputs = Av2Adapter().input_files(parquet)
    assert inputs == SyntheticAdapter().input_files(parquet)
    assert inputs[1].name.startswith("log_map_archive_") and inputs[1].is_file()
    first = preprocess(SyntheticAdapter(), root, "val", tmp_path / "cache", shard_size=1,
                       progress=False)
    assert first.written_shards == 2 and not first.changed
    meta = read_shard_metadata(shard_path(first.cache_dir, 0))
    assert meta is not None and len(meta["stamps"]) == 1 and "|" in meta["stamps"][0]
    inputs[1].write_text(inputs[1].read_text() + "\n")  # the map changes, the parquet not
    second = preprocess(SyntheticAdapter(), root, "val", tmp_path / "cache", shard_size=1,
                        progress=False)
    assert (second.written_shards, second.resumed_shards) == (1, 1)
    assert second.changed == [str(parquet)]
    third = preprocess(SyntheticAdapter(), root, "val", tmp_path / "cache", shard_size=1,
                       progress=False)
    assert (third.written_shards, third.resumed_shards, third.changed) == (0, 2, [])
