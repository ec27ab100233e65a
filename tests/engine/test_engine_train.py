"""Single-process training end to end: outputs, best epoch, skip, determinism, load_model,
refusals."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest
import torch
from conftest import SMALL_DGFNET, train_args

from trajbench.cli import main
from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.engine import find_run, is_done, load_model, make_spec, run_hash, train_run
from trajbench.engine.runs import RunMismatchError, RunSpec, load_checkpoint, read_config


def _lines(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]


def _spec(root: Path, **kw) -> RunSpec:
    base = dict(seed=0, options={"map_dir": str(root / "map_files"), "map_radius": 30},
                overrides=SMALL_DGFNET, epochs=3, batch_size=2)
    base.update(kw)
    return make_spec(kw.pop("predictor", "dgfnet"), "av1", root,
                     **{k: v for k, v in base.items() if k != "predictor"})


def test_training_run_writes_every_output(reference_run: Path):
    for name in ("config.json", "log.jsonl", "last.pt", "best.pt", "metrics.json", "DONE",
                 "val_last.json", "val_best.json", "epoch_001.pt", "epoch_002.pt"):
        assert (reference_run / name).is_file(), name
    assert is_done(reference_run)
    config = read_config(reference_run)
    spec = RunSpec.from_dict(config["spec"])
    assert config["run_id"] == run_hash(spec) == (reference_run / "DONE").read_text().strip()
    assert spec.lr["milestones"] == [0, 5, 35, 40] and spec.mirror == "fixed"
    assert spec.predictor_config["d_embed"] == 16 and spec.feature_config["layout"] == "av1"

    lines = _lines(reference_run)
    steps = [x for x in lines if x["kind"] == "step"]
    epochs = [x for x in lines if x["kind"] == "epoch"]
    assert [x["step"] for x in steps] == list(range(12))  # 8 scenes / batch 2 x 3 epochs
    assert [x["epoch"] for x in epochs] == [0, 1, 2]
    assert all(math.isfinite(x["loss"]) and "reg_loss" in x and "lr" in x for x in steps)
    assert [x["lr"] for x in epochs] == pytest.approx([5e-5, 1.4e-4, 2.3e-4])
    assert all(x["val"]["n"] == 4 and math.isfinite(x["val"]["loss"]) for x in epochs)

    metrics = json.loads((reference_run / "metrics.json").read_text())
    briers = [h["val"]["brier_min_fde_k6"] for h in metrics["history"]]
    assert metrics["best_epoch"] == briers.index(min(briers))
    assert metrics["best"]["brier_min_fde_k6"] == min(briers)
    assert metrics["final_epoch"] == 2 and metrics["final"] == metrics["history"][-1]["val"]
    # the machine that trained it (every epoch's log names it; the history leaves it out)
    from trajbench.precision import machine_description

    assert metrics["hardware"] == [machine_description()]
    assert all(x["hardware"] == machine_description() for x in epochs)
    assert all("hardware" not in h for h in metrics["history"])
    assert set(json.loads((reference_run / "val_last.json").read_text())) == {"1", "2", "3", "4"}
    best = load_checkpoint(reference_run / "best.pt")
    assert best["epoch"] == metrics["best_epoch"] + 1
    found = find_run(reference_run.parent, spec)  # the resume test's run has the same id
    assert found is not None and is_done(found) and read_config(found)["run_id"] == run_hash(spec)
    assert find_run(reference_run.parent, "0" * 16) is None


def test_rerunning_a_finished_run_does_nothing(reference_run: Path, engine_data, workdir,
                                               capsys):
    before = (reference_run / "last.pt").stat().st_mtime_ns
    t0 = time.perf_counter()
    assert main(train_args(engine_data, workdir, "ref")) == 0
    assert time.perf_counter() - t0 < 5
    assert "already finished" in capsys.readouterr().out
    assert (reference_run / "last.pt").stat().st_mtime_ns == before


def test_same_command_twice_gives_identical_metrics(reference_run: Path, engine_data, workdir):
    assert main(train_args(engine_data, workdir, "again")) == 0
    a = json.loads((reference_run / "metrics.json").read_text())
    b = json.loads((workdir / "again" / "metrics.json").read_text())
    for key in ("run_id", "best_epoch", "best", "final", "history"):
        assert a[key] == b[key], key


def test_load_model_round_trip(engine_data, workdir, tmp_path):
    spec = _spec(engine_data, epochs=1)
    result = train_run(spec, tmp_path / "run", workdir=workdir, threads=1, progress=False)
    model, info = load_model(tmp_path / "run", "last")
    assert not model.training and info.run_id == result.run_id and info.epoch == 1
    cache = next((workdir / "cache").glob("av1-val-*"))
    batch = collate_scenes([SceneDataset(cache)[i] for i in range(4)])
    with torch.no_grad():
        a, b = result.model(batch), model(batch)
    assert torch.equal(a.trajs, b.trajs) and torch.equal(a.probs, b.probs)
    best_model, best_info = load_model(tmp_path / "run")  # default: best
    assert best_info.checkpoint.name == "best.pt" and best_info.metrics["best_epoch"] == 0
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=True)  # plain types only
    assert set(state) >= {"model", "optimizer", "epoch", "best", "rng", "history"}


def test_wrong_run_dir_is_refused_unless_forced(reference_run: Path, engine_data, workdir):
    other = _spec(engine_data, seed=1)
    with pytest.raises(RunMismatchError, match=r"seed.*--force"):
        train_run(other, reference_run, workdir=workdir, progress=False)
    assert main(train_args(engine_data, workdir, "ref", seed=1)) == 2  # CLI: error, exit 2


def test_force_discards_a_different_run(engine_data, workdir, tmp_path):
    run = tmp_path / "run"
    train_run(_spec(engine_data, epochs=1), run, workdir=workdir, threads=1, progress=False)
    result = train_run(_spec(engine_data, epochs=1, seed=5), run, workdir=workdir, threads=1,
                   progress=False, force=True)
    assert read_config(run)["run_id"] == result.run_id and not result.skipped


def test_root_is_not_part_of_the_run_id(engine_data, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(engine_data, copy)
    a, b = _spec(engine_data), _spec(copy)
    assert a.root != b.root and run_hash(a) == run_hash(b)
    (copy / "val" / "data" / "1.csv").write_text("x")
    assert run_hash(_spec(copy)) != run_hash(a)  # the data enter through name + size


def test_constant_velocity_is_refused(engine_data, workdir, capsys):
    with pytest.raises(ValueError, match="no trainable parameters"):
        make_spec("constant_velocity", "av1", engine_data, seed=0,
                  options={"map_dir": str(engine_data / "map_files")})
    args = ["train", "--predictor", "constant_velocity", "--dataset", "av1", "--root",
            str(engine_data), "--seed", "0", "--out", str(workdir / "cv")]
    assert main(args) == 2
    assert "no trainable parameters" in capsys.readouterr().err
    assert not (workdir / "cv").exists()


def test_layout_mismatch_is_refused_with_the_sizes_to_set(engine_data):
    from trajbench.predictors.dgfnet.config import LAYOUT_SIZES

    with pytest.raises(ValueError, match="needs the av2 layout") as err:
        _spec(engine_data, overrides=dict(LAYOUT_SIZES["av2"]))
    assert "for av1 data give it these sizes: --set in_actor=3 --set in_lane=10" in str(err.value)


def test_unknown_predictor_option_is_refused(engine_data):
    with pytest.raises(ValueError, match="--set no_such_field: unknown key; valid keys: "):
        _spec(engine_data, overrides={"no_such_field": 1})
    with pytest.raises(ValueError, match="--set tau='abc': expected float, got str"):
        _spec(engine_data, overrides={"tau": "abc"})
