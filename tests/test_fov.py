"""Field-of-view rows (MATH.md §8): the identities, the exact robust form, and the target kept in view."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.kinematic import Q_START, measure, sample_camera, scenario_for_camera
from vscbf_service.config import load_config
from vscbf_service.control import camera_model as cm
from vscbf_service.control.cbf import rate_row, worst_case_rate
from vscbf_service.control.core import ControlCore
from vscbf_service.control.fov import FOV_NAMES, FovTarget, fov_barriers, fov_rate_coefficients
from vscbf_service.control.kinematics import UR3Kinematics

CFG = load_config()
KIN = UR3Kinematics()
_E = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def test_barriers_are_the_distances_beyond_the_margin():
    h = fov_barriers(np.array([30.0, 400.0]), (640, 480), 10.0)
    assert h == pytest.approx([20.0, 600.0, 390.0, 70.0])


@pytest.mark.parametrize("seed", range(5))
def test_rate_is_e_transpose_A_u_over_depth_for_the_true_theta(seed):
    rng = np.random.default_rng(seed)
    cam = sample_camera(CFG.camera.bounds, rng)
    q = Q_START + rng.normal(scale=0.1, size=6)
    flange = KIN.state(q)
    point = np.array([-0.168, -0.112, 0.0]) + rng.normal(scale=0.02, size=3)
    y, z = cm.project(cam, flange, point)
    theta = cm.theta_from_physical(cam, point)
    P = cm.motion_regressor(flange)
    u = rng.normal(scale=0.3, size=6)
    A = cm.interaction_matrix(cm.motion_rows(theta, P), y)
    # the image velocity by finite differences through the true projection, and ẏ = A u / ᶜz
    eps = 1e-7
    y2, _ = cm.project(cam, KIN.state(q + eps * u), point)
    ydot = (y2 - y) / eps
    assert A @ u / z == pytest.approx(ydot, rel=1e-4, abs=1e-3)
    C = fov_rate_coefficients(y, z)
    for i in range(4):
        assert rate_row(C[i], theta, P) @ u == pytest.approx(_E[i] @ ydot, rel=1e-4, abs=1e-3)


def test_the_filters_row_is_the_exact_worst_case_over_the_box():
    rng = np.random.default_rng(3)
    core = ControlCore(CFG, KIN)
    flange = KIN.state(Q_START)
    P = cm.motion_regressor(flange)
    box = core.box
    target = FovTarget(np.array([50.0, 420.0]), 0.3, box)
    h, lin, beta = core.filter.fov_data(P, target)
    C = fov_rate_coefficients(target.y_px, target.depth_m)
    for _ in range(20):
        u = rng.normal(scale=0.4, size=6)
        robust = lin @ u - beta @ np.abs(P[:12] @ u)
        for i in range(4):
            assert robust[i] == pytest.approx(worst_case_rate(C[i], P, box.lo, box.hi, u), rel=1e-9, abs=1e-9)
        # and no θ in the box does worse (a sample of its corners)
        for _ in range(5):
            theta = np.where(rng.uniform(size=box.lo.size) < 0.5, box.lo, box.hi)
            assert all(rate_row(C[i], theta, P) @ u >= robust[i] - 1e-9 for i in range(4))
    assert h == pytest.approx(fov_barriers(target.y_px, (640, 480), CFG.filter.fov_margin_px))


def _push_out(margin_px: float) -> tuple[float, bool]:
    """Servo the target towards a pixel beyond the right border; its least distance to the border [px]
    and whether it left the image."""
    cfg = dataclasses.replace(CFG, filter=dataclasses.replace(CFG.filter, fov_margin_px=margin_px))
    cam = sample_camera(cfg.camera.bounds, np.random.default_rng(1))
    scenario = scenario_for_camera(cfg, cam, with_obstacles=False, kinematics=KIN)
    core = ControlCore(cfg, KIN)
    q, dt = scenario.q0.copy(), 1.0 / cfg.loop.rate_hz
    y_d = np.array([900.0, 240.0])  # beyond the right border: the nominal command carries the target out
    least = np.inf
    for _ in range(240):
        target, _, y, _ = measure(scenario, KIN, q, core.image_size_px)
        if target is None:
            return least, True
        least = min(least, y[0], y[1], 640 - y[0], 480 - y[1])
        step = core.step(q, dt, target, {}, y_d_px=y_d)
        assert step.ok
        if margin_px > 0:
            assert [c.name for c in step.fov] == list(FOV_NAMES)
        q = q + step.u * dt
    return least, False


def test_the_target_stays_in_view_with_the_rows_and_leaves_without():
    least, left = _push_out(10.0)
    assert not left and least >= 10.0 - 1.0  # discrete time: within a pixel of the margin
    _, left_without = _push_out(0.0)
    assert left_without
