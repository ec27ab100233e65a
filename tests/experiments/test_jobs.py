"""Planning a table's jobs: typed requests, one id per result, sharing, data-root independence
(no training here)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from trajbench.engine.api import resolve_train
from trajbench.engine.requests import EvalRequest, TrainRequest
from trajbench.engine.runs import run_hash
from trajbench.experiments.jobs import DataSource, plan
from trajbench.experiments.specs import SCALES, load_table


@pytest.fixture(scope="module")
def data_root(synthetic_av1_root: Path) -> Path:
    return synthetic_av1_root


def _source(root: Path) -> DataSource:
    return DataSource("synthetic", root, {"map_radius": 30.0})


def test_plan_hashes_jobs_and_shares_them_between_rows(data_root, tmp_path):
    spec = load_table("ensemble")
    jobs = plan(spec, _source(data_root), SCALES["smoke"], tmp_path / "work")
    # the single-model, best / worst member and ensemble rows share the 5 seeds; the
    # constant-velocity floor is one evaluation
    assert len(jobs) == 6
    trained = [j for j in jobs if j.trains]
    assert sorted(j.seed for j in trained) == list(range(5))
    assert len({j.run_dir for j in jobs}) == 6
    again = plan(spec, _source(data_root), SCALES["smoke"], tmp_path / "work")
    assert [j.run_dir for j in again] == [j.run_dir for j in jobs]
    longer = plan(spec, _source(data_root), SCALES["smoke"].with_(epochs=7), tmp_path / "work")
    shared = {j.run_dir for j in longer} & {j.run_dir for j in jobs}
    assert shared == {j.run_dir for j in jobs if not j.trains}  # only the floor's evaluation


def test_a_jobs_id_is_its_run_id_and_names_its_folder(data_root, tmp_path):
    for job in plan(load_table("ablation"), _source(data_root), SCALES["smoke"], tmp_path):
        assert job.run_dir.name.endswith(f"-{job.id}")
        if job.trains:
            assert job.training is not None and job.training.out == job.run_dir
            assert run_hash(resolve_train(job.training, world_size=1)) == job.id
            assert job.evaluation.run == job.run_dir


def test_moving_the_data_root_keeps_every_id(data_root, tmp_path):
    moved = tmp_path / "elsewhere" / "copy"
    shutil.copytree(data_root, moved)
    spec, scale = load_table("ablation"), SCALES["smoke"]
    here = plan(spec, _source(data_root), scale, tmp_path / "work")
    there = plan(spec, _source(moved), scale, tmp_path / "work")
    assert [j.id for j in here] == [j.id for j in there]
    assert [j.run_dir for j in here] == [j.run_dir for j in there]
    # other data (one scene fewer) is another result
    fewer = DataSource("synthetic", data_root, {"map_radius": 30.0}, limit_val=1)
    assert not {j.id for j in plan(spec, fewer, scale, tmp_path / "work")} & \
        {j.id for j in here}


def test_parameter_free_rows_are_evaluated_once_without_training(data_root, tmp_path):
    jobs = plan(load_table("ablation"), _source(data_root), SCALES["smoke"], tmp_path, seeds=3)
    cv = [j for j in jobs if j.predictor == "constant_velocity"]
    assert len(cv) == 1 and not cv[0].trains and cv[0].training is None
    assert cv[0].evaluation.predictor == "constant_velocity" and cv[0].evaluation.run is None
    assert len(jobs) == 1 + 6 * 3


def test_the_requests_of_a_job(data_root, tmp_path):
    job = plan(load_table("tau"), _source(data_root), SCALES["smoke"], tmp_path,
               progress=False)[0]
    train = job.training
    assert isinstance(train, TrainRequest)
    assert (train.predictor, train.dataset, train.root) == ("dgfnet", "synthetic", data_root)
    assert train.overrides == {"tau": 7.0} and train.options == {"map_radius": 30.0}
    assert train.epochs == 6 and not train.progress
    # the reference warm-up shape compressed to 6 epochs
    assert train.lr_milestones == pytest.approx((0, 0.6, 4.2, 4.8))
    assert train.lr_values == (5e-5, 5e-4, 3e-4, 1e-4)
    assert train.cache == tmp_path / "cache"
    assert job.evaluation == EvalRequest(out=job.run_dir / "eval-val", split="val",
                                         run=job.run_dir, cache=tmp_path / "cache",
                                         progress=False)
    assert job.pending() == [train, job.evaluation]


def test_rows_with_the_same_resolved_config_share_a_job(data_root, tmp_path):
    source, scale = _source(data_root), SCALES["smoke"]
    tau5 = [j for j in plan(load_table("tau"), source, scale, tmp_path)
            if j.training is not None and j.training.overrides]
    default = plan(load_table("ablation"), source, scale, tmp_path)
    dgfnet = next(j for j in default if j.predictor == "dgfnet")
    assert dgfnet.run_dir in {j.run_dir for j in tau5}  # tau = 5 is the default config
    weights = plan(load_table("loss_weights"), source, scale, tmp_path)
    assert dgfnet.run_dir in {j.run_dir for j in weights}
