"""The committed `small` tables are what their committed run records give.

``leaderboards/runs/synthetic-small`` keeps every run behind the small tables without its
checkpoints (`leaderboards/runs/README.md`). Copied into a fresh workdir they are finished jobs:
``reproduce --aggregate`` there must give the committed table's numbers, intervals and verdicts
(the header's date, revision and machine are where it was aggregated, so they are not compared).
This fails when a change to aggregation or statistics moves a committed number: regenerate the
table then, from a committed tree."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from trajbench.experiments.reproduce import ReproduceSetup, reproduce
from trajbench.experiments.specs import SCALES

REPO = Path(__file__).resolve().parents[2]
RECORDS = REPO / "leaderboards" / "runs" / "synthetic-small"
RESULTS = REPO / "leaderboards" / "results"
#: table → (seeds the committed file was aggregated with, None: the spec's own, 5 for the
#: ensemble; relative tolerance). The ablation and hard-samples numbers are float64 statistics of
#: the records' per-scene values: 1e-9 (BLAS sums can differ in the last bits between CPU kinds).
#: The ensemble's are computed again at aggregation: K-means clusters in float64, but the modes
#: are merged in the stores' float32, whose sums can differ by ~1e-7 between SIMD widths; a
#: changed cluster moves a number by far more than 1e-5.
TABLES = {"ablation": (3, 1e-9), "ensemble": (None, 1e-5), "hard_samples": (3, 1e-9)}
#: per-table sections beside the rows (the ensemble's seed noise, knob study and submission
#: check; the hard-samples subsets), compared whole except where a workdir path is written
EXTRA_FIELDS = ("seed_noise", "pooled_candidates_min_fde", "knobs", "submission", "subset_sizes",
                "own_ranking")
#: entries that are not our numbers: the aggregating workdir's paths, and the submission file's
#: size in bytes (it depends on the HDF5 library's version)
UNCOMPARED_FIELDS = ("path", "root", "bytes")
ROW_FIELDS = ("label", "values", "mean", "std", "seeds", "learning", "interval", "vs_reference",
              "status", "no_verdict", "statistics_errors")


def _close(a, b, where: str, rel: float = 1e-9) -> None:
    """Equal structures; floats to `rel` relative (`TABLES`)."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert sorted(a) == sorted(b), where
        for key in a:
            _close(a[key], b[key], f"{where}.{key}", rel)
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{where}[{i}]", rel)
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=rel, abs=1e-12), where
    else:
        assert a == b, where


def _committed(table: str) -> dict:
    return json.loads((RESULTS / f"{table}-synthetic-small.json").read_text())


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("records")
    shutil.copytree(RECORDS, work / "runs")
    return work


@pytest.mark.slow
@pytest.mark.parametrize("table", sorted(TABLES))
def test_records_reaggregate_to_the_committed_table(table, workdir, tmp_path):
    committed = _committed(table)
    assert committed["header"]["precision"] == "fp32"
    # fp32 named explicitly: `auto` would plan bf16 ids on an AMX-BF16 CPU, which no record has
    seeds, rel = TABLES[table]
    setup = ReproduceSetup(scale=SCALES["small"], seeds=seeds, workdir=workdir,
                           results=tmp_path, progress=False, precision="fp32")
    _, _, js = reproduce(table, setup, aggregate_only=True)
    again = json.loads(js.read_text())
    assert again["header"]["runs"] == committed["header"]["runs"]
    assert again["header"]["training_revisions"] == committed["header"]["training_revisions"]
    assert again["reference"] == committed["reference"]
    _close(again["statistics"], committed["statistics"], "statistics", rel)
    assert [r["label"] for r in again["rows"]] == [r["label"] for r in committed["rows"]]
    for row, expected in zip(again["rows"], committed["rows"], strict=True):
        for key in ROW_FIELDS:
            _close(row.get(key), expected.get(key), f"{row['label']}.{key}", rel)
    assert sorted(set(again) - {"header"}) == sorted(set(committed) - {"header"})
    for key in EXTRA_FIELDS:
        if key in committed:
            _close(_uncompared_out(again[key]), _uncompared_out(committed[key]), key, rel)


def _uncompared_out(value):
    """`value` without the `UNCOMPARED_FIELDS` entries of its dicts, at any depth."""
    if isinstance(value, dict):
        return {k: _uncompared_out(v) for k, v in value.items() if k not in UNCOMPARED_FIELDS}
    if isinstance(value, list):
        return [_uncompared_out(v) for v in value]
    return value
