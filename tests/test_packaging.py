"""pyproject.toml lists every package, and the plugin folders install under trajbench."""

from __future__ import annotations

import tomllib
from pathlib import Path

import trajbench.datasets
import trajbench.predictors

REPO = Path(__file__).resolve().parents[1]


def test_every_package_is_listed():
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    found = set()
    for name, folder in config["package-dir"].items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder)
            found.add(".".join([name, *rel.parts]))
    assert found == listed, f"pyproject.toml packages differ: {sorted(found ^ listed)}"


def test_plugin_folders_import_under_trajbench():
    assert Path(trajbench.datasets.__file__).parent == REPO / "datasets"
    assert Path(trajbench.predictors.__file__).parent == REPO / "predictors"


def test_a_wheel_install_has_the_table_specs(tmp_path):
    """Build the wheel, install it into an empty target, run ``reproduce ablation --plan`` from
    there: the specs come from the installed package data, results never land inside it."""
    import os
    import subprocess
    import sys

    wheels, target, work = tmp_path / "wheels", tmp_path / "site", tmp_path / "work"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(wheels), str(REPO)], check=True, capture_output=True)
    wheel = next(wheels.glob("trajbench-*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(target), str(wheel)], check=True, capture_output=True)
    installed = target / "trajbench" / "leaderboards"
    assert (installed / "ablation.toml").is_file() and (installed / "published.toml").is_file()
    assert not (installed / "results").exists()
    env = {**os.environ, "PYTHONPATH": str(target)}
    env.pop("TRAJBENCH_LEADERBOARDS", None)
    where = subprocess.run([sys.executable, "-c", "import trajbench; print(trajbench.__file__)"],
                           cwd=tmp_path, env=env, check=True, capture_output=True, text=True)
    assert where.stdout.strip().startswith(str(target))
    plan = subprocess.run(
        [sys.executable, "-m", "trajbench", "reproduce", "ablation", "--plan", "--workdir",
         str(work), "--train-scenes", "4", "--val-scenes", "2", "--no-progress"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert plan.returncode == 0, plan.stderr
    lines = plan.stdout.splitlines()
    assert sum(line.startswith("trajbench train ") for line in lines) == 6
    assert sum(line.startswith("trajbench eval ") for line in lines) == 7
    listing = subprocess.run([sys.executable, "-m", "trajbench", "reproduce", "--list"],
                             cwd=tmp_path, env=env, capture_output=True, text=True, check=True)
    assert "ablation" in listing.stdout and "known tables: none" not in listing.stderr
    assert not list(target.rglob("*.md"))  # nothing was written into the installed package
