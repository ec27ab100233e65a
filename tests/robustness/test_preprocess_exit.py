"""``trajbench preprocess`` exit codes (2 when nothing succeeded; with ``--strict`` when anything
failed; the summary prints either way) and the skipped scenarios of ``trajbench eval``.

Bad inputs are made at test time from synthetic AV2-format scenes: the broken-file corpus of
``tests/support/bad_inputs.py`` built from one of them, or a copy of a scene cut in half.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from bad_inputs import AV2_CASES, AV2_VALID_CASES, make_av2_corpus

from trajbench.cli import main
from trajbench.data.cache import FeatureCache


@pytest.fixture(scope="module")
def synthetic_val(tmp_path_factory) -> Path:
    """Four synthetic AV2-format val scenes (seed 5)."""
    from trajbench.datasets.synthetic import generate

    root = tmp_path_factory.mktemp("exit") / "good"
    generate("av2", root, 4, seed=5, split="val", progress=False)
    return root


def _one_bad(synthetic_val: Path, dest: Path) -> tuple[Path, Path]:
    """A copy of `synthetic_val` whose first scene's parquet is cut in half."""
    shutil.copytree(synthetic_val, dest)
    bad = sorted(dest.glob("val/*/scenario_*.parquet"))[0]
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    return dest, bad


def _preprocess(root: Path, out: Path, *extra: str, dataset: str = "synthetic") -> list[str]:
    return ["preprocess", "--dataset", dataset, "--root", str(root), "--split", "val",
            "--out", str(out), "--no-progress", *extra]


def test_preprocess_exits_2_when_nothing_succeeds(synthetic_val, tmp_path, capsys):
    source = next((synthetic_val / "val").iterdir())
    make_av2_corpus(source, tmp_path / "data")
    for name in AV2_VALID_CASES:
        shutil.rmtree(tmp_path / "data" / "val" / name)
    root = tmp_path / "data"
    assert main(_preprocess(root, tmp_path / "cache", "--shard-size", "3",
                            dataset="av2")) == 2
    out = capsys.readouterr()
    n = len(AV2_CASES)
    assert out.err == (f"error: split 'val' under {root}: none of the {n} scenario(s) could be "
                       f"preprocessed ({n} failed)\n")
    assert f"scenarios: {n} | succeeded: 0 | failed: {n}" in out.out  # the summary still prints
    for reason in AV2_CASES.values():
        assert reason in out.out
    cache_dir = next((tmp_path / "cache").iterdir())
    assert json.loads((cache_dir / "index.json").read_text())["failed"] == n


def test_preprocess_strict_fails_on_one_bad_file(synthetic_val, tmp_path, capsys):
    root, bad = _one_bad(synthetic_val, tmp_path / "data")
    assert main(_preprocess(root, tmp_path / "cache")) == 0  # by default: reported, skipped
    lenient = capsys.readouterr()
    assert lenient.err == "" and "succeeded: 3 | failed: 1" in lenient.out

    assert main(_preprocess(root, tmp_path / "cache", "--strict")) == 2
    strict = capsys.readouterr()
    assert strict.err == f"error: split 'val' under {root}: 1 of 4 scenario(s) failed (--strict)\n"
    assert "succeeded: 3 | failed: 1" in strict.out
    assert f"e.g. {bad}: unreadable parquet" in strict.out
    cache = FeatureCache(next((tmp_path / "cache").iterdir()))  # the good scenes are there
    assert len(cache) == 3
    assert sorted(cache.meta(i)["source"] for i in range(3)) == sorted(
        str(p) for p in root.glob("val/*/scenario_*.parquet") if p != bad)


def test_eval_records_skipped_scenarios(synthetic_val, tmp_path, capsys):
    root, bad = _one_bad(synthetic_val, tmp_path / "data")
    out = tmp_path / "eval"
    assert main(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic",
                 "--root", str(root), "--split", "val", "--out", str(out),
                 "--cache", str(tmp_path / "cache"), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert ("note: 1 scenario(s) of the split could not be preprocessed and are not scored "
            "(listed in metrics.json)") in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["num_scenarios"] == 3  # the good scenes are scored
    skipped = metrics["skipped_scenarios"]
    assert [s["source"] for s in skipped] == [str(bad)]
    assert "unreadable parquet" in skipped[0]["reason"]
