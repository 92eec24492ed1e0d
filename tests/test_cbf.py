"""vscbf_service.control.cbf: the barrier h, its true rate, and the exact worst case (MATH.md §6)."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vscbf_service.config import VscbfConfig
from vscbf_service.control import camera_model as cm
from vscbf_service.control.cbf import (
    ObstacleMeasurement,
    W_matrix,
    barrier,
    rate_coefficients,
    rate_row,
    robust_weights,
    worst_case_rate,
)
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.errors import MeasurementError, VscbfError

CFG = VscbfConfig()
BOUNDS = CFG.camera.bounds
POINT_BOX = CFG.workspace.point_box_m
LAM = CFG.filter.lambda_m_per_px2
D_S = CFG.filter.d_s_m
Y_XI = np.array(CFG.camera.end_effector_px)
SETTINGS = settings(max_examples=40, deadline=None)


@functools.cache
def kin() -> UR3Kinematics:
    return UR3Kinematics()


@functools.cache
def box():
    return cm.theta_box(BOUNDS, POINT_BOX)


def _in(iv):
    return st.floats(iv[0], iv[1], allow_nan=False, allow_infinity=False)


joints = st.lists(_in((-math.pi, math.pi)), min_size=6, max_size=6).map(np.array)
points = st.tuples(*(_in(iv) for iv in POINT_BOX)).map(np.array)
velocities = st.lists(_in((-1.0, 1.0)), min_size=6, max_size=6).map(np.array).filter(
    lambda v: np.linalg.norm(v) > 1e-3
)
cameras = st.builds(
    cm.CameraTruth,
    _in(BOUNDS.fx_px),
    _in(BOUNDS.fy_px),
    _in(BOUNDS.cx_px),
    _in(BOUNDS.cy_px),
    st.tuples(*(_in(iv) for iv in BOUNDS.mount_xyz_m)).map(np.array),
    st.tuples(*(_in(iv) for iv in BOUNDS.mount_rpy_rad)).map(np.array),
)


def richardson(f, h: float = 1e-2, levels: int = 4) -> float:
    """Richardson extrapolation of central differences (plain ones stall near 1e-8)."""
    table = [(f(h / 2**i) - f(-h / 2**i)) / (2 * h / 2**i) for i in range(levels)]
    for m in range(1, levels):
        table = [(4**m * table[i + 1] - table[i]) / (4**m - 1) for i in range(len(table) - 1)]
    return float(table[0])


def true_measurement(cam, q, x, radius):
    y, z = cm.project(cam, kin().state(q), x)
    return ObstacleMeasurement(center_px=y, radius_px=radius, min_depth_m=z)


# --------------------------------------------------------------------------- h


def test_barrier_value():
    meas = ObstacleMeasurement(np.array([400.0, 300.0]), radius_px=50.0, min_depth_m=0.3)
    y_xi = np.array([320.0, 330.0])
    expected = 1e-5 * ((80.0**2 + 30.0**2) - 50.0**2) + (0.3 - 0.08)
    assert barrier(meas, y_xi, 1e-5, 0.08) == pytest.approx(expected, rel=1e-14)
    # inside the pixel disc and too close: negative
    meas = ObstacleMeasurement(np.array([320.0, 330.0]), radius_px=200.0, min_depth_m=0.05)
    assert barrier(meas, y_xi, 1e-5, 0.08) == pytest.approx(-0.4 - 0.03, rel=1e-14)


def test_point_depth_defaults_to_the_minimum_depth():
    m = ObstacleMeasurement(np.array([1.0, 2.0]), 3.0, 0.4)
    assert m.point_depth_m == 0.4
    m = ObstacleMeasurement(np.array([1.0, 2.0]), 3.0, 0.4, center_depth_m=0.5)
    assert m.point_depth_m == 0.5
    # the rate coefficients use the tracked point's depth
    c = rate_coefficients(m, np.array([0.0, 0.0]), 1e-5)
    np.testing.assert_allclose(c, [2e-5 / 0.5 * 1.0, 2e-5 / 0.5 * 2.0, 1 - 2e-5 / 0.5 * 5.0])


# --------------------------------------------------------------------------- ḣ


def point_in_view(cam, fl, pixel, depth):
    """The base-frame point that ``cam`` at flange ``fl`` sees at ``pixel`` and ``depth``."""
    R_c, t_c = cam.extrinsic
    p_cam = np.linalg.solve(cam.K, np.array([pixel[0], pixel[1], 1.0])) * depth
    return fl.R @ (R_c.T @ (p_cam - t_c)) + fl.xi


pixels = st.tuples(_in((0.0, 639.0)), _in((0.0, 479.0)))


@SETTINGS
@given(joints, cameras, pixels, _in((0.12, 1.0)), velocities, _in((0.0, 80.0)))
def test_rate_row_with_true_theta_is_the_true_rate_of_h(q, cam, pixel, depth, u, radius):
    """ḣ from finite differences of h along u (true projection, constant radius)."""
    fl = kin().state(q)
    x = point_in_view(cam, fl, pixel, depth)
    y, z = cm.project(cam, fl, x)
    meas = true_measurement(cam, q, x, radius)
    theta = cm.theta_from_physical(cam, x)
    P = cm.motion_regressor(fl)
    c = rate_coefficients(meas, Y_XI, LAM)
    predicted = float(rate_row(c, theta, P) @ u)

    def h(t):
        return barrier(true_measurement(cam, q + t * u, x, radius), Y_XI, LAM, D_S)

    fd = richardson(h)
    # scale of the summed terms: |2λ dᵀ ẏ| + |ᶜż|
    N = cm.motion_rows(theta, P)
    A = cm.interaction_matrix(N, y)
    d = y - Y_XI
    scale = 2 * LAM * np.abs(d) @ np.abs(A) @ np.abs(u) / z + np.abs(N[2]) @ np.abs(u)
    assert fd == pytest.approx(predicted, rel=1e-8, abs=1e-10 * scale)


@SETTINGS
@given(joints, cameras, pixels, _in((0.06, 1.0)), points, cameras, velocities, _in((0.0, 80.0)))
def test_rate_decomposes_into_estimate_and_error_term(q, cam, pixel, depth, x_hat, cam_hat, u, radius):
    """ḣ = ĝ u − w(u)ᵀ(θ̂ − θ), ĝ = rate_row(c, θ̂, P), w(u) = W u."""
    fl = kin().state(q)
    x = point_in_view(cam, fl, pixel, depth)
    y, z = cm.project(cam, fl, x)
    meas = true_measurement(cam, q, x, radius)
    theta = cm.theta_from_physical(cam, x)
    theta_hat = cm.theta_from_physical(cam_hat, x_hat)
    P = cm.motion_regressor(fl)
    c = rate_coefficients(meas, Y_XI, LAM)
    W = W_matrix(c, P)
    assert W.shape == (cm.N_THETA, 6)
    true_rate = rate_row(c, theta, P) @ u
    g_hat = rate_row(c, theta_hat, P)
    w = W @ u
    scale = np.abs(w) @ (np.abs(theta) + np.abs(theta_hat))
    assert g_hat @ u - w @ (theta_hat - theta) == pytest.approx(true_rate, abs=1e-12 * scale)
    # and w(u)ᵀθ is the rate itself; ĝ matches MATH.md's 2λ dᵀÂ/ᶜz + âᵀ
    assert w @ theta == pytest.approx(true_rate, abs=1e-12 * scale)
    N_hat = cm.motion_rows(theta_hat, P)
    g_math = 2 * LAM * (y - Y_XI) @ cm.interaction_matrix(N_hat, y) / z + cm.depth_row(N_hat)
    np.testing.assert_allclose(g_hat, g_math, rtol=1e-10, atol=1e-12 * np.abs(g_math).max())
    # W u is MATH.md's 2λ dᵀ Y_O(q, u, y_O)/ᶜz + Y_z,3(q, u)
    w_math = 2 * LAM * (y - Y_XI) @ cm.Y(P, u, y) / z + cm.Y_z(P, u)[2]
    np.testing.assert_allclose(w, w_math, rtol=1e-10, atol=1e-12 * np.abs(w_math).max())


# --------------------------------------------------------------------------- worst case


def _math_worst_case(c, P, lo, hi, theta_hat, u):
    w = W_matrix(c, P) @ u
    g_hat = rate_row(c, theta_hat, P) @ u
    return g_hat - np.sum(np.maximum((theta_hat - lo) * w, (theta_hat - hi) * w))


@st.composite
def worst_case_inputs(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    q = rng.uniform(-math.pi, math.pi, 6)
    P = cm.motion_regressor(kin().state(q))
    u = rng.normal(size=6)
    c = rng.normal(size=3) * np.array([1e-4, 1e-4, 1.0])
    if draw(st.booleans()):
        lo, hi = box().lo.copy(), box().hi.copy()
    else:
        a, b = rng.normal(size=(2, cm.N_THETA)) * 10
        lo, hi = np.minimum(a, b), np.maximum(a, b)
    theta_hat = lo + rng.uniform(0, 1, cm.N_THETA) * (hi - lo)
    return P, u, c, lo, hi, theta_hat, rng


@settings(max_examples=60, deadline=None)
@given(worst_case_inputs())
def test_exact_worst_case_forms_agree(inputs):
    P, u, c, lo, hi, theta_hat, _ = inputs
    direct = worst_case_rate(c, P, lo, hi, u)
    math_form = _math_worst_case(c, P, lo, hi, theta_hat, u)
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    beta = robust_weights(c, half)
    assert beta.shape == (cm.N_ROW - 1,) and np.all(beta >= 0)
    linear_form = rate_row(c, mid, P) @ u - beta @ np.abs(P[: cm.N_ROW - 1] @ u)
    w = W_matrix(c, P) @ u
    scale = np.abs(w) @ (np.abs(lo) + np.abs(hi))
    assert math_form == pytest.approx(direct, abs=1e-12 * scale)
    assert linear_form == pytest.approx(direct, abs=1e-12 * scale)


@settings(max_examples=40, deadline=None)
@given(worst_case_inputs())
def test_worst_case_bounds_the_rate_for_every_theta_in_the_box_and_is_attained(inputs):
    P, u, c, lo, hi, _, rng = inputs
    worst = worst_case_rate(c, P, lo, hi, u)
    w = W_matrix(c, P) @ u
    scale = np.abs(w) @ (np.abs(lo) + np.abs(hi))
    for _ in range(20):
        theta = lo + rng.uniform(0, 1, cm.N_THETA) * (hi - lo)
        assert rate_row(c, theta, P) @ u >= worst - 1e-12 * scale
    vertex = np.where(w >= 0, lo, hi)  # the minimising corner
    assert rate_row(c, vertex, P) @ u == pytest.approx(worst, abs=1e-12 * scale)


def test_worst_case_does_not_depend_on_the_estimate():
    rng = np.random.default_rng(0)
    P = cm.motion_regressor(kin().state(rng.uniform(-3, 3, 6)))
    lo, hi = box().lo, box().hi
    c, u = np.array([1e-4, -2e-4, 0.9]), rng.normal(size=6)
    values = {
        round(_math_worst_case(c, P, lo, hi, lo + t * (hi - lo), u), 9) for t in (0.0, 0.3, 1.0)
    }
    assert len(values) == 1


# --------------------------------------------------------------------------- checked


@pytest.mark.parametrize(
    "meas",
    [
        ObstacleMeasurement(np.array([np.nan, 10.0]), 5.0, 0.3),
        ObstacleMeasurement(np.array([10.0, np.inf]), 5.0, 0.3),
        ObstacleMeasurement(np.array([10.0, 10.0, 1.0]), 5.0, 0.3),
        ObstacleMeasurement(np.array([10.0, 10.0]), -1.0, 0.3),
        ObstacleMeasurement(np.array([10.0, 10.0]), np.nan, 0.3),
        ObstacleMeasurement(np.array([10.0, 10.0]), 5.0, np.nan),
        ObstacleMeasurement(np.array([10.0, 10.0]), 5.0, 0.0),
        ObstacleMeasurement(np.array([10.0, 10.0]), 5.0, -0.2),
        ObstacleMeasurement(np.array([10.0, 10.0]), 5.0, np.inf),
        ObstacleMeasurement(np.array([10.0, 10.0]), 5.0, 0.3, center_depth_m=0.0),
        ObstacleMeasurement(np.array([10.0, 10.0]), 5.0, 0.3, center_depth_m=np.nan),
    ],
)
def test_checked_refuses_bad_obstacle_measurements(meas):
    with pytest.raises(MeasurementError, match="box_1") as info:
        meas.checked("box_1")
    assert isinstance(info.value, VscbfError)


def test_checked_returns_a_good_measurement():
    meas = ObstacleMeasurement(np.array([10.0, 10.0]), 0.0, 0.3, center_depth_m=0.35)
    assert meas.checked("box_1") is meas
