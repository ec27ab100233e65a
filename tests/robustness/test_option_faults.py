"""Bad options at the door: one ``error:`` line naming key, type and valid keys, exit code 2,
nothing written; plus the small CLI faults (broken pipe, the deprecated --map-dir, reruns)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from trajbench.cli import main


@pytest.fixture(scope="module")
def option_root(synthetic_av1_root: Path) -> Path:
    return synthetic_av1_root


def _fails(argv: list[str], capsys, message: str) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    assert message in lines[0], lines[0]
    assert "Traceback" not in captured.err + captured.out
    return lines[0]


def test_train_with_a_bad_value_creates_no_run_folder(option_root, tmp_path, capsys):
    run = tmp_path / "runs" / "x"
    line = _fails(["train", "--predictor", "dgfnet", "--dataset", "synthetic", "--root",
                   str(option_root), "--seed", "0", "--out", str(run), "--set", "tau=abc"],
                  capsys, "predictor dgfnet (DGFNetConfig): --set tau='abc': expected float, "
                          "got str; valid keys: in_actor,")
    assert "loss_first_stage_coef" in line
    assert not run.exists() and not (tmp_path / "runs").exists()


def test_train_with_an_unknown_key(option_root, tmp_path, capsys):
    _fails(["train", "--predictor", "lanegcn", "--dataset", "synthetic", "--root",
            str(option_root), "--seed", "0", "--out", str(tmp_path / "r"), "--set", "bogus=1"],
           capsys, "predictor lanegcn (LaneGCNConfig): --set bogus: unknown key; valid keys: ")
    assert not (tmp_path / "r").exists()


def test_eval_with_an_unknown_key_writes_nothing(option_root, tmp_path, capsys):
    _fails(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic", "--root",
            str(option_root), "--out", str(tmp_path / "e"), "--set", "bogus=1", "--no-progress"],
           capsys, "predictor constant_velocity (ConstantVelocityConfig): --set bogus: unknown "
                   "key; valid keys: speed_factors, yaw_rates, prior, dt, future_steps")
    assert not (tmp_path / "e").exists() and not (tmp_path / "cache").exists()


def test_preprocess_with_an_unknown_feature_key(option_root, tmp_path, capsys):
    _fails(["preprocess", "--dataset", "synthetic", "--root", str(option_root), "--split",
            "val", "--out", str(tmp_path / "c"), "--set", "bogus=1", "--no-progress"],
           capsys, "the feature config (FeatureConfig): --set bogus: unknown key; valid keys: "
                   "layout,")
    assert not (tmp_path / "c").exists()


def test_preprocess_with_a_bad_feature_value(option_root, tmp_path, capsys):
    _fails(["preprocess", "--dataset", "synthetic", "--root", str(option_root), "--split",
            "val", "--out", str(tmp_path / "c"), "--set", "lane_graph=maybe", "--no-progress"],
           capsys, "the feature config (FeatureConfig): --set lane_graph='maybe': expected "
                   "bool, got str")
    assert not (tmp_path / "c").exists()


def test_adapter_option_of_the_wrong_type(option_root, tmp_path, capsys):
    _fails(["preprocess", "--dataset", "synthetic", "--root", str(option_root), "--split",
            "val", "--out", str(tmp_path / "c"), "--option", "map_radius=abc", "--no-progress"],
           capsys, "dataset synthetic (SyntheticConfig): --option map_radius='abc': expected "
                   "float, got str; valid keys: format, map_radius")


def test_adapter_option_the_dataset_does_not_take(option_root, tmp_path, capsys):
    _fails(["preprocess", "--dataset", "av2", "--root", str(option_root), "--split", "val",
            "--out", str(tmp_path / "c"), "--option", "map_radius=100", "--no-progress"],
           capsys, "dataset av2 (Av2Config): --option map_radius: unknown key; valid keys: reader")


def test_a_malformed_pair(option_root, tmp_path, capsys):
    _fails(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic", "--root",
            str(option_root), "--out", str(tmp_path / "e"), "--option", "map_radius"],
           capsys, "--option: expected KEY=VALUE, got 'map_radius'")


def test_list_into_a_closed_pipe_is_not_an_error():
    proc = subprocess.run(f"{sys.executable} -m trajbench list --params | head -n 1",
                          shell=True, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.startswith("predictors:")
    assert "Broken pipe" not in proc.stderr and "Traceback" not in proc.stderr
    inner = subprocess.run([sys.executable, "-c", (
        "import subprocess, sys; p = subprocess.Popen([sys.executable, '-m', 'trajbench', "
        "'list', '--params'], stdout=subprocess.PIPE, stderr=subprocess.PIPE); "
        "p.stdout.read(5); p.stdout.close(); err = p.stderr.read().decode(); "
        "print(p.wait()); print(err)")], capture_output=True, text=True, timeout=300)
    code, *err = inner.stdout.splitlines()
    assert code == "0" and "Broken pipe" not in "\n".join(err)


def test_map_dir_is_one_option_with_a_deprecated_alias(option_root, tmp_path, capsys):
    maps = option_root / "map_files"
    argv = ["preprocess", "--dataset", "av1", "--root", str(option_root), "--split", "val",
            "--no-progress"]
    assert main(argv + ["--out", str(tmp_path / "a"), "--option", f"map_dir={maps}"]) == 0
    assert "deprecated" not in capsys.readouterr().err
    assert main(argv + ["--out", str(tmp_path / "b"), "--map-dir", str(maps)]) == 0
    assert "note: --map-dir is deprecated; use --option map_dir=DIR" in capsys.readouterr().err
    a = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert a == sorted(p.name for p in (tmp_path / "b").iterdir())  # the same cache version
    _fails(argv + ["--out", str(tmp_path / "c"), "--map-dir", str(maps), "--option",
                   "map_dir=/elsewhere"], capsys, "disagree; give --option map_dir=DIR only")


def test_rerunning_a_finished_train_writes_nothing(option_root, tmp_path, capsys):
    argv = ["train", "--predictor", "dgfnet_agent_base", "--dataset", "synthetic", "--root",
            str(option_root), "--seed", "0", "--out", str(tmp_path / "run"), "--epochs", "1",
            "--batch-size", "4", "--no-progress", "--threads", "1"]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert "wrote " in first and "best epoch 0 of 0-0 (numbered from 0" in first
    assert main(argv) == 0
    again = capsys.readouterr().out
    assert "already finished, nothing to do" in again and "wrote " not in again
