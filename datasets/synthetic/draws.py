"""Weighted choices drawn exactly like ``Generator.choice(a, p=p)``, at a fraction of its cost.

``rng.choice(a, p=p)`` (one item, with replacement) validates `p`, builds the normalised
cumulative distribution ``cdf = p.cumsum(); cdf /= cdf[-1]`` and returns ``a[i]`` with
``i = cdf.searchsorted(rng.random(), side="right")``. The generator draws from a handful of
fixed distributions thousands of times per second, where the validation dominates: `Choice`
builds the distribution once and then consumes the same single ``random()`` per draw, so the
stream of random numbers and every draw are unchanged
(tests/datasets/synthetic/test_synth_scenes.py compares the two).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Generic, TypeVar

import numpy as np

T = TypeVar("T")


class Choice(Generic[T]):
    """Items `items` with probabilities `p` (summing to about 1, as ``Generator.choice``
    requires)."""

    def __init__(self, items: Sequence[T], p: Sequence[float] | np.ndarray) -> None:
        if len(items) != len(p):
            raise ValueError("items and p must have the same length")
        self.items = list(items)
        cdf = np.array(p, dtype=np.float64).cumsum()
        cdf /= cdf[-1]
        self.cdf = cdf

    def index(self, rng: np.random.Generator) -> int:
        """The drawn item's index."""
        return int(self.cdf.searchsorted(rng.random(), side="right"))

    def __call__(self, rng: np.random.Generator) -> T:
        """One draw: ``rng.choice(items, p=p)`` (as a Python object, not a numpy scalar)."""
        return self.items[self.index(rng)]
