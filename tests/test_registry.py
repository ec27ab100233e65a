"""Registry behaviour, and entry-point discovery of a real outside plugin package."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from dataclasses import dataclass

import pytest

from trajbench.registry import DATASETS, Registry


def test_builtin_datasets_are_registered():
    assert DATASETS.names() == ["av1", "av2", "synthetic"]
    assert DATASETS.names("av*") == ["av1", "av2"]
    entry = DATASETS.get("av1")
    assert entry.description.startswith("Argoverse 1.1")
    adapter = entry.build(map_radius=50.0)
    assert adapter.map_radius == 50.0


def test_register_build_and_errors():
    reg = Registry("thing", "trajbench.tests.none", ())

    @dataclass
    class Cfg:
        width: int = 3

    @reg.register("wide", config=Cfg)
    def wide(cfg: Cfg):
        """A wide thing.

        More text."""
        return cfg.width

    assert reg.get("wide").description == "A wide thing."
    assert reg.get("wide").build() == 3 and reg.get("wide").build(width=5) == 5
    with pytest.raises(KeyError, match="unknown thing 'narrow'; registered: wide"):
        reg.get("narrow")
    with pytest.raises(ValueError, match="already registered"):
        reg.add("wide", lambda cfg: 0)


PLUGIN_PYPROJECT = """
[build-system]
requires = ["setuptools"]
build-backend = "setuptools.build_meta"

[project]
name = "trajbench-toy-plugin"
version = "0.0.1"

[project.entry-points."trajbench.predictors"]
toy_forecaster = "toy_plugin:make_toy"
broken_one = "toy_plugin_missing:nothing"

[project.entry-points."trajbench.datasets"]
toy_data = "toy_plugin:ToyData"
"""

PLUGIN_MODULE = '''
def make_toy():
    """Toy forecaster shipped by an outside package."""
    return "toy"


class ToyData:
    """Toy dataset shipped by an outside package."""
'''


def test_outside_plugin_appears_in_trajbench_list(tmp_path):
    pkg = tmp_path / "plugin"
    pkg.mkdir()
    (pkg / "pyproject.toml").write_text(textwrap.dedent(PLUGIN_PYPROJECT))
    (pkg / "toy_plugin.py").write_text(textwrap.dedent(PLUGIN_MODULE))
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--no-build-isolation", "--no-index", "--target", str(site), str(pkg)],
                   check=True)
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run([sys.executable, "-m", "trajbench", "list"], env=env, check=True,
                         capture_output=True, text=True).stdout
    assert re.search(r"toy_forecaster +Toy forecaster shipped by an outside package\.", out)
    assert "toy_data" in out and "Toy dataset shipped by an outside package." in out
    assert "broken_one" in out and "failed to load" in out
    plain = subprocess.run([sys.executable, "-m", "trajbench", "list"], check=True,
                           capture_output=True, text=True).stdout
    assert "toy_forecaster" not in plain
