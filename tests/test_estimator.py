"""vscbf_service.control.estimator: Lyapunov identity (MATH.md §5), sample memory, discrete update."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from vscbf_service.config import VscbfConfig, gain_matrix
from vscbf_service.control import camera_model as cm
from vscbf_service.control.controller import servo_term
from vscbf_service.control.estimator import (
    AdaptiveEstimator,
    SampleMemory,
    check_measurement,
    gamma_diagonal,
)
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.errors import MeasurementError, VscbfError

CFG = VscbfConfig()
BOUNDS = CFG.camera.bounds
POINT_BOX = CFG.workspace.point_box_m
IMAGE = (CFG.camera.width_px, CFG.camera.height_px)
#: a configuration with the flange (and the camera) looking down at the table
Q_LOOK_DOWN = np.array([0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])


@functools.cache
def kin() -> UR3Kinematics:
    return UR3Kinematics()


@functools.cache
def box():
    return cm.theta_box(BOUNDS, POINT_BOX)


def random_camera(rng: np.random.Generator) -> cm.CameraTruth:
    b = BOUNDS

    def u(iv):
        return float(rng.uniform(*iv))

    return cm.CameraTruth(
        u(b.fx_px), u(b.fy_px), u(b.cx_px), u(b.cy_px),
        np.array([u(iv) for iv in b.mount_xyz_m]),
        np.array([u(iv) for iv in b.mount_rpy_rad]),
    )


def random_point(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(*iv) for iv in POINT_BOX])


def random_spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    L = rng.normal(size=(n, n))
    return scale * (L @ L.T + n * np.eye(n))


def nominal_theta() -> np.ndarray:
    """θ̂(0): the nominal camera and the centre of the point box."""
    centre = np.array([(lo + hi) / 2 for lo, hi in POINT_BOX])
    return cm.theta_from_physical(cm.CameraTruth.from_config(CFG.camera.nominal), centre)


def sample(cam: cm.CameraTruth, q: np.ndarray, x: np.ndarray):
    """(r, y, ᶜz, s) of the point x seen by the true camera at q."""
    s = kin().state(q)
    y, z = cm.project(cam, s, x)
    return cm.regressor_row(s), y, z, z * np.array([y[0], y[1], 1.0])


def visible_samples(rng, cam, x, n, spread=0.5):
    """n samples of x from distinct poses around Q_LOOK_DOWN where x is in the image."""
    out = []
    for _ in range(20000):
        q = Q_LOOK_DOWN + rng.uniform(-spread, spread, 6)
        r, y, z, _ = sample(cam, q, x)
        if z > 0.05 and 0 <= y[0] <= IMAGE[0] - 1 and 0 <= y[1] <= IMAGE[1] - 1:
            out.append((q, r, y, z))
            if len(out) == n:
                return out
    raise AssertionError("could not find enough poses that see the point")


def visible_point(rng):
    """A point in the point box below the look-down camera."""
    x = np.array([-0.37, -0.11, 0.02]) + rng.uniform(-0.04, 0.04, 3)
    assert all(lo <= v <= hi for v, (lo, hi) in zip(x, POINT_BOX, strict=True))
    return x


def estimator(theta0=None, K=None, gamma=None, scaling=None, memory_size=None):
    e = CFG.estimator
    K = gain_matrix(e.K) if K is None else K
    g = gamma_diagonal(
        e.gamma if gamma is None else gamma, box(), e.scaling if scaling is None else scaling
    )
    return AdaptiveEstimator(
        nominal_theta() if theta0 is None else theta0,
        box(),
        K,
        g,
        e.memory_size if memory_size is None else memory_size,
        e.min_leverage,
        IMAGE,
    )


# --------------------------------------------------------------------------- Lyapunov (§5)


def _lyapunov_terms(seed: int, paper_sign: bool = False):
    """dV/dt along the continuous law and MATH.md's closed form, for random everything."""
    rng = np.random.default_rng(seed)
    cam, x = random_camera(rng), random_point(rng)
    theta = cm.theta_from_physical(cam, x)
    theta_hat = cm.theta_from_physical(random_camera(rng), random_point(rng))  # in the box
    B = random_spd(rng, 2, 1e-6)
    K = random_spd(rng, 3, 0.5)
    est = estimator(theta0=theta_hat, K=K, gamma=float(rng.uniform(1e-3, 10.0)))
    Gamma = np.diag(est.gamma)
    # memory: samples of the true camera at random poses (the identity is algebraic)
    for _ in range(30):
        r, _, _, s = sample(cam, rng.uniform(-math.pi, math.pi, 6), x)
        est.memory.offer(r, s)
    assert est.memory.count >= 13
    # the current pose, where the point is in front of the camera
    for _ in range(1000):
        q = rng.uniform(-math.pi, math.pi, 6)
        fl = kin().state(q)
        y, z = cm.project(cam, fl, x)
        if z > 0.05:
            break
    y_d = np.array([rng.uniform(0, IMAGE[0]), rng.uniform(0, IMAGE[1])])
    dy = y - y_d
    P = cm.motion_regressor(fl)
    A = cm.interaction_matrix(cm.motion_rows(theta, P), y)
    A_hat = cm.interaction_matrix(cm.motion_rows(theta_hat, P), y)
    qdot = -A_hat.T @ B @ dy  # û
    ydot = A @ qdot / z
    g = servo_term(P, qdot, y, B, dy, z)
    mem = est.memory_term(theta_hat)
    theta_hat_dot = np.linalg.solve(Gamma, (-g if paper_sign else g) + mem)
    dtheta = theta_hat - theta
    dV = dy @ B @ ydot + dtheta @ Gamma @ theta_hat_dot
    m = est.memory
    e = m.s[: m.count] - m.r[: m.count] @ theta_hat.reshape(3, cm.N_ROW).T  # e_j, k x 3
    closed = -(dy @ B @ A_hat @ A_hat.T @ B @ dy) / z - np.einsum("ji,ik,jk->", e, K, e)
    scale = abs(dy @ B @ ydot) + abs(dtheta @ g) + abs(dtheta @ mem)
    return dV, closed, scale, (dy @ B @ A_hat @ A_hat.T @ B @ dy) / z, dtheta @ g


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_lyapunov_derivative_equals_math_closed_form(seed):
    dV, closed, scale, _, _ = _lyapunov_terms(seed)
    assert closed <= 0.0
    assert abs(dV - closed) <= 1e-10 * scale, (dV, closed, scale)


@pytest.mark.parametrize("seed", range(8))
def test_lyapunov_identity_fails_with_the_papers_sign(seed):
    """With −(1/ᶜz)Γ⁻¹YᵀBΔy (paper (27b)) a cross term 2Δθᵀg remains."""
    dV, closed, scale, first, cross = _lyapunov_terms(seed, paper_sign=True)
    assert abs(dV - closed) > 1e-3 * abs(first), (dV, closed, first)
    assert abs(dV - closed) > 1e3 * 1e-10 * scale  # far outside the identity's tolerance
    # the remainder is exactly the uncancelled cross term −2 Δθᵀ g = −(2/ᶜz) ΔyᵀB(Â − A)q̇
    assert abs((dV - closed) - (-2 * cross)) <= 1e-10 * scale
    dV_ok, closed_ok, _, _, _ = _lyapunov_terms(seed)
    assert closed == closed_ok
    assert abs(dV_ok - closed_ok) <= 1e-10 * scale


def test_memory_term_is_the_sum_over_samples():
    rng = np.random.default_rng(11)
    cam, x = random_camera(rng), random_point(rng)
    K = random_spd(rng, 3, 1.0)
    est = estimator(K=K)
    for _ in range(25):
        r, _, _, s = sample(cam, rng.uniform(-math.pi, math.pi, 6), x)
        est.memory.offer(r, s)
    theta_hat = cm.theta_from_physical(random_camera(rng), random_point(rng))
    m = est.memory
    total = np.zeros(cm.N_THETA)
    H = np.zeros((cm.N_THETA, cm.N_THETA))
    for r, s in zip(m.r[: m.count], m.s[: m.count], strict=True):
        Phi = np.kron(np.eye(3), r[None, :])
        total += Phi.T @ K @ (s - Phi @ theta_hat)
        H += Phi.T @ K @ Phi
    np.testing.assert_allclose(est.memory_term(theta_hat), total, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(est.information(), H, rtol=1e-10, atol=1e-10)
    # noise-free samples: the memory term vanishes at the true θ
    theta = cm.theta_from_physical(cam, x)
    np.testing.assert_allclose(
        est.memory_term(theta), 0.0, atol=1e-9 * np.abs(total).max()
    )


# --------------------------------------------------------------------------- memory


def _random_rows(rng, n):
    return [cm.regressor_row(kin().state(rng.uniform(-math.pi, math.pi, 6))) for _ in range(n)]


def test_memory_from_distinct_poses_has_full_rank():
    rng = np.random.default_rng(1)
    m = SampleMemory(CFG.estimator.memory_size, CFG.estimator.min_leverage)
    for r in _random_rows(rng, 30):
        m.offer(r, np.ones(3))
    assert m.count >= 20
    assert np.linalg.matrix_rank(m.r[: m.count]) == cm.N_ROW
    assert math.isfinite(m.condition_number())
    np.testing.assert_allclose(m.R, m.r[: m.count].T @ m.r[: m.count], atol=1e-10)
    H = np.kron(np.eye(3), m.R)
    assert np.linalg.matrix_rank(H) == cm.N_THETA
    est = estimator()
    for r in _random_rows(rng, 30):
        est.memory.offer(r, np.ones(3))
    assert np.linalg.matrix_rank(est.information()) == cm.N_THETA


def test_condition_number_is_infinite_below_rank_13():
    rng = np.random.default_rng(2)
    m = SampleMemory(24, 0.05)
    for r in _random_rows(rng, 12):
        assert m.offer(r, np.ones(3))
    assert m.count == 12
    assert m.condition_number() == math.inf


@pytest.mark.parametrize("filled", [5, 24])
def test_near_identical_poses_are_refused(filled):
    rng = np.random.default_rng(3)
    m = SampleMemory(24, CFG.estimator.min_leverage)
    qs = []
    while m.count < filled:
        q = rng.uniform(-math.pi, math.pi, 6)
        if m.offer(cm.regressor_row(kin().state(q)), np.ones(3)):
            qs.append(q)
    R_before, count = m.R.copy(), m.count
    # re-offer every stored pose, slightly perturbed, in an order in which consecutive
    # offers are far apart (so this is the memory's judgement, not a repeat filter)
    for q in qs[::2] + qs[1::2]:
        assert not m.offer(cm.regressor_row(kin().state(q + 1e-7)), np.ones(3))
    for j in range(m.count):
        assert not m.offer(m.r[j].copy(), np.ones(3))
    assert m.count == count
    np.testing.assert_array_equal(m.R, R_before)
    # a genuinely new pose is still welcome while there is room
    if filled < 24:
        assert m.offer(cm.regressor_row(kin().state(rng.uniform(-3, 3, 6))), np.ones(3))


def test_exchange_never_decreases_det_R():
    rng = np.random.default_rng(4)
    m = SampleMemory(24, CFG.estimator.min_leverage)
    for r in _random_rows(rng, 40):
        m.offer(r, np.ones(3))
    assert m.count == 24
    exchanges = 0
    for _ in range(150):
        sign, before = np.linalg.slogdet(m.R)
        assert sign > 0
        kept = m.offer(cm.regressor_row(kin().state(rng.uniform(-math.pi, math.pi, 6))), np.ones(3))
        sign, after = np.linalg.slogdet(m.R)
        assert sign > 0
        if kept:
            exchanges += 1
            assert after > before
        else:
            assert after == before
        assert m.count == 24
    assert exchanges > 0
    np.testing.assert_allclose(m.R, m.r.T @ m.r, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------- discrete update


def _converge(est, samples, theta, dt, steps):
    for i in range(steps):
        _, r, y, z = samples[i % len(samples)]
        est.update(r, y, z, dt)
        assert est.box.contains(est.theta)
    return np.linalg.norm(est.theta - theta) / np.linalg.norm(theta)


@pytest.mark.parametrize("dt", [1 / 30, 1.0])
@pytest.mark.parametrize("seed", [0, 1])
def test_update_converges_to_true_theta_for_any_dt(seed, dt):
    """Noise-free samples: θ̂ → θ to 1e-6, with gains for which explicit Euler at this dt
    would diverge (dt·λ_max(Γ⁻¹H) ≫ 2): the implicit step is stable at the loop's rate.

    K weights the depth row like the pixel rows (K_33 ~ f²): with K = I its 13
    parameters converge orders of magnitude slower (see the default-gains test below).
    """
    rng = np.random.default_rng(seed)
    cam, x = random_camera(rng), visible_point(rng)
    theta = cm.theta_from_physical(cam, x)
    assert box().contains(theta)
    samples = visible_samples(rng, cam, x, 40)
    est = estimator(K=np.diag([1.0, 1.0, 1e5]))
    err0 = np.linalg.norm(est.theta - theta) / np.linalg.norm(theta)
    assert err0 > 1e-2
    err = _converge(est, samples, theta, dt, 600)
    assert est.memory.count >= 20
    Gi = 1 / np.sqrt(est.gamma)
    lam_max = np.linalg.eigvalsh(Gi[:, None] * est.information() * Gi[None, :]).max()
    assert dt * lam_max > 2  # explicit Euler would be unstable here
    assert err < 1e-6, err
    assert est.status().residual_px < 1e-6


@pytest.mark.parametrize("dt", [1 / 30, 1.0])
def test_update_converges_with_unit_gain_scaling(dt):
    rng = np.random.default_rng(5)
    cam, x = random_camera(rng), visible_point(rng)
    theta = cm.theta_from_physical(cam, x)
    samples = visible_samples(rng, cam, x, 40)
    est = estimator(K=np.eye(3), gamma=1e-3, scaling="none")
    err = _converge(est, samples, theta, dt, 600)
    assert err < 1e-6, err


@pytest.mark.parametrize("dt", [1 / 30, 1.0])
def test_update_with_default_gains_converges_the_pixel_rows(dt):
    """The configured gains: rows 1–2 of θ (the pixel rows) converge within 600 updates."""
    rng = np.random.default_rng(6)
    cam, x = random_camera(rng), visible_point(rng)
    theta = cm.theta_from_physical(cam, x)
    samples = visible_samples(rng, cam, x, 40)
    est = estimator()
    _converge(est, samples, theta, dt, 600)
    pix = slice(0, 2 * cm.N_ROW)
    err = np.linalg.norm((est.theta - theta)[pix]) / np.linalg.norm(theta[pix])
    assert err < 1e-6, err


def test_update_with_default_gains_converges_the_depth_row():
    rng = np.random.default_rng(6)
    cam, x = random_camera(rng), visible_point(rng)
    theta = cm.theta_from_physical(cam, x)
    samples = visible_samples(rng, cam, x, 40)
    est = estimator()
    _converge(est, samples, theta, 1 / 30, 600)
    row3 = slice(2 * cm.N_ROW, 3 * cm.N_ROW)
    err = np.linalg.norm((est.theta - theta)[row3]) / np.linalg.norm(theta[row3])
    assert err < 1e-6, err


def test_projection_keeps_theta_inside_the_box():
    rng = np.random.default_rng(7)
    cam, x = random_camera(rng), visible_point(rng)
    samples = visible_samples(rng, cam, x, 30)
    est = estimator()
    clipped = 0
    for i, (_, r, y, z) in enumerate(samples * 2):
        push = 1e9 * rng.choice([-1.0, 1.0], size=cm.N_THETA) * (1 + i % 3)
        est.update(r, y, z, 1 / 30, servo_term=push)
        assert est.box.contains(est.theta)
        clipped += int(np.sum((est.theta == est.box.lo) | (est.theta == est.box.hi)))
    assert clipped > 0  # the projection was active


def test_update_reports_status():
    rng = np.random.default_rng(8)
    cam, x = random_camera(rng), visible_point(rng)
    samples = visible_samples(rng, cam, x, 2)
    est = estimator()
    _, r, y, z = samples[0]
    status = est.update(r, y, z, 1 / 30)
    assert status.samples == 1 and status.accepted
    assert status.condition_number == math.inf
    status = est.update(r, y, z, 1 / 30)
    assert status.samples == 1 and not status.accepted


# --------------------------------------------------------------------------- bad measurements


def _primed_estimator():
    rng = np.random.default_rng(9)
    cam, x = random_camera(rng), visible_point(rng)
    samples = visible_samples(rng, cam, x, 16)
    est = estimator()
    for _, r, y, z in samples[:15]:
        est.update(r, y, z, 1 / 30)
    return est, samples[15]


GOOD = object()


@pytest.mark.parametrize(
    ("y", "z", "dt", "r", "servo"),
    [
        (np.array([np.nan, 100.0]), GOOD, GOOD, GOOD, None),
        (np.array([100.0, np.inf]), GOOD, GOOD, GOOD, None),
        (GOOD, np.nan, GOOD, GOOD, None),
        (GOOD, 0.0, GOOD, GOOD, None),
        (GOOD, -0.3, GOOD, GOOD, None),
        (GOOD, np.inf, GOOD, GOOD, None),
        (np.array([-1.0, 100.0]), GOOD, GOOD, GOOD, None),
        (np.array([640.0, 100.0]), GOOD, GOOD, GOOD, None),
        (np.array([100.0, 480.0]), GOOD, GOOD, GOOD, None),
        (np.array([100.0, -0.5]), GOOD, GOOD, GOOD, None),
        (np.array([100.0, 100.0, 1.0]), GOOD, GOOD, GOOD, None),
        (np.array([[100.0, 100.0]]), GOOD, GOOD, GOOD, None),
        (GOOD, np.array([0.3, 0.3]), GOOD, GOOD, None),
        (GOOD, GOOD, 0.0, GOOD, None),
        (GOOD, GOOD, -1 / 30, GOOD, None),
        (GOOD, GOOD, np.nan, GOOD, None),
        (GOOD, GOOD, np.inf, GOOD, None),
        (GOOD, GOOD, GOOD, np.zeros(12), None),
        (GOOD, GOOD, GOOD, np.full(13, np.nan), None),
        (GOOD, GOOD, GOOD, GOOD, np.zeros(38)),
        (GOOD, GOOD, GOOD, GOOD, np.full(39, np.nan)),
    ],
)
def test_bad_measurement_raises_and_leaves_state_unchanged(y, z, dt, r, servo):
    est, (_, r_ok, y_ok, z_ok) = _primed_estimator()
    theta, count, R = est.theta.copy(), est.memory.count, est.memory.R.copy()
    version = est.memory.version
    args = (
        r_ok if r is GOOD else r,
        y_ok if y is GOOD else y,
        z_ok if z is GOOD else z,
        1 / 30 if dt is GOOD else dt,
    )
    with pytest.raises(MeasurementError) as info:
        est.update(*args, servo_term=servo)
    assert isinstance(info.value, VscbfError)
    np.testing.assert_array_equal(est.theta, theta)
    assert est.memory.count == count
    assert est.memory.version == version
    np.testing.assert_array_equal(est.memory.R, R)
    # and the good measurement is still accepted afterwards
    est.update(r_ok, y_ok, z_ok, 1 / 30)
    assert est.memory.count == count + 1


def test_check_measurement_accepts_image_corners_and_refuses_outside():
    for y in ([0.0, 0.0], [639.0, 479.0], [319.5, 240.25]):
        np.testing.assert_array_equal(check_measurement(np.array(y), 0.4, (640, 480), "p"), y)
    with pytest.raises(MeasurementError, match="target"):
        check_measurement(np.array([639.5, 10.0]), 0.4, (640, 480), "target")


def test_gamma_diagonal():
    b = box()
    g = gamma_diagonal(2.0, b, "box")
    np.testing.assert_allclose(g * (b.hi - b.lo) ** 2, 2.0, rtol=1e-12)
    np.testing.assert_array_equal(gamma_diagonal(2.0, b, "none"), np.full(cm.N_THETA, 2.0))
    assert np.all(g > 0)


def test_constructor_refuses_theta_outside_the_box():
    theta = nominal_theta()
    theta[0] = box().hi[0] + 1.0
    with pytest.raises(ValueError):
        estimator(theta0=theta)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_servo_term_is_Y_transpose_B_dy_over_depth(seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-math.pi, math.pi, 6)
    P = cm.motion_regressor(kin().state(q))
    qdot, y = rng.normal(size=6), rng.uniform(0, 640, 2)
    B, dy, z = random_spd(rng, 2, 1.0), rng.normal(size=2) * 100, float(rng.uniform(0.1, 1))
    assume(z > 0)
    expected = cm.Y(P, qdot, y).T @ B @ dy / z
    np.testing.assert_allclose(
        servo_term(P, qdot, y, B, dy, z), expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max()
    )
