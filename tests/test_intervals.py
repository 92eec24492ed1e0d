"""vscbf_service.control.intervals: sound enclosures of point values, tight trig ranges."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vscbf_service.control.intervals import IntervalArray, interval_cos, interval_sin

SETTINGS = settings(max_examples=60, deadline=None)

angle = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
width = st.floats(0.0, 8.0, allow_nan=False, allow_infinity=False)
unit = st.floats(0.0, 1.0, allow_nan=False, allow_infinity=False)


def _critical_points(lo: float, hi: float, phase: float) -> list[float]:
    """phase + 2πk inside [lo, hi]."""
    k0 = math.ceil((lo - phase) / (2 * math.pi))
    out = []
    k = k0
    while phase + 2 * math.pi * k <= hi:
        out.append(phase + 2 * math.pi * k)
        k += 1
    return out


def _true_range(fn, lo: float, hi: float, phases: tuple[float, ...]) -> tuple[float, float]:
    """min/max of fn over the endpoints and the extrema inside [lo, hi]."""
    candidates = [lo, hi]
    for p in phases:
        candidates += _critical_points(lo, hi, p)
    values = [fn(x) for x in candidates]
    return min(values), max(values)


@SETTINGS
@given(angle, width, st.lists(unit, min_size=20, max_size=20))
def test_interval_cos_contains_cos_of_members_and_is_tight(lo, w, fractions):
    hi = lo + w
    c_lo, c_hi = interval_cos(lo, hi)
    assert -1.0 <= c_lo <= c_hi <= 1.0
    for f in fractions:
        x = lo + f * (hi - lo)
        assert c_lo - 1e-15 <= math.cos(x) <= c_hi + 1e-15
    # tight: the bounds are attained at an endpoint or an extremum inside
    t_lo, t_hi = _true_range(math.cos, lo, hi, (0.0, math.pi))
    assert c_lo == pytest.approx(t_lo, abs=1e-12)
    assert c_hi == pytest.approx(t_hi, abs=1e-12)


@SETTINGS
@given(angle, width, st.lists(unit, min_size=20, max_size=20))
def test_interval_sin_contains_sin_of_members_and_is_tight(lo, w, fractions):
    hi = lo + w
    s_lo, s_hi = interval_sin(lo, hi)
    assert -1.0 <= s_lo <= s_hi <= 1.0
    for f in fractions:
        x = lo + f * (hi - lo)
        assert s_lo - 1e-15 <= math.sin(x) <= s_hi + 1e-15
    t_lo, t_hi = _true_range(math.sin, lo, hi, (math.pi / 2, -math.pi / 2))
    assert s_lo == pytest.approx(t_lo, abs=1e-12)
    assert s_hi == pytest.approx(t_hi, abs=1e-12)


@pytest.mark.parametrize(
    ("lo", "hi", "expected"),
    [
        (-0.1, 0.1, (math.cos(0.1), 1.0)),  # maximum inside
        (0.1, 0.2, (math.cos(0.2), math.cos(0.1))),  # monotone
        (3.0, 3.3, (-1.0, max(math.cos(3.0), math.cos(3.3)))),  # minimum inside
        (2 * math.pi - 0.1, 2 * math.pi + 0.1, (math.cos(0.1), 1.0)),  # next period
        (0.0, 7.0, (-1.0, 1.0)),
        (0.5, 0.5, (math.cos(0.5), math.cos(0.5))),
    ],
)
def test_interval_cos_known_ranges(lo, hi, expected):
    assert interval_cos(lo, hi) == pytest.approx(expected, abs=1e-15)


@pytest.mark.parametrize(
    ("lo", "hi", "expected"),
    [
        (-0.1, 0.1, (math.sin(-0.1), math.sin(0.1))),
        (1.5, 1.7, (min(math.sin(1.5), math.sin(1.7)), 1.0)),
        (-1.7, -1.5, (-1.0, max(math.sin(-1.7), math.sin(-1.5)))),
        (-0.0873, 0.0873, (math.sin(-0.0873), math.sin(0.0873))),
    ],
)
def test_interval_sin_known_ranges(lo, hi, expected):
    assert interval_sin(lo, hi) == pytest.approx(expected, abs=1e-15)


# --------------------------------------------------------------------------- arrays

small = st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False)


@st.composite
def interval_arrays(draw, shape):
    """An IntervalArray of ``shape`` and a member array in it."""
    n = int(np.prod(shape))
    a = np.array(draw(st.lists(small, min_size=n, max_size=n))).reshape(shape)
    b = np.array(draw(st.lists(small, min_size=n, max_size=n))).reshape(shape)
    t = np.array(draw(st.lists(unit, min_size=n, max_size=n))).reshape(shape)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    return IntervalArray.of(lo, hi), lo + t * (hi - lo)


def _encloses(box: IntervalArray, x: np.ndarray, scale: float = 1.0) -> bool:
    return box.contains(x, tol=1e-12 * scale)


@SETTINGS
@given(interval_arrays((3, 4)), interval_arrays((3, 4)))
def test_mul_encloses_point_products(a, b):
    (A, x), (B, y) = a, b
    P = A * B
    assert P.shape == (3, 4)
    assert _encloses(P, x * y, 25.0)
    # elementwise products of the endpoints are attained (tight)
    for xa in (A.lo, A.hi):
        for yb in (B.lo, B.hi):
            assert _encloses(P, xa * yb, 25.0)
    assert np.all(np.isin(P.lo, np.stack([A.lo * B.lo, A.lo * B.hi, A.hi * B.lo, A.hi * B.hi])))


@SETTINGS
@given(interval_arrays((3, 4)), interval_arrays((4, 2)))
def test_matmul_encloses_point_matrix_products(a, b):
    (A, x), (B, y) = a, b
    P = A @ B
    assert P.shape == (3, 2)
    assert _encloses(P, x @ y, 100.0)
    assert _encloses(P, A.lo @ B.hi, 100.0)


@SETTINGS
@given(interval_arrays((3, 3)), interval_arrays((3,)))
def test_matmul_encloses_matrix_vector_products(a, b):
    (A, x), (v, y) = a, b
    P = A @ v
    assert P.shape == (3,)
    assert _encloses(P, x @ y, 100.0)


@SETTINGS
@given(interval_arrays((2, 3)), interval_arrays((2, 3)))
def test_add_sub_neg_enclose_point_values(a, b):
    (A, x), (B, y) = a, b
    assert _encloses(A + B, x + y, 10.0)
    assert _encloses(A - B, x - y, 10.0)
    assert _encloses(-A, -x)
    np.testing.assert_array_equal((A - B).lo, A.lo - B.hi)
    np.testing.assert_array_equal((A - B).hi, A.hi - B.lo)


@SETTINGS
@given(interval_arrays((2, 3)))
def test_transpose_getitem_and_intersect(a):
    A, x = a
    assert _encloses(A.transpose(), x.T)
    assert _encloses(A[1], x[1])
    clipped = A.intersect(-1.0, 1.0)
    assert np.all(clipped.lo >= -1.0) and np.all(clipped.hi <= 1.0)
    assert _encloses(clipped, np.clip(x, -1.0, 1.0))


def test_point_interval_and_contains():
    p = IntervalArray.point(np.array([1.0, 2.0]))
    assert p.contains(np.array([1.0, 2.0]))
    assert not p.contains(np.array([1.0, 2.0 + 1e-9]))
    assert p.contains(np.array([1.0, 2.0 + 1e-9]), tol=1e-8)


def test_bad_intervals_are_refused():
    with pytest.raises(ValueError, match="lo > hi"):
        IntervalArray.of(np.array([1.0]), np.array([0.0]))
    with pytest.raises(ValueError, match="shape"):
        IntervalArray.of(np.zeros(2), np.zeros(3))
