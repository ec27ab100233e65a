"""Table specs and the published registry."""

from __future__ import annotations

import re

import pytest

from trajbench.experiments.specs import SpecError, list_tables, load_published, load_table
from trajbench.registry import PREDICTORS

TABLES = ("ablation", "efficiency", "ensemble", "hard_samples", "loss_weights", "tau")


def test_every_table_spec_loads_and_refers_to_known_things():
    assert set(TABLES) <= set(list_tables())
    published = load_published()
    for name in TABLES:
        spec = load_table(name)
        for row in spec.rows:
            entry = PREDICTORS.get(row.predictor)
            entry.build(**row.overrides)  # every override is a real config field
            if row.published:
                assert row.published in published, (name, row.published)
                assert any(m in published[row.published] for m in spec.metrics)


def test_published_numbers_match_the_reference_appendix():
    published = load_published()
    assert published["ablation.dgfnet"]["brier_min_fde_k6"] == 1.492
    assert published["ablation.ffi_sff"]["min_fde_k6"] == 1.052
    assert published["tau.t3"]["min_ade_k6"] == 0.634
    assert published["ensemble.kmeans5"]["dac_k6"] == 0.9902
    assert published["hard_samples.dgfnet"]["min_fde_k6_top5pct"] == 3.51
    assert all("source" in e and "dataset" in e and "split" in e for e in published.values())


def test_ablation_rows_are_the_six_paper_rows_plus_the_floor():
    spec = load_table("ablation")
    assert [r.predictor for r in spec.rows] == [
        "constant_velocity", "dgfnet_scene_base", "dgfnet_agent_base", "dgfnet_sff",
        "dgfnet_ffi_sff", "dgfnet_dm_sff", "dgfnet",
    ]


def test_bad_specs_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\nmetrics = ["min_fde_k6"]\n')
    with pytest.raises(SpecError, match="bad.toml: missing required key 'rows'"):
        load_table(bad)
    bad.write_text('kind = "nope"\nmetrics = []\n[[rows]]\nlabel = "a"\npredictor = "dgfnet"\n')
    with pytest.raises(SpecError, match="kind 'nope'"):
        load_table(bad)
    with pytest.raises(SpecError, match="known tables"):
        load_table("no_such_table")


def test_every_table_declares_its_reference_row(tmp_path):
    expected = {"ablation": "DGFNet", "efficiency": "DGFNet", "ensemble": "DGFNet (single model)",
                "hard_samples": "DGFNet", "loss_weights": "alpha 0.7 / lambda 0.2 (default)",
                "tau": "tau = 5 (default)"}
    for name, label in expected.items():
        spec = load_table(name)
        assert spec.reference == label and spec.row(label)
    bad = tmp_path / "bad.toml"
    rows = ('[[rows]]\nlabel = "a"\npredictor = "dgfnet"\n'
            '[[rows]]\nlabel = "b"\npredictor = "lanegcn"\n')
    bad.write_text(f'reference = "zzz"\nmetrics = ["min_fde_k6"]\n{rows}')
    with pytest.raises(SpecError, match=r"bad.toml: reference 'zzz' must be one of the rows"):
        load_table(bad)
    # a hard-samples table cannot compare against the row whose own errors chose the subsets
    bad.write_text(f'kind = "hard_samples"\nrank_by = "b"\nreference = "b"\n'
                   f'metrics = ["min_fde_k6"]\n{rows}')
    with pytest.raises(SpecError, match=r"reference 'b' is the ranking row"):
        load_table(bad)


def test_the_ensemble_table_shows_members_floor_and_knobs():
    spec = load_table("ensemble")
    assert [(r.predictor, r.member, r.ensemble) for r in spec.rows] == [
        ("constant_velocity", None, False), ("dgfnet", None, False), ("dgfnet", "best", False),
        ("dgfnet", "worst", False), ("dgfnet", None, True)]
    assert spec.knobs is not None and spec.knobs.member_counts == (1, 2, 3, 5)
    assert spec.knobs.inits == ("kmeans++", "reference") and spec.knobs.seed == 0
    assert "Regression to the mean" in (load_table("hard_samples").caveat or "")


@pytest.mark.parametrize(("extra", "row", "message"), [
    ("", 'member = "median"', "member must be one of"),
    ('kind = "rows"', "ensemble = true", "belong to kind = \"ensemble\""),
    ('kind = "ensemble"\n[knobs]\ninits = ["random"]', "", "inits must be"),
    ('kind = "ensemble"\n[knobs]\nmember_counts = [0, 2]', "", "member_counts must be positive"),
    ('kind = "ensemble"\n[knobs]\nmembers = [2]', "", "unknown keys"),
    ('kind = "rows"\n[knobs]\nseed = 1', "", "[knobs] belongs to"),
])
def test_bad_ensemble_specs_name_the_file(tmp_path, extra, row, message):
    bad = tmp_path / "bad.toml"
    head, _, knobs = extra.partition("\n")
    kind = head if head.startswith("kind") else 'kind = "ensemble"'
    bad.write_text(f'{kind}\nmetrics = ["min_fde_k6"]\n[[rows]]\nlabel = "a"\n'
                   f'predictor = "dgfnet"\n{row}\n' + (knobs and f"{knobs}\n"))
    with pytest.raises(SpecError, match=f"bad.toml: .*{re.escape(message)}"):
        load_table(bad)
