"""Config values are checked against the dataclass field types before anything is built."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from trajbench.config_fields import ConfigValueError, check_fields
from trajbench.registry import PREDICTORS, build_adapter


@dataclass
class _Config:
    rate: float = 1.0
    steps: int = 3
    on: bool = False
    name: str = "x"
    mode: Literal["a", "b"] = "a"
    sizes: tuple[int, ...] = (1, 2)
    pair: tuple[int, float] = (1, 2.0)
    folder: str | Path | None = None
    limit: int | None = None
    extra: dict = field(default_factory=dict)


@pytest.mark.parametrize("key, value, want", [
    ("rate", 2, 2.0), ("rate", 0.5, 0.5), ("steps", 4, 4), ("on", True, True),
    ("name", "y", "y"), ("mode", "b", "b"), ("sizes", [3, 4, 5], (3, 4, 5)),
    ("pair", [2, 3], (2, 3.0)), ("folder", "/maps", "/maps"), ("folder", None, None),
    ("limit", None, None), ("limit", 7, 7), ("extra", {"k": 1}, {"k": 1}),
])
def test_good_values_are_kept_or_converted_losslessly(key, value, want):
    out = check_fields(_Config, {key: value})
    assert out == {key: want} and type(out[key]) is type(want)


@pytest.mark.parametrize("key, value, expected", [
    ("rate", "abc", "expected float, got str"), ("rate", True, "expected float, got bool"),
    ("steps", 2.5, "expected int, got float"), ("steps", False, "expected int, got bool"),
    ("on", 1, "expected bool, got int"), ("name", 3, "expected str, got int"),
    ("mode", "c", "expected 'a' | 'b', got str"), ("sizes", [1, "2"], "expected list of int"),
    ("sizes", 3, "expected list of int, got int"), ("pair", [1], "expected list [int, float]"),
    ("limit", "3", "expected int | null, got str"), ("extra", [1], "expected object, got list"),
])
def test_bad_values_name_the_key_the_type_and_the_valid_keys(key, value, expected):
    with pytest.raises(ConfigValueError) as info:
        check_fields(_Config, {key: value}, "--set", "predictor p")
    message = str(info.value)
    assert message.startswith(f"predictor p (_Config): --set {key}={value!r}: {expected}")
    assert message.endswith("valid keys: rate, steps, on, name, mode, sizes, pair, folder, "
                            "limit, extra")


def test_unknown_keys():
    with pytest.raises(ConfigValueError, match=r"^_Config: --option bogus: unknown key; valid"):
        check_fields(_Config, {"bogus": 1}, "--option")


def test_the_registry_checks_before_building():
    with pytest.raises(ConfigValueError, match="predictor dgfnet .*--set tau='abc': expected "
                                               "float, got str"):
        PREDICTORS.get("dgfnet").build(tau="abc")
    assert PREDICTORS.get("dgfnet").build(tau=3).config.tau == 3.0  # int for a float: converted
    with pytest.raises(ConfigValueError, match="dataset av2 .*--option map_radius: unknown key; "
                                               "valid keys: reader"):
        build_adapter("av2", {"map_radius": 10})
    with pytest.raises(ConfigValueError, match=re.escape(
            "dataset av2 (Av2Config): --option reader='pandas': expected 'fast' | 'av2'")):
        build_adapter("av2", {"reader": "pandas"})
    assert build_adapter("av2", {"reader": "av2"}).reader == "av2"
