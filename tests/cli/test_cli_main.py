"""The trajbench command: help, list, inspect (text and JSON), preprocess."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from trajbench.cli import build_parser, main
from trajbench.registry import PREDICTORS


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    for command in ("list", "data", "preprocess", "inspect", "quickstart", "typical session"):
        assert command in text


def test_list(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "datasets:" in out and "av2 " in out and "synthetic" in out
    assert main(["list", "--params"]) == 0
    out = capsys.readouterr().out
    assert "constant_velocity            0  Constant-velocity" in out


def test_inspect_json_matches_the_file(av2_root, capsys):
    folder = next((av2_root / "test").iterdir())
    assert main(["inspect", str(folder), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["scenario_id"] == folder.name and info["city"] == "austin"
    assert info["split"] == "test" and info["num_steps"] == 50
    assert len(info["tracks"]) == 19
    focal = [t for t in info["tracks"] if t["category"] == "focal"]
    assert focal == [{"id": "9024", "object_type": "vehicle", "category": "focal",
                      "valid_steps": 50}]
    assert len(info["lane_segment_ids"]) == 134 and all(
        isinstance(i, int) for i in info["lane_segment_ids"])


def test_inspect_text_and_av1(av2_root, shared_data, capsys):
    parquet = next((av2_root / "val").glob("*/scenario_*.parquet"))
    assert main(["inspect", str(parquet)]) == 0
    out = capsys.readouterr().out
    assert "by category:" in out and "lane segments" in out and "110 steps" in out
    csv = next((shared_data / "av1" / "sample" / "data").glob("*.csv"))
    assert main(["inspect", str(csv)]) == 0
    assert "(no map)" in capsys.readouterr().out


def test_inspect_reports_bad_files(tmp_path, capsys):
    bad = tmp_path / "scenario_x.parquet"
    bad.write_bytes(b"not parquet")
    (tmp_path / "log_map_archive_x.json").write_text("{}")
    assert main(["inspect", str(bad)]) == 2
    assert "unreadable parquet" in capsys.readouterr().err


def test_preprocess_command(av2_root, tmp_path, capsys):
    code = main(["preprocess", "--dataset", "av2", "--root", str(av2_root), "--split", "test",
                 "--out", str(tmp_path), "--no-progress", "--set", "lane_graph=false"])
    assert code == 0
    out = capsys.readouterr().out
    assert "succeeded: 1 | failed: 0" in out


def test_parser_rejects_unknown_dataset(tmp_path, capsys):
    code = main(["preprocess", "--dataset", "nope", "--root", str(tmp_path), "--split", "x",
                 "--out", str(tmp_path)])
    assert code == 2 and "unknown dataset 'nope'" in capsys.readouterr().err
    assert build_parser().parse_args(["data", "synth", "--format", "av1", "--out", "o",
                                      "--scenes", "3"]).seed == 0


def test_import_checkpoint(tmp_path, capsys):
    fixture = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / \
        "dgfnet-reference" / "weights.pt"
    if not fixture.is_file():
        pytest.skip(f"reference weights not found at {fixture}")
    wrapped = tmp_path / "ckpt.tar"
    reference = torch.load(fixture, weights_only=True)
    torch.save({"epoch": 3, "state_dict": {f"module.{k}": v for k, v in reference.items()}},
               wrapped)
    assert main(["import-checkpoint", str(wrapped), "--out", str(tmp_path / "ours.pt")]) == 0
    assert "4,460,327 parameters" in capsys.readouterr().out
    saved = torch.load(tmp_path / "ours.pt", weights_only=True)
    model = PREDICTORS.get("dgfnet").build()
    model.load_state_dict(saved["state_dict"], strict=True)
    key = "trajectory_decoder_final.cls.6.bias"
    assert torch.equal(model.state_dict()[key], reference[key])
