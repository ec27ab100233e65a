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
