"""Plots: scenes (real AV2 samples, synthetic AV1 with a drivable raster, synthetic AV2), training
curves of a real tiny run, and the params-vs-accuracy figure of an efficiency table; all
rendered headless to PNG and checked by their pixels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.image import imread

from trajbench.cli import main
from trajbench.datasets.synthetic import generate
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.experiments.tables import RowResult, TableResult, write_table
from trajbench.plots import (
    ScenarioNotFoundError,
    load_scenario,
    oracle_store,
    params_vs_accuracy,
    plot_curves,
    plot_efficiency_table,
    plot_scene,
    plot_val_comparison,
    read_run_log,
)
from trajbench.plots.curves import ema
from trajbench.registry import DATASETS
from trajbench.scene import TrackCategory

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FOCAL_RED = (0xD6, 0x27, 0x28)
FOCAL_ORANGE = (0xFF, 0x7F, 0x0E)
OTHER_CYAN = (0x17, 0xBE, 0xCF)
DRIVABLE_GREY = (0xE9, 0xE9, 0xE9)
AV2_SCENARIO = "0a09b183-3553-4c85-9a12-976409e4aeab"  # 1 focal + 3 scored tracks


def read_png(path: Path, min_width: int = 300, min_height: int = 300) -> np.ndarray:
    """Check `path` is a real, non-blank PNG; return its ``[H, W, 3]`` RGB pixels in 0..255."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert len(data) > 10_000, f"{path} is suspiciously small ({len(data)} bytes)"
    image = imread(path)
    assert image.ndim == 3 and image.shape[2] in (3, 4)
    assert image.shape[0] >= min_height and image.shape[1] >= min_width, image.shape
    rgb = np.round(image[..., :3] * 255).astype(int)
    assert rgb.std() > 10, f"{path} is blank"
    return rgb


def pixels(rgb: np.ndarray, colour: tuple[int, int, int], tol: int = 3) -> int:
    """Number of pixels of exactly (within `tol`) `colour`."""
    return int((np.abs(rgb - np.array(colour)).max(axis=-1) <= tol).sum())


# --- AV2: real samples ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def av2_cv(av2_root, tmp_path_factory) -> Path:
    """constant_velocity's store of the first 3 real AV2 val scenarios (60 steps)."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("av2cv") / "cv"
    assert main(["eval", "--predictor", "constant_velocity", "--dataset", "av2", "--root",
                 str(av2_root), "--split", "val", "--set", "future_steps=60", "--limit", "3",
                 "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def av2_scene(av2_root):
    return load_scenario(DATASETS.get("av2").build(), av2_root, "val", AV2_SCENARIO,
                         progress=False)


def test_oracle_store_is_the_ground_truth(av2_scene):
    store = oracle_store(av2_scene, "scored")
    t, obs = av2_scene.tracks, av2_scene.meta.observed_steps
    assert store.trajs.shape == (4, 1, 60, 2) and np.all(store.probs == 1.0)
    assert store.categories[0] == TrackCategory.FOCAL and store.provenance.predictor == \
        "ground truth"
    for r, tid in enumerate(store.track_ids):
        i = t.ids.index(tid)
        valid = t.valid[i, obs:]
        np.testing.assert_array_equal(store.trajs[r, 0][valid], t.positions[i, obs:][valid])
        assert np.all(np.isnan(store.trajs[r, 0][~valid]))


def test_av2_scene_two_stores_side_by_side(av2_scene, av2_cv, tmp_path):
    cv = PredictionStore.read(av2_cv / "predictions.parquet")
    out = plot_scene(av2_scene, [cv, oracle_store(av2_scene)], tmp_path / "av2.png")
    rgb = read_png(out, min_width=1000)
    assert rgb.shape[1] > 1.6 * rgb.shape[0]  # two panels side by side
    assert pixels(rgb, FOCAL_RED) > 100  # the focal history, in both panels
    assert pixels(rgb, FOCAL_ORANGE) > 100  # its predictions / endpoint markers
    assert pixels(rgb, OTHER_CYAN) > 100  # the scored tracks' predictions (legend: ~20)
    assert pixels(rgb, DRIVABLE_GREY) > 10_000  # AV2 drivable-area polygons


def test_tracks_focal_draws_no_other_predictions(av2_scene, av2_cv, tmp_path):
    cv = PredictionStore.read(av2_cv / "predictions.parquet")
    rgb = read_png(plot_scene(av2_scene, [cv], tmp_path / "focal.png", tracks="focal",
                              labels=["cv"]))
    assert pixels(rgb, FOCAL_ORANGE) > 100 and pixels(rgb, OTHER_CYAN) == 0


def test_store_without_the_scenario_is_named(av2_scene, av2_cv, av2_root, tmp_path, capsys):
    cv = PredictionStore.read(av2_cv / "predictions.parquet")
    other = cv.select([s for s in cv.scenarios() if s != AV2_SCENARIO])
    with pytest.raises(ScenarioNotFoundError, match=f"{AV2_SCENARIO}.*constant_velocity"):
        plot_scene(av2_scene, [other], tmp_path / "x.png")
    # the CLI names the store file before loading any scene
    assert main(["plot", "scene", "--predictions", str(av2_cv), "--dataset", "av2", "--root",
                 str(av2_root), "--scenario", "no-such-scenario", "--out",
                 str(tmp_path / "x.png"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "no-such-scenario" in err and "predictions.parquet" in err
    assert not (tmp_path / "x.png").exists()


def test_dataset_without_the_scenario_is_named(av2_root):
    with pytest.raises(ScenarioNotFoundError) as info:
        load_scenario(DATASETS.get("av2").build(), av2_root, "val", "no-such-scenario",
                      progress=False)
    text = str(info.value)
    assert "'no-such-scenario' not found in dataset av2" in text and "val" in text
    assert "scenario files" in text


def test_store_that_does_not_fit_the_scene(av2_scene, tmp_path):
    good = oracle_store(av2_scene, "focal")
    short = PredictionStore(good.scenario_ids, good.track_ids, good.categories,
                            good.trajs[:, :, :30].copy(), good.probs, good.provenance)
    with pytest.raises(ValueError, match="predicts 30 steps.*60 future steps"):
        plot_scene(av2_scene, [short], tmp_path / "x.png")
    ghost = PredictionStore(good.scenario_ids, np.array(["ghost-track"]), good.categories,
                            good.trajs, good.probs, good.provenance)
    with pytest.raises(ValueError, match=f"{AV2_SCENARIO} has no track.*ghost-track"):
        plot_scene(av2_scene, [ghost], tmp_path / "x.png")
    with pytest.raises(ValueError, match="ending in .png"):
        plot_scene(av2_scene, [good], tmp_path / "x.pdf")


def test_av2_test_split_has_no_ground_truth_panel(shared_data, tmp_path):
    root = shared_data / "av2"
    if not (root / "test").is_dir():
        pytest.skip(f"no AV2 test sample under {root}")
    adapter = DATASETS.get("av2").build()
    scene = adapter.load(adapter.scenario_files(root, "test")[0], "test")
    with pytest.raises(ValueError, match="no future steps"):
        oracle_store(scene)
    f = scene.focal_index
    last = scene.tracks.positions[f, -1]
    trajs = last + np.linspace(0, 30, 60)[None, None, :, None] * np.array([1.0, 0.0])
    store = PredictionStore([scene.meta.scenario_id], [scene.focal_id],
                            np.array([TrackCategory.FOCAL], np.int8), trajs,
                            np.ones((1, 1)), Provenance("av2", "test", "straight line"))
    rgb = read_png(plot_scene(scene, [store], tmp_path / "test.png"))
    assert pixels(rgb, FOCAL_RED) > 100 and pixels(rgb, FOCAL_ORANGE) > 50


# --- AV1 / AV2: synthetic data -------------------------------------------------------------


@pytest.fixture(scope="module")
def av1_synth(tmp_path_factory) -> tuple[Path, Path]:
    """3 synthetic AV1 val scenes (vector map + drivable raster) and constant_velocity's store."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("av1") / "data"
    generate("av1", root, 3, seed=5, split="val", progress=False)
    out = root.parent / "cv"
    assert main(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic", "--root",
                 str(root), "--option", "map_radius=30", "--split", "val", "--out", str(out),
                 "--no-progress"]) == 0
    return root, out


def test_av1_cli_scene_with_raster_and_ground_truth_panel(av1_synth, tmp_path, capsys):
    root, cv = av1_synth
    sid = PredictionStore.read(cv / "predictions.parquet").scenarios()[0]
    scene = load_scenario(DATASETS.get("synthetic").build(map_radius=30), root, "val", sid,
                          progress=False)
    assert scene.map.raster is not None and not scene.map.drivable_areas
    out = tmp_path / "av1.png"
    assert main(["plot", "scene", "--predictions", str(cv), str(cv), "--labels", "cv a", "cv b",
                 "--ground-truth", "--dataset", "synthetic", "--root", str(root), "--option",
                 "map_radius=30", "--scenario", sid, "--out", str(out), "--no-progress"]) == 0
    assert "3 panel(s)" in capsys.readouterr().out
    rgb = read_png(out, min_width=1500)
    assert rgb.shape[1] > 2.5 * rgb.shape[0]  # three panels in a row
    assert pixels(rgb, DRIVABLE_GREY) > 10_000  # the raster, sampled on the window
    assert pixels(rgb, FOCAL_RED) > 100 and pixels(rgb, FOCAL_ORANGE) > 100


def test_av1_unknown_scenario_names_the_dataset(av1_synth, tmp_path, capsys):
    root, _ = av1_synth
    assert main(["plot", "scene", "--ground-truth", "--dataset", "synthetic", "--root",
                 str(root), "--scenario", "999999", "--out", str(tmp_path / "x.png"),
                 "--split", "val", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "'999999' not found in dataset synthetic" in err and "3 scenario files" in err


def test_synthetic_av2_cli_and_radius(tmp_path):
    torch.set_num_threads(1)
    root = tmp_path / "data"
    generate("av2", root, 2, seed=3, split="val", progress=False)
    adapter = DATASETS.get("synthetic").build()
    scene = adapter.load(adapter.scenario_files(root, "val")[0], "val")
    store = oracle_store(scene)
    store.write(tmp_path / "gt.parquet")
    out = tmp_path / "wide.png"
    assert main(["plot", "scene", "--predictions", str(tmp_path / "gt.parquet"), "--dataset",
                 "synthetic", "--root", str(root), "--scenario", scene.meta.scenario_id,
                 "--radius", "150", "--out", str(out), "--no-progress"]) == 0
    wide = read_png(out)
    close = read_png(plot_scene(scene, [store], tmp_path / "close.png", radius=20))
    # the focal history covers a larger share of a 40 m window than of a 300 m one
    assert pixels(close, FOCAL_RED) > 2 * pixels(wide, FOCAL_RED) > 0


# --- training curves -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A real 2-epoch dgfnet_scene_base run on 8 / 4 synthetic AV1 scenes."""
    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("run")
    generate("av1", base / "data", 8, seed=0, split="train", progress=False)
    generate("av1", base / "data", 4, seed=0, split="val", progress=False)
    assert main(["train", "--predictor", "dgfnet_scene_base", "--dataset", "synthetic",
                 "--root", str(base / "data"), "--option", "map_radius=20", "--seed", "0",
                 "--epochs", "2", "--batch-size", "4", "--out", str(base / "run"),
                 "--no-progress", "--threads", "1"]) == 0
    return base / "run"


def test_read_run_log_of_a_real_run(run_dir):
    log = read_run_log(run_dir)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert [r["epoch"] for r in log.epochs] == [0, 1]
    assert len(log.steps) == 4 and [r["step"] for r in log.steps] == [0, 1, 2, 3]
    assert log.best_epoch == metrics["best_epoch"] and log.skipped == 0
    assert log.loss_terms()[0] == "loss" and "brier_min_fde_k6" in log.val_metrics()
    assert log.config["spec"]["predictor"] == "dgfnet_scene_base"


def test_plot_curves_of_a_real_run(run_dir, tmp_path, capsys):
    out = tmp_path / "curves.png"
    assert main(["plot", "curves", "--run", str(run_dir), "--out", str(out)]) == 0
    assert "4 steps, 2 epochs" in capsys.readouterr().out
    rgb = read_png(out, min_width=800, min_height=700)
    assert pixels(rgb, (0xD6, 0x27, 0x28)) > 20  # the best-epoch star (tab:red)
    with pytest.raises(ValueError, match="no validation metric.*'nope'"):
        plot_curves(run_dir, tmp_path / "x.png", metrics=["nope"])


def test_plot_compare_runs_against_a_floor(run_dir, tmp_path, capsys):
    other = tmp_path / "other"
    other.mkdir()
    (other / "log.jsonl").write_text("\n".join(json.dumps(r) for r in [
        {"kind": "step", "epoch": 0, "step": 0, "lr": 1e-3, "loss": 5.0},
        {"kind": "epoch", "epoch": 0, "lr": 1e-3, "steps": 1, "train_loss": 5.0,
         "val": {"min_fde_k6": 8.0}},
    ]) + "\n")
    out = tmp_path / "compare.png"
    argv = ["plot", "compare", "--run", f"Scene-Base={run_dir}", "--run", f"other={other}",
            "--floor", "2.5", "--out", str(out)]
    assert main(argv) == 0
    assert "2 run(s)" in capsys.readouterr().out
    rgb = read_png(out, min_width=800, min_height=450)
    assert pixels(rgb, (0, 0, 0), tol=10) > 200  # the dashed floor line
    assert pixels(rgb, (0x1F, 0x77, 0xB4)) > 20 and pixels(rgb, (0xFF, 0x7F, 0x0E)) > 20
    with pytest.raises(ValueError, match="no validation metric 'brier_min_fde_k6'"):
        plot_val_comparison([("other", other)], tmp_path / "x.png", metric="brier_min_fde_k6")
    assert main(["plot", "compare", "--run", str(run_dir), "--out", str(out)]) != 0
    assert "expected LABEL=RUN_DIR" in capsys.readouterr().err


def test_resumed_and_torn_log(tmp_path):
    lines = [
        {"kind": "step", "epoch": 0, "step": 0, "lr": 1e-3, "loss": 5.0},
        {"kind": "step", "epoch": 0, "step": 1, "lr": 1e-3, "loss": 4.0},
        {"kind": "epoch", "epoch": 0, "lr": 1e-3, "steps": 2, "train_loss": 4.5,
         "val": {"brier_min_fde_k6": 9.0, "min_fde_k6": 8.0}, "best_epoch": 0},
        {"kind": "step", "epoch": 1, "step": 2, "lr": 5e-4, "loss": 3.9},  # killed here
        {"kind": "step", "epoch": 1, "step": 2, "lr": 5e-4, "loss": 3.5},  # resumed
        {"kind": "step", "epoch": 1, "step": 3, "lr": 5e-4, "loss": 3.0},
        {"kind": "epoch", "epoch": 1, "lr": 5e-4, "steps": 2, "train_loss": 3.25,
         "best_epoch": 0},  # no validation this epoch
    ]
    text = "\n".join(json.dumps(r) for r in lines[:4]) + '\n{"kind": "st\n' + "\n".join(
        json.dumps(r) for r in lines[4:]) + "\n"
    (tmp_path / "log.jsonl").write_text(text)
    log = read_run_log(tmp_path)
    assert log.skipped == 1 and log.best_epoch == 0 and log.config == {}
    assert [r["loss"] for r in log.steps] == [5.0, 4.0, 3.5, 3.0]
    assert [r["epoch"] for r in log.epochs] == [0, 1]
    read_png(plot_curves(tmp_path, tmp_path / "c.png"), min_width=800)


def test_log_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no training log"):
        read_run_log(tmp_path)
    (tmp_path / "log.jsonl").write_text("garbage\n")
    with pytest.raises(ValueError, match="no step or epoch records"):
        read_run_log(tmp_path)


def test_ema():
    np.testing.assert_allclose(ema(np.full(5, 2.0), 0.9), 2.0)
    np.testing.assert_allclose(ema(np.array([1.0, 3.0]), 0.0), [1.0, 3.0])
    np.testing.assert_allclose(ema(np.array([0.0, 1.0]), 0.5), [0.0, 1.0 / 1.5])
    with pytest.raises(ValueError):
        ema(np.ones(2), 1.0)


# --- efficiency ----------------------------------------------------------------------------


def _efficiency_table(tmp_path: Path) -> Path:
    rows = [
        RowResult("DGFNet", "dgfnet", {"parameters": [4.2e6], "brier_min_fde_k6": [2.1, 2.3]},
                  {"parameters": 4.2e6, "brier_min_fde_k6": 1.74}),
        RowResult("CV", "constant_velocity", {"parameters": [0.0], "brier_min_fde_k6": [7.0]}),
        RowResult("LaneGCN", "lanegcn", {"parameters": [3.7e6], "brier_min_fde_k6": [2.5]}),
    ]
    result = TableResult("efficiency", "Efficiency", ["parameters", "brier_min_fde_k6"], rows,
                         {"dataset": "synthetic", "scale": "smoke"})
    _, js = write_table(result, tmp_path, "efficiency-synthetic-smoke")
    return js


def test_plot_efficiency_from_a_table(tmp_path, capsys):
    table = _efficiency_table(tmp_path)
    out = tmp_path / "eff.png"
    assert main(["plot", "efficiency", "--table", str(table), "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    rgb = read_png(out, min_width=600)
    assert pixels(rgb, (0x1F, 0x77, 0xB4)) > 20  # our points (tab:blue)
    assert pixels(rgb, (0xD6, 0x27, 0x28)) > 5  # the paper's hollow marker (tab:red)


def test_plot_efficiency_errors(tmp_path):
    bad = tmp_path / "ablation.json"
    bad.write_text(json.dumps({"table": "ablation", "metrics": ["min_fde_k6"], "rows": []}))
    with pytest.raises(ValueError, match="ablation.json.*no 'parameters' column"):
        plot_efficiency_table(bad, tmp_path / "x.png")
    table = _efficiency_table(tmp_path)
    with pytest.raises(ValueError, match="no finished row has both parameters and min_fde_k6"):
        plot_efficiency_table(table, tmp_path / "x.png", metric="min_fde_k6")


def test_params_vs_accuracy_keeps_its_signature(tmp_path):
    out = params_vs_accuracy(["a", "b"], [1e6, 2e6], [1.0, 0.9], tmp_path / "p.png",
                             published={"a": (1.1e6, 0.95)}, title="t")
    assert out == tmp_path / "p.png"
    read_png(out, min_width=600)
