"""The safety filter: modes, exactness of the robust rows, failure handling."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.kinematic import sample_camera
from vscbf_service.config import VscbfConfig
from vscbf_service.control import camera_model as cm
from vscbf_service.control import cbf
from vscbf_service.control.cbf import ObstacleMeasurement
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.control.safety_filter import ObstacleRow, SafetyFilter

Q0 = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])


@pytest.fixture(scope="module")
def setup():
    cfg = VscbfConfig()
    kin = UR3Kinematics()
    box = cm.theta_box(cfg.camera.bounds, cfg.workspace.point_box_m)
    limits = np.array(cfg.robot.operating_speed_limits_rad_s)
    return cfg, kin, box, limits


def make_filter(setup, **changes):
    cfg, _, box, limits = setup
    fcfg = dataclasses.replace(cfg.filter, **changes)
    return SafetyFilter(fcfg, box, limits, np.array(cfg.camera.end_effector_px))


def rows_for(n, box, depth=0.12):
    mid = 0.5 * (box.lo + box.hi)
    return [
        ObstacleRow(
            f"o{i}", ObstacleMeasurement(np.array([300.0 + 25 * i, 300.0]), 40.0, depth + 0.01 * i), mid
        )
        for i in range(n)
    ]


def test_no_obstacles_returns_nominal(setup):
    _, kin, _, limits = setup
    sf = make_filter(setup)
    P = cm.motion_regressor(kin.state(Q0))
    u_nom = 0.5 * limits * np.array([0.3, -0.2, 0.5, 0.1, -0.4, 0.2])
    res = sf.solve(u_nom, P, [])
    assert res.ok and res.status == "solved"
    np.testing.assert_allclose(res.u, u_nom, atol=1e-5)


def test_exact_rows_hold_for_every_theta_in_the_box(setup):
    """The returned u meets ḣ >= −γh for the worst θ in the box (checked directly)."""
    cfg, kin, box, _ = setup
    sf = make_filter(setup)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = Q0 + rng.normal(scale=0.3, size=6)
        P = cm.motion_regressor(kin.state(q))
        u_nom = rng.uniform(-1, 1, size=6) * sf.limits
        rows = rows_for(3, box, depth=rng.uniform(0.09, 0.2))
        res = sf.solve(u_nom, P, rows)
        assert res.ok
        assert np.all(np.abs(res.u) <= sf.limits + 1e-12)
        for row, rep in zip(rows, res.constraints, strict=True):
            c = cbf.rate_coefficients(row.measurement, sf.y_xi, cfg.filter.lambda_m_per_px2)
            worst = cbf.worst_case_rate(c, P, box.lo, box.hi, res.u)
            assert worst >= -cfg.filter.gamma_per_s * rep.h - 1e-9
            # and for random true θ in the box, the true ḣ is no smaller than the worst case
            for theta in box.lo + rng.uniform(size=(5, 39)) * (box.hi - box.lo):
                assert cbf.rate_row(c, theta, P) @ res.u >= worst - 1e-9


def test_exact_is_optimal_against_the_39_variable_form(setup):
    """Same optimum as MATH.md's formulation with 39 auxiliary variables t (cvxpy)."""
    cp = pytest.importorskip("cvxpy")
    cfg, kin, box, _ = setup
    sf = make_filter(setup)
    P = cm.motion_regressor(kin.state(Q0 + 0.1))
    u_nom = sf.limits * np.array([0.9, -0.8, 0.7, 0.9, -0.9, 0.8])
    rows = rows_for(2, box, depth=0.082)
    res = sf.solve(u_nom, P, rows)
    u = cp.Variable(6)
    cons = [cp.abs(u) <= sf.limits]
    for row in rows:
        c = cbf.rate_coefficients(row.measurement, sf.y_xi, cfg.filter.lambda_m_per_px2)
        h = cbf.barrier(row.measurement, sf.y_xi, cfg.filter.lambda_m_per_px2, cfg.filter.d_s_m)
        W = cbf.W_matrix(c, P)
        g_hat = cbf.rate_row(c, row.theta_hat, P)
        t = cp.Variable(39)
        a, b = row.theta_hat - box.lo, row.theta_hat - box.hi
        cons += [t >= cp.multiply(a, W @ u), t >= cp.multiply(b, W @ u),
                 g_hat @ u - cp.sum(t) >= -cfg.filter.gamma_per_s * h]
    cp.Problem(cp.Minimize(cp.sum_squares(u - u_nom)), cons).solve(solver=cp.CLARABEL)
    assert np.linalg.norm(res.u - u.value) < 2e-3 * np.linalg.norm(u_nom)
    assert any(c.active for c in res.constraints)


def test_modes_differ_and_off_passes_nominal(setup):
    _, kin, box, _ = setup
    P = cm.motion_regressor(kin.state(Q0))
    u_nom = np.array([0.5, -0.5, 0.5, 1.0, -1.0, 1.0])
    rows = rows_for(2, box, depth=0.1)
    off = make_filter(setup, mode="off").solve(u_nom, P, rows)
    exact = make_filter(setup, mode="exact").solve(u_nom, P, rows)
    paper = make_filter(setup, mode="paper").solve(u_nom, P, rows)
    lim = np.array(setup[0].robot.operating_speed_limits_rad_s)
    np.testing.assert_allclose(off.u, np.clip(u_nom, -lim, lim))
    assert off.constraints and not any(c.active for c in off.constraints)
    assert np.linalg.norm(exact.u - u_nom) > 1e-3
    # the paper's constant bound is larger than γh here: its rows need the slack
    assert paper.slack_total > 0 and "slack" in paper.reason
    assert exact.slack_total == 0


def test_negative_h_uses_slack_and_says_so(setup):
    _, kin, box, _ = setup
    sf = make_filter(setup)
    P = cm.motion_regressor(kin.state(Q0))
    mid = 0.5 * (box.lo + box.hi)
    row = ObstacleRow("close", ObstacleMeasurement(sf.y_xi + 1.0, 40.0, 0.03), mid)
    res = sf.solve(np.zeros(6), P, [row])
    assert res.constraints[0].h < 0
    assert res.ok
    assert "h < 0 on close" in res.reason
    assert np.all(np.abs(res.u) <= sf.limits + 1e-12)


def test_too_many_obstacles_fails_closed(setup):
    _, kin, box, _ = setup
    sf = make_filter(setup, max_obstacles=2)
    P = cm.motion_regressor(kin.state(Q0))
    res = sf.solve(np.ones(6) * 0.1, P, rows_for(3, box))
    assert not res.ok and np.all(res.u == 0) and "max_obstacles" in res.reason


def test_solver_failure_gives_zero_with_reason(setup, monkeypatch):
    """Infeasible, non-convex or otherwise failed solves command zero and say why."""
    import osqp

    _, kin, box, _ = setup
    sf = make_filter(setup)
    P = cm.motion_regressor(kin.state(Q0))
    infeasible = int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE)
    monkeypatch.setattr(sf, "_osqp_solve", lambda A: (infeasible, "primal infeasible", 40, None))
    res = sf.solve(np.array([0.5, -0.5, 0.5, 1.0, -1.0, 1.0]), P, rows_for(3, box, depth=0.1))
    assert not res.ok
    assert np.all(res.u == 0.0)
    assert res.reason == "OSQP: primal infeasible"


def test_iterate_at_the_iteration_cap_is_certified(setup):
    """A solve stopped at max_iter is checked and scaled until the exact rows hold."""
    cfg, kin, box, _ = setup
    sf = make_filter(setup, max_iter=10, eps_abs=1e-12, eps_rel=1e-12)
    rng = np.random.default_rng(5)
    scaled = 0
    for _ in range(20):
        P = cm.motion_regressor(kin.state(Q0 + rng.normal(scale=0.2, size=6)))
        rows = rows_for(3, box, depth=rng.uniform(0.085, 0.12))
        res = sf.solve(rng.uniform(-1, 1, 6) * sf.limits, P, rows)
        assert res.ok and res.status == "maximum iterations reached"
        scaled += res.scaled_by < 1.0
        for row, rep in zip(rows, res.constraints, strict=True):
            c = cbf.rate_coefficients(row.measurement, sf.y_xi, cfg.filter.lambda_m_per_px2)
            worst = cbf.worst_case_rate(c, P, box.lo, box.hi, res.u)
            assert worst >= -cfg.filter.gamma_per_s * max(rep.h, 0.0) - 1e-9
    assert scaled > 0  # the check did act on some iterates


def test_non_finite_nominal_fails_closed(setup):
    _, kin, _, _ = setup
    sf = make_filter(setup)
    P = cm.motion_regressor(kin.state(Q0))
    res = sf.solve(np.array([np.nan, 0, 0, 0, 0, 0]), P, [])
    assert not res.ok and np.all(res.u == 0)


def test_one_problem_is_reused(setup, monkeypatch):
    """The OSQP problem is set up once; cycles only update it."""
    import osqp

    _, kin, box, _ = setup
    sf = make_filter(setup)
    calls = []
    monkeypatch.setattr(osqp.OSQP, "setup", lambda *a, **k: calls.append(1))
    P = cm.motion_regressor(kin.state(Q0))
    for i in range(5):
        assert sf.solve(np.full(6, 0.01 * i), P, rows_for(i % 3, box)).ok
    assert calls == []


def test_truth_keeps_h_nonnegative_in_discrete_time(setup):
    """Sampled-data check: with a true camera from the box, h stays >= 0 over a step."""
    cfg, kin, _, _ = setup
    sf = make_filter(setup)
    rng = np.random.default_rng(11)
    cam = sample_camera(cfg.camera.bounds, rng)
    flange = kin.state(Q0)
    # an obstacle point just in front of the camera, near the end effector's pixel
    ray = np.linalg.solve(cam.K, np.array([*cfg.camera.end_effector_px, 1.0])) * 0.2
    R_c, t_c = cam.extrinsic
    point = flange.R @ (R_c.T @ (ray - t_c)) + flange.xi
    q = Q0.copy()
    dt = 1 / 30
    theta_o = cm.theta_from_physical(cam, point)
    for _ in range(60):
        f = kin.state(q)
        y, z = cm.project(cam, f, point)
        meas = ObstacleMeasurement(y + 30.0, 40.0, z)
        P = cm.motion_regressor(f)
        # nominal pushes the camera towards the obstacle: −∇h direction (true)
        c = cbf.rate_coefficients(meas, sf.y_xi, cfg.filter.lambda_m_per_px2)
        u_nom = -cbf.rate_row(c, theta_o, P)
        u_nom = u_nom / np.max(np.abs(u_nom) / sf.limits)
        res = sf.solve(u_nom, P, [ObstacleRow("o", meas, theta_o)])
        assert res.ok
        assert res.constraints[0].h >= 0.0
        q = q + res.u * dt
