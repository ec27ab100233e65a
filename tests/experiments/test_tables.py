"""Result tables: means, standard deviations, differences to the paper, and the header."""

from __future__ import annotations

import json

import pytest

from trajbench.experiments.tables import (
    RowResult,
    TableResult,
    markdown_rows,
    to_markdown,
    write_table,
)


def _result(comparable: bool = False) -> TableResult:
    rows = [
        RowResult("DGFNet", "dgfnet", {"min_fde_k6": [1.0, 2.0]}, {"min_fde_k6": 0.892},
                  "paper table", learning=(9.0, 1.5)),
        RowResult("CV", "constant_velocity", {"min_fde_k6": [3.25]}),
        RowResult("Pending", "dgfnet_sff", status="pending (0/1 runs)"),
    ]
    header = {"dataset": "synthetic", "scale": "smoke", "data_note": "8 / 4 scenes",
              "comparable_with_paper": comparable}
    return TableResult("ablation", "Ablation", ["min_fde_k6"], rows, header)


def test_mean_std_and_difference():
    row = _result().rows[0]
    assert row.mean("min_fde_k6") == 1.5
    assert row.std("min_fde_k6") == pytest.approx(0.5 ** 0.5)  # sample std (ddof 1)
    cells = markdown_rows(_result())
    assert cells[0] == ["DGFNet", "1.500 ± 0.707", "0.892", "+0.608", "9.00 → 1.50", "done"]
    assert cells[1] == ["CV", "3.250", "-", "-", "-", "done"]
    assert cells[2] == ["Pending", "-", "-", "-", "-", "pending (0/1 runs)"]


def test_markdown_warns_unless_comparable():
    text = to_markdown(_result())
    assert "**Not comparable with the paper.**" in text and "`smoke`" in text
    assert "| DGFNet" in text and "paper table" in text
    assert "constant-velocity floor on minFDE6 (3.250): 1 of 1** (DGFNet)." in text
    assert "Not comparable" not in to_markdown(_result(comparable=True))


def test_write_table_json(tmp_path):
    md, js = write_table(_result(), tmp_path, "ablation-synthetic-smoke")
    data = json.loads(js.read_text())
    assert md.read_text().startswith("# Ablation")
    assert data["rows"][0]["mean"]["min_fde_k6"] == 1.5
    assert data["rows"][0]["difference"]["min_fde_k6"] == pytest.approx(0.608)
    assert data["rows"][2]["mean"]["min_fde_k6"] is None
