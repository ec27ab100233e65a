"""Table specs, the published registry, and planning jobs (no training here)."""

from __future__ import annotations

from pathlib import Path

import pytest

from trajbench.experiments.specs import (
    SCALES,
    DataSource,
    SpecError,
    eval_argv,
    list_tables,
    load_published,
    load_table,
    plan,
    train_argv,
)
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


def _source(tmp_path: Path) -> DataSource:
    return DataSource("synthetic", tmp_path / "data", {"map_radius": 30.0})


def test_plan_hashes_jobs_and_shares_them_between_rows(tmp_path):
    spec = load_table("ensemble")
    jobs = plan(spec, _source(tmp_path), SCALES["smoke"], tmp_path / "work")
    assert len(jobs) == 5  # the single-model and the ensemble rows share the 5 seeds
    assert sorted(j.seed for j in jobs) == list(range(5))
    assert len({j.run_dir for j in jobs}) == 5
    again = plan(spec, _source(tmp_path), SCALES["smoke"], tmp_path / "work")
    assert [j.run_dir for j in again] == [j.run_dir for j in jobs]
    longer = plan(spec, _source(tmp_path), SCALES["smoke"].with_(epochs=7), tmp_path / "work")
    assert not {j.run_dir for j in longer} & {j.run_dir for j in jobs}


def test_parameter_free_rows_are_evaluated_once_without_training(tmp_path):
    jobs = plan(load_table("ablation"), _source(tmp_path), SCALES["smoke"], tmp_path, seeds=3)
    cv = [j for j in jobs if j.predictor == "constant_velocity"]
    assert len(cv) == 1 and not cv[0].trains
    assert len(jobs) == 1 + 6 * 3


def test_commands_of_a_job(tmp_path):
    spec = load_table("tau")
    source = _source(tmp_path)
    job = plan(spec, source, SCALES["smoke"], tmp_path)[0]
    argv = train_argv(job, source, SCALES["smoke"], progress=False)
    assert argv[:3] == ["train", "--predictor", "dgfnet"]
    assert argv[argv.index("--set"):argv.index("--set") + 2] == ["--set", "tau=7.0"]
    assert argv[argv.index("--option"):][:2] == ["--option", "map_radius=30.0"]
    assert "--no-progress" in argv and argv[argv.index("--epochs") + 1] == "6"
    ev = eval_argv(job, source, "val", progress=True)
    assert ev == ["eval", "--run", str(job.run_dir), "--split", "val", "--out",
                  str(job.eval_dir), "--cache", str(tmp_path / "cache")]
    assert argv[argv.index("--cache") + 1] == str(tmp_path / "cache")


def test_rows_with_the_same_resolved_config_share_a_job(tmp_path):
    source, scale = _source(tmp_path), SCALES["smoke"]
    tau5 = [j for j in plan(load_table("tau"), source, scale, tmp_path) if j.overrides]
    default = plan(load_table("ablation"), source, scale, tmp_path)
    dgfnet = next(j for j in default if j.predictor == "dgfnet")
    assert dgfnet.run_dir in {j.run_dir for j in tau5}  # tau = 5 is the default config
    weights = plan(load_table("loss_weights"), source, scale, tmp_path)
    assert dgfnet.run_dir in {j.run_dir for j in weights}
