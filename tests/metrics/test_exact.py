"""ExactSum: exact against Fraction arithmetic, order-independent, JSON round trip."""

from __future__ import annotations

import json
import math
from fractions import Fraction

import numpy as np
import pytest

from trajbench.metrics.exact import ExactSum


def _values(rng: np.random.Generator, n: int) -> np.ndarray:
    mags = 10.0 ** rng.uniform(-30, 30, size=n)
    vals = mags * rng.choice([-1.0, 1.0], size=n)
    vals[::17] = 0.0
    vals[::29] = 5e-324  # the smallest subnormal
    vals[1::31] = -1.7e308
    vals[2::31] = 1.7e308
    return vals


def test_exact_against_fractions() -> None:
    rng = np.random.default_rng(0)
    vals = _values(rng, 3000)
    exact = sum((Fraction(float(v)) for v in vals), Fraction(0))
    total = ExactSum.of(vals)
    assert total.fraction() == exact
    assert float(total) == float(exact)
    assert total.mean(len(vals)) == float(exact / len(vals))


def test_order_and_split_independent() -> None:
    rng = np.random.default_rng(1)
    vals = rng.normal(size=5000) * 10.0 ** rng.integers(-8, 8, size=5000)
    one = ExactSum.of(vals)
    parts = np.array_split(rng.permutation(vals), 7)
    merged = ExactSum()
    for part in reversed(parts):
        merged = merged + ExactSum.of(part)
    assert merged == one and (merged.mantissa, merged.exponent) == (one.mantissa, one.exponent)
    assert float(one) == float(sum(Fraction(float(v)) for v in vals))


def test_small_cases_and_json() -> None:
    assert float(ExactSum.of(np.array([0.1, 0.2, -0.3]))) == float(
        Fraction(0.1) + Fraction(0.2) - Fraction(0.3)
    )
    assert ExactSum.of(np.array([])) == ExactSum() and math.isnan(ExactSum().mean(0))
    s = ExactSum.of(np.array([1e300, 1e-300, 3.5]))
    assert ExactSum.from_json(json.loads(json.dumps(s.to_json()))) == s
    with pytest.raises(ValueError):
        ExactSum.of(np.array([1.0, np.nan]))
