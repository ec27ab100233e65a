"""Exact, order-independent sums of floating-point values.

A float64 ``x`` is ``m * 2**e`` with an integer ``|m| < 2**53``, so a sum of any number of them is
an integer times a power of two. :class:`ExactSum` keeps that integer (a Python int, unbounded)
and its exponent, which makes adding two sums exact: shards, processes and seeds merged in any
order give bit-identical means, equal to one pass over all values. Rounding happens once, when a
sum or a mean is read out (correctly rounded, via ``fractions.Fraction``).

Adding an array is vectorised: ``np.frexp`` splits the values, the 53-bit mantissas are split in
two 26/27-bit halves and summed per exponent with ``np.bincount`` (exact while the partial sums
stay below ``2**53``, guaranteed for up to ``2**25`` values per chunk), and only the distinct
exponents (a few dozen in practice) are combined in Python integers.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

_HALF_BITS = 26
_CHUNK = 1 << 25


class ExactSum:
    """The exact sum ``mantissa * 2**exponent`` of finite floats (canonical: odd mantissa or 0)."""

    __slots__ = ("mantissa", "exponent")

    def __init__(self, mantissa: int = 0, exponent: int = 0) -> None:
        self.mantissa, self.exponent = _canonical(int(mantissa), int(exponent))

    @classmethod
    def of(cls, values: np.ndarray) -> ExactSum:
        """Exact sum of the finite values of a float array (any shape; raises on NaN / inf)."""
        flat = np.asarray(values, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(flat)):
            raise ValueError("ExactSum.of needs finite values")
        total = cls()
        for start in range(0, len(flat), _CHUNK):
            total = total + _sum_chunk(flat[start : start + _CHUNK])
        return total

    def __add__(self, other: ExactSum) -> ExactSum:
        if not isinstance(other, ExactSum):
            return NotImplemented
        if self.mantissa == 0:
            return other
        if other.mantissa == 0:
            return self
        e = min(self.exponent, other.exponent)
        m = (self.mantissa << (self.exponent - e)) + (other.mantissa << (other.exponent - e))
        return ExactSum(m, e)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ExactSum):
            return NotImplemented
        return (self.mantissa, self.exponent) == (other.mantissa, other.exponent)

    def __hash__(self) -> int:
        return hash((self.mantissa, self.exponent))

    def __repr__(self) -> str:
        return f"ExactSum({self.mantissa}, {self.exponent})"

    def fraction(self) -> Fraction:
        """The sum as an exact rational."""
        if self.exponent >= 0:
            return Fraction(self.mantissa << self.exponent)
        return Fraction(self.mantissa, 1 << -self.exponent)

    def __float__(self) -> float:
        return float(self.fraction())

    def mean(self, count: int) -> float:
        """``sum / count``, correctly rounded; NaN for ``count == 0``."""
        if count == 0:
            return float("nan")
        return float(self.fraction() / count)

    def to_json(self) -> list:
        """``[mantissa as a decimal string, exponent]`` (a string: the integer may exceed 2**53)."""
        return [str(self.mantissa), self.exponent]

    @classmethod
    def from_json(cls, data: list) -> ExactSum:
        """Inverse of :meth:`to_json`."""
        return cls(int(data[0]), int(data[1]))


def _canonical(mantissa: int, exponent: int) -> tuple[int, int]:
    if mantissa == 0:
        return 0, 0
    shift = (mantissa & -mantissa).bit_length() - 1  # trailing zero bits
    return mantissa >> shift, exponent + shift


def _sum_chunk(values: np.ndarray) -> ExactSum:
    if len(values) == 0:
        return ExactSum()
    frac, exp = np.frexp(values)  # values = frac * 2**exp, 0.5 <= |frac| < 1
    mant = np.ldexp(frac, 53).astype(np.int64)  # exact integers, |mant| < 2**53
    exp = exp.astype(np.int64) - 53
    hi = mant >> _HALF_BITS  # floor division: mant = hi * 2**26 + lo, 0 <= lo < 2**26
    lo = mant - (hi << _HALF_BITS)
    base = int(exp.min())
    slot = exp - base
    size = int(slot.max()) + 1
    # float64 bincount is exact here: every partial sum is an integer below 2**53.
    sum_hi = np.bincount(slot, weights=hi.astype(np.float64), minlength=size)
    sum_lo = np.bincount(slot, weights=lo.astype(np.float64), minlength=size)
    total = 0
    for s in np.flatnonzero((sum_hi != 0) | (sum_lo != 0)):
        part = (int(sum_hi[s]) << _HALF_BITS) + int(sum_lo[s])
        total += part << int(s)
    return ExactSum(total, base)
