"""The predictor plugin template: `new-predictor` output, the example package, and a plugin
installed from its folder that trains and appears in a comparison beside the built-ins."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from trajbench.cli import main
from trajbench.plugin_template import template_files

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "my_predictor"


def _install(package: Path, target: Path) -> dict[str, str]:
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--no-build-isolation", "--no-index", "--target", str(target),
                    str(package)], check=True)
    return {**os.environ, "PYTHONPATH": str(target), "OMP_NUM_THREADS": "1"}


def test_the_example_is_the_template_for_its_name():
    for rel, text in template_files("my_predictor").items():
        assert (EXAMPLE / rel).read_text() == text, rel


def test_names_are_checked_and_files_not_overwritten(tmp_path):
    for bad in ("MyNet", "1net", "my-net", "class"):
        with pytest.raises(ValueError, match="not a valid predictor name"):
            template_files(bad)
    assert main(["new-predictor", "cool_net", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "cool_net" / "__init__.py").is_file()
    (tmp_path / "README.md").write_text("mine")
    assert main(["new-predictor", "cool_net", "--out", str(tmp_path)]) == 2  # refused
    assert (tmp_path / "README.md").read_text() == "mine"
    assert main(["new-predictor", "cool_net", "--out", str(tmp_path), "--force"]) == 0


def test_new_predictor_output_passes_its_own_test(tmp_path):
    out = tmp_path / "pkg"
    assert main(["new-predictor", "cool_net", "--out", str(out)]) == 0
    env = _install(out, tmp_path / "site")
    listed = subprocess.run([sys.executable, "-m", "trajbench", "list"], env=env, check=True,
                            capture_output=True, text=True).stdout
    assert "cool_net" in listed
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          str(out / "tests")], env=env, capture_output=True, text=True,
                         cwd=tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "2 passed" in run.stdout


def test_example_plugin_trains_and_is_compared_with_dgfnet(tmp_path):
    env = _install(EXAMPLE, tmp_path / "site")
    work, results = tmp_path / "work", tmp_path / "results"
    tiny = ["--epochs", "1", "--batch-size", "4", "--train-scenes", "8", "--val-scenes", "4",
            "--workdir", str(work), "--results", str(results), "--no-progress",
            "--precision", "fp32"]  # smoke's own precision is auto: the same on every CPU
    subprocess.run([sys.executable, "-m", "trajbench", "compare", "--predictors",
                    "my_predictor", "dgfnet", "constant_velocity", "--no-defaults", *tiny],
                   env=env, check=True, capture_output=True, timeout=900)
    data = json.loads((results / "compare-synthetic-smoke.json").read_text())
    rows = {r["label"]: r for r in data["rows"]}
    assert set(rows) == {"my_predictor", "dgfnet", "constant_velocity"}
    assert all(r["status"] == "done" for r in rows.values())
    assert rows["my_predictor"]["mean"]["parameters"] > 0
    trained = sorted(work.glob("runs/my-predictor-s0-*/DONE"))
    assert trained, "the plugin was not trained through `trajbench train`"
    log = (trained[0].parent / "log.jsonl").read_text().splitlines()
    assert any(json.loads(line)["kind"] == "epoch" for line in log)
