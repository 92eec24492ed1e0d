"""vscbf_service.control.camera_model: the 39-parameter linear form (MATH.md §1–4) against the true camera.

Random joint vectors, random physical cameras inside ``camera.bounds`` and random points
inside ``workspace.point_box_m``. Derivatives are checked against central finite
differences; the pixel and depth rates need Richardson extrapolation to reach 1e-8
relative (plain central differences stall around 1e-8..1e-7 near small depths).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from vscbf_service.config import CameraBoundsConfig, VscbfConfig
from vscbf_service.control import camera_model as cm
from vscbf_service.control.kinematics import UR3Kinematics

SETTINGS = settings(max_examples=40, deadline=None)
CFG = VscbfConfig()
BOUNDS = CFG.camera.bounds
POINT_BOX = CFG.workspace.point_box_m


@functools.cache
def kin() -> UR3Kinematics:
    return UR3Kinematics()


def _in(iv: tuple[float, float]) -> st.SearchStrategy[float]:
    return st.floats(iv[0], iv[1], allow_nan=False, allow_infinity=False)


joints = st.lists(_in((-math.pi, math.pi)), min_size=6, max_size=6).map(np.array)
points = st.tuples(*(_in(iv) for iv in POINT_BOX)).map(np.array)
velocities = st.lists(_in((-1.0, 1.0)), min_size=6, max_size=6).map(np.array).filter(
    lambda v: np.linalg.norm(v) > 1e-3
)


def cameras(bounds: CameraBoundsConfig = BOUNDS) -> st.SearchStrategy[cm.CameraTruth]:
    return st.builds(
        cm.CameraTruth,
        _in(bounds.fx_px),
        _in(bounds.fy_px),
        _in(bounds.cx_px),
        _in(bounds.cy_px),
        st.tuples(*(_in(iv) for iv in bounds.mount_xyz_m)).map(np.array),
        st.tuples(*(_in(iv) for iv in bounds.mount_rpy_rad)).map(np.array),
    )


def central(f, h: float) -> np.ndarray:
    return (np.asarray(f(h)) - np.asarray(f(-h))) / (2 * h)


def richardson(f, h: float = 1e-2, levels: int = 4) -> np.ndarray:
    """Richardson extrapolation of central differences at h, h/2, …: error O(h^(2·levels))."""
    table = [central(f, h / 2**i) for i in range(levels)]
    for m in range(1, levels):
        table = [(4**m * table[i + 1] - table[i]) / (4**m - 1) for i in range(len(table) - 1)]
    return table[0]


def c_of(q: np.ndarray, x: np.ndarray) -> np.ndarray:
    R, xi = kin().flange_pose(q)
    return R.T @ (x - xi)


def assert_rel(actual, desired, rtol: float, scale: float | None = None) -> None:
    """|actual − desired| ≤ rtol·|desired| + rtol·1e-2·scale (scale: size of the summed terms)."""
    desired = np.asarray(desired, dtype=float)
    scale = float(np.max(np.abs(desired))) if scale is None else scale
    np.testing.assert_allclose(actual, desired, rtol=rtol, atol=rtol * 1e-2 * scale)


# --------------------------------------------------------------------------- basic frames


def test_rpy_matrix_is_rz_ry_rx():
    r, p, y = 0.3, -0.2, 0.7

    def rx(a):
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

    def ry(a):
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    expected = rz(y) @ ry(p) @ rx(r)
    np.testing.assert_allclose(cm.rpy_matrix(np.array([r, p, y])), expected, atol=1e-15)


def test_sk_is_the_cross_product():
    a, b = np.array([0.3, -1.0, 2.0]), np.array([1.5, 0.2, -0.7])
    np.testing.assert_allclose(cm.sk(a) @ b, np.cross(a, b), atol=1e-15)


@SETTINGS
@given(joints, cameras(), st.floats(0.1, 2.0), _in((-0.3, 0.3)), _in((-0.3, 0.3)))
def test_mounting_convention_optical_axis_and_centre(q, cam, depth, a, b):
    """A point at depth d on the camera's optical axis projects to (cx, cy) at depth d; the
    optical centre is ``mount_xyz_m`` in the flange frame and the axes are rpy_matrix's."""
    s = kin().state(q)
    R_fc = cm.rpy_matrix(cam.mount_rpy_rad)
    p_cam = np.array([a * depth, b * depth, depth])  # in the camera frame
    x = s.xi + s.R @ (cam.mount_xyz_m + R_fc @ p_cam)
    y, z = cm.project(cam, s, x)
    assert z == np.float64(z)
    np.testing.assert_allclose(z, depth, rtol=1e-12)
    expected = [cam.cx_px + cam.fx_px * a, cam.cy_px + cam.fy_px * b]
    np.testing.assert_allclose(y, expected, rtol=1e-11)


# --------------------------------------------------------------------------- linear form


@SETTINGS
@given(joints, cameras(), points)
def test_projection_equals_phi_theta_all_three_rows(q, cam, x):
    s = kin().state(q)
    y, z = cm.project(cam, s, x)
    assume(abs(z) > 1e-3)
    theta = cm.theta_from_physical(cam, x)
    assert theta.shape == (cm.N_THETA,)
    lhs = z * np.array([y[0], y[1], 1.0])
    rhs = cm.Phi(s) @ theta
    scale = float(np.max(np.abs(theta.reshape(3, 13)) @ np.abs(cm.regressor_row(s))))
    assert_rel(rhs, lhs, 1e-10, scale)
    # and M [c; 1] directly
    c = c_of(q, x)
    np.testing.assert_allclose(cam.M @ np.append(c, 1.0), rhs, rtol=1e-10, atol=1e-9)


def test_phi_is_blockdiag_of_the_regressor_row():
    s = kin().state(np.array([0.1, -1.0, 1.2, -0.4, 0.5, 0.3]))
    r = cm.regressor_row(s)
    np.testing.assert_array_equal(cm.Phi(s), np.kron(np.eye(3), r[None, :]))
    np.testing.assert_allclose(r[:9], s.R.T.ravel())
    np.testing.assert_allclose(r[9:12], -s.R.T @ s.xi)
    assert r[12] == 1.0


# --------------------------------------------------------------------------- derivatives


@SETTINGS
@given(joints, points)
def test_dc_dq_matches_finite_differences(q, x):
    s = kin().state(q)
    D = cm.dc_dq(s, x)
    h = 1e-5
    F = np.stack(
        [central(lambda t, e=e: c_of(q + t * e, x), h) for e in np.eye(6)], axis=1
    )
    assert_rel(F, D, 1e-8)


@SETTINGS
@given(joints, cameras(), points, velocities)
def test_interaction_matrix_gives_pixel_rate(q, cam, x, qdot):
    """ẏ = A q̇ / ᶜz with A = interaction_matrix(motion_rows(θ, P), y) (Richardson)."""
    s = kin().state(q)
    y, z = cm.project(cam, s, x)
    assume(abs(z) > 0.1)
    theta = cm.theta_from_physical(cam, x)
    N = cm.motion_rows(theta, cm.motion_regressor(s))
    A = cm.interaction_matrix(N, y)
    assert A.shape == (2, 6)
    ydot = A @ qdot / z
    fd = richardson(lambda t: cm.project(cam, kin().state(q + t * qdot), x)[0])
    # scale of the summed terms (Ω_1,2 − y Ω_3) ∂c/∂q q̇ / ᶜz, for the absolute floor
    Om = np.abs(cam.M[:, :3])
    terms = (Om[:2].max() + np.abs(y).max() * Om[2].max()) * np.abs(cm.dc_dq(s, x)).max()
    assert_rel(fd, ydot, 1e-8, float(terms * np.abs(qdot).sum() / abs(z)))


@SETTINGS
@given(joints, cameras(), points, velocities)
def test_depth_row_gives_depth_rate(q, cam, x, qdot):
    s = kin().state(q)
    _, z = cm.project(cam, s, x)
    assume(abs(z) > 0.1)
    theta = cm.theta_from_physical(cam, x)
    a = cm.depth_row(cm.motion_rows(theta, cm.motion_regressor(s)))
    assert a.shape == (6,)
    fd = richardson(lambda t: np.array([cm.project(cam, kin().state(q + t * qdot), x)[1]]))
    terms = np.abs(cam.M[2, :3]).max() * np.abs(cm.dc_dq(s, x)).max() * np.abs(qdot).sum()
    assert_rel(fd, [a @ qdot], 1e-8, float(terms))


@SETTINGS
@given(joints, cameras(), points)
def test_motion_rows_are_omega_times_dc_dq(q, cam, x):
    """N = Θ P has rows Ω_k ∂c/∂q (MATH.md §3) without using ᵇx separately."""
    s = kin().state(q)
    theta = cm.theta_from_physical(cam, x)
    N = cm.motion_rows(theta, cm.motion_regressor(s))
    Omega = cam.M[:, :3]
    expected = Omega @ cm.dc_dq(s, x)
    assert_rel(N, expected, 1e-10, float(np.abs(Omega).max() * np.abs(cm.dc_dq(s, x)).max()))
    # the last row of P is zero (χ does not move)
    np.testing.assert_array_equal(cm.motion_regressor(s)[12], np.zeros(6))


# --------------------------------------------------------------------------- regressors


@SETTINGS
@given(joints, cameras(), points, velocities)
def test_regressors_reproduce_A_qdot_and_depth_rate_exactly(q, cam, x, qdot):
    s = kin().state(q)
    y, _ = cm.project(cam, s, x)
    assume(np.all(np.abs(y) < 1e5))
    theta = cm.theta_from_physical(cam, x)
    P = cm.motion_regressor(s)
    N = cm.motion_rows(theta, P)
    A = cm.interaction_matrix(N, y)
    a = cm.depth_row(N)
    Yq = cm.Y(P, qdot, y)
    Yz = cm.Y_z(P, qdot)
    assert Yq.shape == (2, cm.N_THETA) and Yz.shape == (3, cm.N_THETA)
    scale = float(np.abs(A).max() * np.abs(qdot).sum())
    assert_rel(Yq @ theta, A @ qdot, 1e-10, scale)
    assert_rel(Yz[2] @ theta, a @ qdot, 1e-10, float(np.abs(a).max() * np.abs(qdot).sum()))
    # Y_z's rows give N q̇ (all three)
    assert_rel(Yz @ theta, N @ qdot, 1e-10, float(np.abs(N).max() * np.abs(qdot).sum()))


@SETTINGS
@given(joints, velocities, _in((0.0, 640.0)), _in((0.0, 480.0)))
def test_regressor_Y_is_linear_in_qdot(q, qdot, u, v):
    P = cm.motion_regressor(kin().state(q))
    y = np.array([u, v])
    total = sum(qdot[i] * cm.Y(P, np.eye(6)[i], y) for i in range(6))
    np.testing.assert_allclose(cm.Y(P, qdot, y), total, rtol=1e-12, atol=1e-10)
    total_z = sum(qdot[i] * cm.Y_z(P, np.eye(6)[i]) for i in range(6))
    np.testing.assert_allclose(cm.Y_z(P, qdot), total_z, rtol=1e-12, atol=1e-12)
    # and ρ(q, q̇) matches MATH.md §4 written out
    s = kin().state(q)
    w, vel = s.J_w @ qdot, s.J_v @ qdot
    rho = np.concatenate(
        [(-cm.sk(w) @ s.R.T).ravel(), cm.sk(w) @ s.R.T @ s.xi - vel, [0.0]]
    )
    np.testing.assert_allclose(P @ qdot, rho, atol=1e-13)


@SETTINGS
@given(joints, cameras(), cameras(), points, points, velocities)
def test_interaction_matrix_error_is_Y_times_parameter_error(q, cam, cam_hat, x, x_hat, qdot):
    """(Â − A) q̇ = Y (θ̂ − θ), with Y at the measured pixel."""
    s = kin().state(q)
    y, _ = cm.project(cam, s, x)
    assume(np.all(np.abs(y) < 1e5))
    theta = cm.theta_from_physical(cam, x)
    theta_hat = cm.theta_from_physical(cam_hat, x_hat)
    P = cm.motion_regressor(s)
    A = cm.interaction_matrix(cm.motion_rows(theta, P), y)
    A_hat = cm.interaction_matrix(cm.motion_rows(theta_hat, P), y)
    lhs = (A_hat - A) @ qdot
    rhs = cm.Y(P, qdot, y) @ (theta_hat - theta)
    scale = float((np.abs(A).max() + np.abs(A_hat).max()) * np.abs(qdot).sum())
    assert_rel(rhs, lhs, 1e-10, scale)


# --------------------------------------------------------------------------- θ box


@functools.cache
def default_box():
    return cm.theta_box(BOUNDS, POINT_BOX)


@settings(max_examples=60, deadline=None)
@given(cameras(), points)
def test_theta_box_contains_theta_of_every_camera_and_point_in_the_bounds(cam, x):
    box = default_box()
    assert box.shape == (cm.N_THETA,)
    theta = cm.theta_from_physical(cam, x)
    below, above = theta < box.lo, theta > box.hi
    assert not np.any(below | above), (
        f"θ outside the box at {np.flatnonzero(below | above)}: {theta[below | above]}"
    )


def test_theta_box_contains_the_corners_of_the_bounds():
    """Every combination of interval endpoints (the extreme cameras) lies in the box."""
    rng = np.random.default_rng(7)
    box = default_box()
    b = BOUNDS
    for _ in range(200):
        pick = lambda iv: iv[int(rng.integers(2))]  # noqa: E731
        cam = cm.CameraTruth(
            pick(b.fx_px), pick(b.fy_px), pick(b.cx_px), pick(b.cy_px),
            np.array([pick(iv) for iv in b.mount_xyz_m]),
            np.array([pick(iv) for iv in b.mount_rpy_rad]),
        )
        x = np.array([pick(iv) for iv in POINT_BOX])
        assert box.contains(cm.theta_from_physical(cam, x))


def test_theta_box_of_degenerate_bounds_is_the_point_theta():
    """With zero-width bounds the box collapses onto θ (so it is not trivially huge)."""
    nominal = CFG.camera.nominal
    cam = cm.CameraTruth.from_config(nominal)
    rpy = (0.03, -0.05, 0.02)
    cam = cm.CameraTruth(
        cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, cam.mount_xyz_m, np.array(rpy)
    )
    point = (0.1, -0.2, 0.05)

    def pt(v):
        return (v, v)

    bounds = CameraBoundsConfig(
        fx_px=pt(cam.fx_px), fy_px=pt(cam.fy_px), cx_px=pt(cam.cx_px), cy_px=pt(cam.cy_px),
        mount_xyz_m=tuple(pt(float(v)) for v in cam.mount_xyz_m),
        mount_rpy_rad=tuple(pt(v) for v in rpy),
    )
    box = cm.theta_box(bounds, tuple(pt(v) for v in point))
    theta = cm.theta_from_physical(cam, np.array(point))
    np.testing.assert_allclose(box.lo, theta, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(box.hi, theta, rtol=1e-12, atol=1e-12)
