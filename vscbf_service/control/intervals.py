"""A tiny interval arithmetic on numpy arrays, for the θ box of Assumption 1.

Sound, not tight: every operation returns an enclosure of all values that its
operands' members can produce. That is all the safety filter needs: the true θ
must lie in the box.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class IntervalArray:
    """Elementwise intervals [lo, hi] of equal-shaped arrays."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        if self.lo.shape != self.hi.shape:
            raise ValueError(f"lo {self.lo.shape} and hi {self.hi.shape} differ in shape")
        if np.any(self.lo > self.hi):
            raise ValueError("interval with lo > hi")

    @staticmethod
    def point(x: np.ndarray | float) -> IntervalArray:
        """The degenerate interval [x, x]."""
        a = np.asarray(x, dtype=float)
        return IntervalArray(a.copy(), a.copy())

    @staticmethod
    def of(lo: np.ndarray | float, hi: np.ndarray | float) -> IntervalArray:
        """The interval [lo, hi]."""
        return IntervalArray(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))

    @functools.cached_property
    def mid3(self) -> np.ndarray:
        """Midpoint of a 39-vector box as 3x13 (one row per projection row)."""
        return (0.5 * (self.lo + self.hi)).reshape(3, -1)

    @functools.cached_property
    def half3(self) -> np.ndarray:
        """Half-width of a 39-vector box as 3x13."""
        return (0.5 * (self.hi - self.lo)).reshape(3, -1)

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of the arrays."""
        return self.lo.shape

    def contains(self, x: np.ndarray, tol: float = 0.0) -> bool:
        """Whether every element of ``x`` lies in its interval (within ``tol``)."""
        return bool(np.all(x >= self.lo - tol) and np.all(x <= self.hi + tol))

    def __getitem__(self, index: int | slice | tuple[int | slice, ...]) -> IntervalArray:
        return IntervalArray(np.asarray(self.lo[index]), np.asarray(self.hi[index]))

    def __add__(self, other: IntervalArray) -> IntervalArray:
        return IntervalArray(self.lo + other.lo, self.hi + other.hi)

    def __neg__(self) -> IntervalArray:
        return IntervalArray(-self.hi, -self.lo)

    def __sub__(self, other: IntervalArray) -> IntervalArray:
        return self + (-other)

    def __mul__(self, other: IntervalArray) -> IntervalArray:
        products = np.stack(
            [self.lo * other.lo, self.lo * other.hi, self.hi * other.lo, self.hi * other.hi]
        )
        return IntervalArray(products.min(axis=0), products.max(axis=0))

    def __matmul__(self, other: IntervalArray) -> IntervalArray:
        """Matrix product of interval matrices (or matrix times vector)."""
        a = IntervalArray(self.lo[..., :, :, None], self.hi[..., :, :, None])
        if other.lo.ndim == 1:
            b = IntervalArray(other.lo[None, :, None], other.hi[None, :, None])
            prod = a * b
            return IntervalArray(prod.lo.sum(axis=-2)[..., 0], prod.hi.sum(axis=-2)[..., 0])
        b = IntervalArray(other.lo[..., None, :, :], other.hi[..., None, :, :])
        prod = a * b
        return IntervalArray(prod.lo.sum(axis=-2), prod.hi.sum(axis=-2))

    def transpose(self) -> IntervalArray:
        """Transpose of an interval matrix."""
        return IntervalArray(self.lo.T.copy(), self.hi.T.copy())

    def intersect(self, lo: float, hi: float) -> IntervalArray:
        """Intersection with a known range [lo, hi] that contains every member."""
        return IntervalArray(np.clip(self.lo, lo, hi), np.clip(self.hi, lo, hi))


def interval_cos(lo: float, hi: float) -> tuple[float, float]:
    """Exact range of cos over [lo, hi] [rad]."""
    return _trig_range(math.cos, lo, hi, maxima_at=0.0, minima_at=math.pi)


def interval_sin(lo: float, hi: float) -> tuple[float, float]:
    """Exact range of sin over [lo, hi] [rad]."""
    return _trig_range(math.sin, lo, hi, maxima_at=math.pi / 2, minima_at=-math.pi / 2)


def _trig_range(
    fn: object, lo: float, hi: float, *, maxima_at: float, minima_at: float
) -> tuple[float, float]:
    f = fn  # a callable float -> float
    values = [f(lo), f(hi)]  # type: ignore[operator]
    if _has_point(lo, hi, maxima_at):
        values.append(1.0)
    if _has_point(lo, hi, minima_at):
        values.append(-1.0)
    return min(values), max(values)


def _has_point(lo: float, hi: float, phase: float) -> bool:
    """Whether [lo, hi] contains phase + 2πk for some integer k."""
    k = math.ceil((lo - phase) / (2 * math.pi))
    return phase + 2 * math.pi * k <= hi
