"""vscbf_service.control.controller: û = −Âᵀ B Δy, uniformly scaled into the speed limits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vscbf_service.config import VscbfConfig, gain_matrix
from vscbf_service.control.controller import limit_speed, nominal_control

SETTINGS = settings(max_examples=60, deadline=None)
CFG = VscbfConfig()
LIMITS = np.array(CFG.robot.operating_speed_limits_rad_s)

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
speeds = st.lists(finite, min_size=6, max_size=6).map(np.array)
limits = st.lists(st.floats(1e-3, 10.0), min_size=6, max_size=6).map(np.array)


@st.composite
def control_inputs(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    A_hat = rng.normal(size=(2, 6)) * 10.0 ** rng.uniform(1, 4)
    L = rng.normal(size=(2, 2))
    B = (L @ L.T + 2 * np.eye(2)) * 10.0 ** rng.uniform(-7, -4)
    dy = rng.normal(size=2) * 10.0 ** rng.uniform(-1, 2.5)
    return A_hat, B, dy


@SETTINGS
@given(speeds, limits)
def test_limit_speed_never_exceeds_the_limits_and_keeps_direction(u, lim):
    out, scale = limit_speed(u, lim)
    assert np.all(np.abs(out) <= lim)
    assert 0.0 <= scale <= 1.0
    np.testing.assert_allclose(out, scale * u, rtol=1e-12, atol=0)
    if np.all(np.abs(u) <= lim):
        assert scale == 1.0
        np.testing.assert_array_equal(out, u)
    else:
        assert scale < 1.0
        # scaled exactly onto the limit of the most saturated joint
        assert np.max(np.abs(out) / lim) == pytest.approx(1.0, rel=1e-12)


def test_limit_speed_with_non_finite_input_stops():
    lim = np.ones(6)
    for bad in (np.nan, np.inf, -np.inf):
        u = np.array([0.1, bad, 0.0, 0.0, 0.0, 0.0])
        out, scale = limit_speed(u, lim)
        np.testing.assert_array_equal(out, np.zeros(6))
        assert scale == 0.0


def test_limit_speed_known_values():
    out, scale = limit_speed(np.array([2.0, -1.0, 0.0, 0.0, 0.0, 0.5]), np.ones(6))
    np.testing.assert_allclose(out, [1.0, -0.5, 0.0, 0.0, 0.0, 0.25])
    assert scale == pytest.approx(0.5)
    out, scale = limit_speed(np.full(6, 0.5), np.ones(6))
    np.testing.assert_array_equal(out, np.full(6, 0.5))
    assert scale == 1.0


@SETTINGS
@given(control_inputs())
def test_nominal_control_is_minus_A_hat_T_B_dy_inside_the_limits(inputs):
    A_hat, B, dy = inputs
    raw = -A_hat.T @ B @ dy
    big = np.abs(raw) * 2 + 1.0  # limits that do not bind
    u = nominal_control(A_hat, B, dy, big)
    np.testing.assert_allclose(u, raw, rtol=1e-12, atol=0)


@SETTINGS
@given(control_inputs(), st.floats(0.05, 0.95))
def test_nominal_control_is_scaled_uniformly_into_the_limits(inputs, fraction):
    A_hat, B, dy = inputs
    raw = -A_hat.T @ B @ dy
    # limits that the raw command exceeds by 1/fraction on its largest joint
    lim = np.abs(raw) * fraction + 1e-12
    lim[np.argmin(np.abs(raw))] = np.abs(raw).max()  # one generous limit too
    u = nominal_control(A_hat, B, dy, lim)
    assert np.all(np.abs(u) <= lim)
    # same direction: u = s · raw with 0 < s < 1
    s = (u @ raw) / (raw @ raw)
    assert 0.0 < s < 1.0
    np.testing.assert_allclose(u, s * raw, rtol=1e-10, atol=1e-14 * np.abs(raw).max())
    assert np.max(np.abs(u) / lim) == pytest.approx(1.0, rel=1e-12)


@SETTINGS
@given(control_inputs())
def test_nominal_control_with_the_configured_gains_and_limits(inputs):
    A_hat, _, dy = inputs
    B = gain_matrix(CFG.controller.B)
    u = nominal_control(A_hat, B, dy, LIMITS)
    raw = -A_hat.T @ B @ dy
    assert np.all(np.abs(u) <= LIMITS)
    # the image error decreases to first order under the estimated model: Δyᵀ B Â u ≤ 0
    assert dy @ B @ A_hat @ u <= 1e-15 * np.abs(raw).max()
    if np.all(np.abs(raw) <= LIMITS):
        np.testing.assert_allclose(u, raw, rtol=1e-10)


def test_nominal_control_zero_error_gives_zero():
    A_hat = np.arange(12.0).reshape(2, 6)
    u = nominal_control(A_hat, np.eye(2), np.zeros(2), LIMITS)
    np.testing.assert_array_equal(u, np.zeros(6))
