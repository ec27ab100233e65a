"""Table statistics: every row's interval, Δ vs the reference row with verdicts, the lines under
the table, and what the JSON keeps (trajbench.experiments.verdicts)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trajbench.evaluation.statistics import (
    Bootstrap,
    Interval,
    ScenarioValues,
    compare_rows,
    row_interval,
)
from trajbench.experiments.tables import RowResult, TableResult, to_markdown, write_table
from trajbench.experiments.verdicts import add_statistics, holm_line, pooled_seed_std

SCENES = np.array([f"s{i:03d}" for i in range(120)])


def _row(label: str, predictor: str, offset: float, seeds: int, rng: np.random.Generator,
         published: float | None = None, trained: bool = True) -> RowResult:
    """A row whose per-scene minFDE6 is a shared scene difficulty plus `offset`, a per-seed
    shift (std 0.05) and per-scene noise."""
    row = RowResult(label, predictor, published={"min_fde_k6": published} if published else {},
                    trained=trained)
    difficulty = np.random.default_rng(7).gamma(2.0, 1.0, len(SCENES))
    for seed in range(seeds):
        values = difficulty + offset + rng.normal(0, 0.05) + rng.normal(0, 0.3, len(SCENES))
        sample = ScenarioValues.of_means(SCENES, values)
        row.add_sample("min_fde_k6", seed, sample.value, sample)
    return row


def _table(seeds: int = 3, comparable: bool = False) -> TableResult:
    rng = np.random.default_rng(0)
    rows = [
        _row("Constant velocity (floor)", "constant_velocity", 2.0, 1, rng, trained=False),
        _row("Worse", "dgfnet_scene_base", 0.5, seeds, rng),
        _row("Close", "dgfnet_sff", 0.005, seeds, rng),
        _row("DGFNet", "dgfnet", 0.0, seeds, rng, published=2.0),
        RowResult("Pending", "dgfnet_ffi_sff", status="pending (0/3 runs)"),
    ]
    header = {"dataset": "synthetic", "scale": "small", "seeds": seeds,
              "comparable_with_paper": comparable}
    return TableResult("ablation", "Ablation", ["min_fde_k6"], rows, header)


def test_every_row_gets_the_interval_and_verdict_the_statistics_module_gives():
    table = _table()
    add_statistics(table, "DGFNet", resamples=2000, seed=3)
    rows = {r.label: r for r in table.rows}
    boot = Bootstrap(len(SCENES), 2000, 3)
    ref = rows["DGFNet"].samples["min_fde_k6"]
    for label in ("Constant velocity (floor)", "Worse", "Close"):
        # a parameter-free one-seed row borrows no seed spread: it has no seed noise
        expected = compare_rows(rows[label].samples["min_fde_k6"], ref, boot,
                                borrow_seed_spread=rows[label].trained)
        assert rows[label].vs_reference["min_fde_k6"] == expected
        assert expected.estimate == pytest.approx(rows[label].mean("min_fde_k6")
                                                  - rows["DGFNet"].mean("min_fde_k6"), abs=1e-12)
        assert rows[label].intervals["min_fde_k6"] == row_interval(
            rows[label].samples["min_fde_k6"], boot)
    assert rows["Worse"].vs_reference["min_fde_k6"].verdict == "worse"
    assert rows["Constant velocity (floor)"].vs_reference["min_fde_k6"].verdict == "worse"
    assert rows["Close"].vs_reference["min_fde_k6"].verdict == "not resolved"
    assert rows["Close"].vs_reference["min_fde_k6"].sources == "seeds and scenarios"
    assert rows["Close"].vs_reference["min_fde_k6"].paired  # same seeds 0, 1, 2
    assert not rows["Constant velocity (floor)"].vs_reference["min_fde_k6"].paired
    assert "min_fde_k6" not in rows["DGFNet"].vs_reference
    assert rows["Pending"].vs_reference == {} and rows["Pending"].intervals == {}


def test_markdown_has_the_reference_column_and_the_lines_under_the_table():
    table = _table()
    add_statistics(table, "DGFNet", resamples=2000, seed=3)
    text = to_markdown(table)
    assert "minFDE6 Δ vs DGFNet (95 % CI)" in text
    worse = table.rows[1].vs_reference["min_fde_k6"]
    assert worse.describe() in text and worse.describe().endswith(" worse")
    assert "| reference " in text
    assert "(n=1)" not in text  # the parameter-free floor has no seeds to count
    std = pooled_seed_std(table.rows[1:4], "min_fde_k6")
    assert std is not None and std[1] == 3
    assert f"minFDE6 {std[0]:.3f}" in text  # the pooled seed spread
    assert "**Minimum detectable difference** against DGFNet" in text
    assert "**minFDE6 against DGFNet: 2 of 3 rows resolved**" in text
    assert "2,000 resamples, seed 3" in text
    assert "mean ± sample std (ddof 1)" in text
    assert "experiments at 3 seed(s) per row and these scenes" in text


def test_an_incomplete_table_states_the_seeds_its_rows_have():
    """Rows trained on 2 of the header's 3 seeds: the MDD line says what the rows have."""
    rng = np.random.default_rng(0)
    table = _table()
    table.rows[1] = _row("Worse", "dgfnet_scene_base", 0.5, 2, rng)
    add_statistics(table, "DGFNet", resamples=500)
    text = to_markdown(table)
    assert "at 2-3 seeds per row (as each row's cells say) and these scenes" in text
    assert "(n=2)" in text


def test_one_seed_per_row_says_the_intervals_cover_scenario_noise_only():
    table = _table(seeds=1)
    add_statistics(table, "DGFNet", resamples=500)
    text = to_markdown(table)
    assert "**Seed spread: not measured** (one seed per row)" in text
    close = table.rows[2].vs_reference["min_fde_k6"]
    assert close.sources == "scenarios" and close.seeds_to_resolve is None


def test_unresolved_gaps_get_the_seeds_that_would_resolve_them():
    """A 0.2 m gap under a seed spread of 0.3 m and little scene noise: 3 seeds cannot resolve
    it, more can; the estimate is in the lines under the table."""
    rng = np.random.default_rng(11)
    base = np.random.default_rng(7).gamma(2.0, 1.0, len(SCENES))
    rows = []
    for label, offset in (("Close", 0.2), ("DGFNet", 0.0)):
        row = RowResult(label, "dgfnet")
        for seed, shift in enumerate((0.3, -0.3, 0.05)):
            sample = ScenarioValues.of_means(SCENES, base + offset + shift * (label == "Close")
                                             + rng.normal(0, 0.01, len(SCENES)))
            row.add_sample("min_fde_k6", seed, sample.value, sample)
        rows.append(row)
    table = TableResult("t", "T", ["min_fde_k6"], rows,
                        {"seeds": 3, "dataset": "synthetic", "scale": "small"})
    add_statistics(table, "DGFNet", resamples=2000)
    close = table.rows[0].vs_reference["min_fde_k6"]
    assert close.verdict == "not resolved" and close.sources == "seeds and scenarios"
    assert close.seeds_to_resolve is not None and close.seeds_to_resolve > 3
    assert f"Close on minFDE6 ({close.estimate:+.3f}): about {close.seeds_to_resolve} seeds " \
        "per row" in to_markdown(table)


def test_conditional_rows_are_compared_on_the_scenes_only():
    table = _table()
    ensemble = table.rows[1]
    ensemble.conditional = True
    add_statistics(table, "DGFNet", resamples=1000)
    assert ensemble.vs_reference["min_fde_k6"].sources == "scenarios"
    assert ensemble.intervals["min_fde_k6"].sources == "scenarios"


def test_json_keeps_intervals_resamples_and_seed(tmp_path):
    table = _table()
    add_statistics(table, "DGFNet", resamples=1000, seed=5)
    _, js = write_table(table, tmp_path, "t")
    data = json.loads(js.read_text())
    assert data["reference"] == "DGFNet"
    assert data["statistics"]["resamples"] == 1000 and data["statistics"]["rng_seed"] == 5
    row = data["rows"][1]
    assert row["std_ddof"] == 1 and row["seeds"]["min_fde_k6"] == [0, 1, 2]
    assert row["vs_reference"]["min_fde_k6"]["verdict"] == "worse"
    assert row["vs_reference"]["min_fde_k6"]["resamples"] == 1000
    assert row["interval"]["min_fde_k6"]["low"] < row["mean"]["min_fde_k6"]
    assert "samples" not in row
    summary = row["seed_summary"]["min_fde_k6"]  # n, mean, ddof-1 std and the t-interval
    values = np.array(row["values"]["min_fde_k6"])
    assert summary["n"] == 3 and summary["std"] == pytest.approx(values.std(ddof=1))
    half = 4.302652729911275 * values.std(ddof=1) / np.sqrt(3)  # t(0.975, 2 df)
    assert summary["low"] == pytest.approx(values.mean() - half)


def test_holm_line_and_json_cover_every_verdict_of_the_table(tmp_path):
    """Three verdicts (floor, Worse, Close against DGFNet): the two resolved ones have small
    enough p-values to stay resolved after Holm's correction over the 3."""
    table = _table()
    add_statistics(table, "DGFNet", resamples=2000, seed=3)
    text = to_markdown(table)
    assert ("**Many comparisons** (Holm's correction over the table's 3 verdicts, "
            "family-wise 5 %; at 5 % each, about 0.2 of 3 verdicts would be resolved by "
            "chance") in text
    assert ("2 of the 2 resolved verdicts stay resolved (Constant velocity (floor) minFDE6, "
            "Worse minFDE6).") in text
    _, js = write_table(table, tmp_path, "t")
    many = json.loads(js.read_text())["statistics"]["many_comparisons"]
    assert many["family"] == 3 and many["family_level"] == 0.95
    p = [table.rows[i].vs_reference["min_fde_k6"].p_value for i in (0, 1, 2)]
    assert all(x is not None for x in p) and max(p[:2]) < 0.05 / 2 and p[2] > 0.5
    assert many["verdicts"]["Worse"]["min_fde_k6"] == {
        "verdict": "worse", "p_value": p[1], "holm_p_value": pytest.approx(2 * p[1]),
        "stays_resolved": True}
    close = many["verdicts"]["Close"]["min_fde_k6"]
    assert close["verdict"] == "not resolved" and not close["stays_resolved"]


def test_holm_line_names_verdicts_resolved_only_without_the_correction():
    def interval(low: float, high: float, p: float) -> Interval:
        return Interval((low + high) / 2, low, high, 0.95, "seeds and scenarios", (3, 3), 256,
                        10_000, 0, p_value=p)

    family = [(RowResult("A", "dgfnet_sff"), "min_fde_k6", interval(0.1, 0.4, 0.001)),
              (RowResult("B", "dgfnet_dm_sff"), "min_fde_k6", interval(0.01, 0.3, 0.03)),
              (RowResult("C", "dgfnet_ffi_sff"), "min_ade_k6", interval(-0.2, 0.1, 0.5))]
    # adjusted: 0.001 x 3 = 0.003 stays; 0.03 x 2 = 0.06 does not
    assert holm_line(family, 0.95).endswith(
        "1 of the 2 resolved verdicts stay resolved (A minFDE6); resolved on their own but "
        "not after the correction: B minFDE6.")
    none = [(RowResult("C", "dgfnet"), "min_fde_k6", interval(-0.2, 0.1, 0.5))]
    assert holm_line(none, 0.95).endswith("no verdict is resolved, so the correction "
                                           "changes nothing.")


def test_paper_scale_rows_say_whether_the_published_number_is_inside_their_spread():
    """At paper scale: the published number against the prediction interval of one run of
    ours (seed spread, mean ± t s sqrt(1 + 1/n))."""
    for published, word in ((None, "consistent with the paper"), (50.0, "differs from the paper")):
        table = _table(comparable=True)
        dgfnet = table.rows[3]
        dgfnet.published = {"min_fde_k6": published or dgfnet.mean("min_fde_k6")}
        add_statistics(table, "DGFNet", resamples=500)
        assert f"DGFNet minFDE6 {word}" in to_markdown(table)
    one = _table(seeds=1, comparable=True)
    add_statistics(one, "DGFNet", resamples=500)
    assert "DGFNet minFDE6 not checkable with one seed (2.000)" in to_markdown(one)


def test_rows_without_a_verdict_or_with_an_error_say_why():
    table = _table()
    table.rows[1].no_verdict["min_fde_k6"] = "the best seed on this split"
    table.rows[2].add_sample("min_fde_k6", 9, 1.0, "x.json: the per-scenario values of "
                             "min_fde_k6 give 1.0, the overall number is 2.0")
    add_statistics(table, "DGFNet", resamples=500)
    text = to_markdown(table)
    assert "no verdict (the best seed on this split)" in text
    assert "min_fde_k6" not in table.rows[1].vs_reference
    assert "**Not compared** (the number stands; its interval could not be computed): Close " \
        "minFDE6: x.json: the per-scenario values" in text


def test_no_reference_row_gives_own_intervals_only():
    table = _table()
    add_statistics(table, "Pending", resamples=500)  # a row without finished runs
    assert table.reference is None
    assert all(r.vs_reference == {} for r in table.rows)
    assert table.rows[3].intervals["min_fde_k6"].estimate == pytest.approx(
        table.rows[3].mean("min_fde_k6"))
