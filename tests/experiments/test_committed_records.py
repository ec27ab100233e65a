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
#: table → seeds the committed file was aggregated with
TABLES = {"ablation": 3}
ROW_FIELDS = ("label", "values", "mean", "std", "seeds", "learning", "interval", "vs_reference",
              "status", "no_verdict", "statistics_errors")


def _close(a, b, where: str) -> None:
    """Equal structures; floats to 1e-9 relative (the bootstrap's BLAS sums can differ in the
    last bits between CPU kinds and thread counts)."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert sorted(a) == sorted(b), where
        for key in a:
            _close(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), where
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
    setup = ReproduceSetup(scale=SCALES["small"], seeds=TABLES[table], workdir=workdir,
                           results=tmp_path, progress=False, precision="fp32")
    _, _, js = reproduce(table, setup, aggregate_only=True)
    again = json.loads(js.read_text())
    assert again["header"]["runs"] == committed["header"]["runs"]
    assert again["header"]["training_revisions"] == committed["header"]["training_revisions"]
    assert again["reference"] == committed["reference"]
    _close(again["statistics"], committed["statistics"], "statistics")
    assert [r["label"] for r in again["rows"]] == [r["label"] for r in committed["rows"]]
    for row, expected in zip(again["rows"], committed["rows"], strict=True):
        for key in ROW_FIELDS:
            _close(row.get(key), expected.get(key), f"{row['label']}.{key}")
