"""``trajbench closed-loop``: real AV2 samples with constant_velocity, log replay, bad scenarios,
resuming, and a tiny trained DGFNet run on synthetic AV1 data."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from small_configs import SMALL_DGFNET as TINY_DGFNET
from torch_threads import one_torch_thread

from trajbench.cli import main


@pytest.fixture(autouse=True)
def one_thread():
    with one_torch_thread():
        yield


def _run(args: list[str], capsys) -> tuple[int, str, str]:
    rc = main(["closed-loop", *args, "--no-progress", "--threads", "1"])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def test_constant_velocity_on_real_av2(av2_root, tmp_path, capsys):
    out = tmp_path / "cl"
    args = ["--predictor", "constant_velocity", "--dataset", "av2", "--root", str(av2_root),
            "--limit", "3", "--out", str(out)]
    rc, text, _ = _run(args, capsys)
    assert rc == 0 and "all (3)" in text and "JSD jerk" in text
    result = json.loads((out / "closed_loop.json").read_text())
    assert result["settings"]["predictor"] == "constant_velocity"
    assert len(result["scenarios"]) == 3 and result["failures"] == []
    agg = result["aggregate"]
    assert agg["num_scenarios"] == 3 and agg["num_agents"] == 1 + 1 + 4
    assert 0.1 < agg["ade"] < agg["fde"] < 50.0
    for key in ("collision_rate", "collision_rate_distance", "offroad_rate"):
        assert 0.0 <= agg[key] <= 1.0
    assert all(0.0 < agg["jsd"][k] <= 1.0 for k in ("speed", "accel", "jerk", "yaw_rate"))
    assert all(r["replans"] == 6 for r in result["scenarios"])  # 60 steps, replan every 10
    assert len(list((out / "scenarios").glob("*.json"))) == 3
    rc, text2, _ = _run(args, capsys)  # resumes: same numbers
    again = json.loads((out / "closed_loop.json").read_text())
    assert rc == 0 and again["aggregate"] == agg
    assert [r["seconds"] for r in again["scenarios"]] == [r["seconds"] for r in
                                                          result["scenarios"]]


def test_log_replay_command_scores_zero(av2_root, tmp_path, capsys):
    rc, text, _ = _run(["--log-replay", "--dataset", "av2", "--root", str(av2_root), "--limit",
                        "4", "--out", str(tmp_path)], capsys)
    agg = json.loads((tmp_path / "closed_loop.json").read_text())["aggregate"]
    assert rc == 0 and agg["num_scenarios"] == 4
    assert agg["ade"] == pytest.approx(0.0, abs=1e-9)
    assert agg["collision_rate"] == 0.0 and agg["offroad_rate"] == 0.0
    assert agg["log_collision_rate"] > 0  # the log's own overlaps, not induced


def test_bad_scenario_is_reported_and_skipped(av2_root, tmp_path, capsys):
    root = tmp_path / "data"
    (root / "val").mkdir(parents=True)
    folder = sorted((av2_root / "val").iterdir())[0]
    (root / "val" / folder.name).symlink_to(folder)
    bad = root / "val" / "0000-bad"
    bad.mkdir()
    (bad / "scenario_0000-bad.parquet").write_bytes(b"garbage")
    (bad / "log_map_archive_0000-bad.json").write_text("{}")
    rc, text, err = _run(["--predictor", "constant_velocity", "--dataset", "av2", "--root",
                          str(root), "--out", str(tmp_path / "out")], capsys)
    assert rc == 0 and "skipped" in err and "0000-bad" in err
    result = json.loads((tmp_path / "out" / "closed_loop.json").read_text())
    assert len(result["scenarios"]) == 1 and len(result["failures"]) == 1
    assert "1 scenario(s) skipped" in text


def test_needs_a_policy(av2_root, tmp_path, capsys):
    assert main(["closed-loop", "--dataset", "av2", "--root", str(av2_root), "--out",
                 str(tmp_path)]) == 2
    assert "--predictor NAME, --run RUN_DIR or --log-replay" in capsys.readouterr().err


def test_trained_dgfnet_run_on_synthetic_av1(tmp_path, capsys):
    from trajbench.datasets.synthetic import generate

    data = tmp_path / "data"
    generate("av1", data, 4, seed=1, split="train", progress=False)
    generate("av1", data, 2, seed=1, split="val", progress=False)
    train = ["train", "--predictor", "dgfnet_scene_base", "--dataset", "synthetic", "--root",
             str(data), "--option", "map_radius=30", "--seed", "0", "--out", str(tmp_path / "run"),
             "--epochs", "1", "--batch-size", "2", "--threads", "1", "--no-progress"]
    for key, value in TINY_DGFNET.items():
        train += ["--set", f"{key}={value}"]
    assert main(train) == 0
    capsys.readouterr()
    rc, text, _ = _run(["--run", str(tmp_path / "run"), "--predictor", "dgfnet_scene_base",
                        "--out", str(tmp_path / "cl")], capsys)
    assert rc == 0
    result = json.loads((tmp_path / "cl" / "closed_loop.json").read_text())
    assert result["settings"]["dataset"] == "synthetic" and result["settings"]["run_id"]
    assert result["settings"]["options"] == {"map_radius": 30}
    assert [r["replans"] for r in result["scenarios"]] == [3, 3]  # AV1: 30 steps, replan 10
    agg = result["aggregate"]
    assert agg["num_agents"] == 2 and math.isfinite(agg["ade"]) and agg["offroad_rate"] is not None
    capsys.readouterr()
    assert main(["closed-loop", "--run", str(tmp_path / "run"), "--predictor", "lanegcn",
                 "--out", str(Path(tmp_path / "x"))]) == 2
    assert "is a dgfnet_scene_base run, not lanegcn" in capsys.readouterr().err


#: DGFNet at the AV2 sizes of Appendix C (48 observed / 60 future steps, 4 FPN scales)
AV2_SIZES = {"in_actor": 14, "in_lane": 16, "in_lane_sc": 14, "t_obs": 48, "t_fut": 60,
             "n_fpn_scale": 4}


def test_trained_dgfnet_smoke_run_on_real_av2(av2_root, tmp_path, capsys):
    """A `dgfnet` smoke run trained on synthetic AV2 data drives the real AV2 samples."""
    from trajbench.datasets.synthetic import generate

    data = tmp_path / "data"
    generate("av2", data, 4, seed=2, split="train", progress=False)
    generate("av2", data, 2, seed=2, split="val", progress=False)
    sets = [a for k, v in AV2_SIZES.items() for a in ("--set", f"{k}={v}")]
    assert main(["train", "--predictor", "dgfnet", "--dataset", "synthetic", "--root", str(data),
                 "--seed", "0", "--epochs", "1", "--batch-size", "2", "--out",
                 str(tmp_path / "run"), "--threads", "1", "--no-progress", *sets]) == 0
    capsys.readouterr()
    out = tmp_path / "cl"
    rc, text, _ = _run(["--run", str(tmp_path / "run"), "--dataset", "av2", "--root",
                        str(av2_root), "--limit", "2", "--out", str(out)], capsys)
    assert rc == 0 and "all (2)" in text
    result = json.loads((out / "closed_loop.json").read_text())
    assert result["aggregate"]["num_scenarios"] == 2 and not result["failures"]
    assert math.isfinite(result["aggregate"]["ade"]) and result["aggregate"]["ade"] > 0
