"""ControlCore: one cycle, and refusal of bad measurements without state change."""

from __future__ import annotations

import numpy as np
import pytest

from sim.kinematic import Q_START, default_scenario, measure
from vscbf_service.config import load_config
from vscbf_service.control.cbf import ObstacleMeasurement
from vscbf_service.control.core import ControlCore, PointMeasurement
from vscbf_service.errors import MeasurementError, VscbfError


@pytest.fixture()
def primed():
    cfg = load_config()
    core = ControlCore(cfg)
    sc = default_scenario(cfg, 0, with_obstacles=False)
    target, obstacles, _, _ = measure(sc, core.kin, sc.q0, core.image_size_px)
    step = core.step(sc.q0, 1 / 30, target, obstacles, y_d_px=sc.y_d_px)
    return core, sc, target, step


def test_step_returns_a_checked_command(primed):
    core, _, _, step = primed
    assert step.ok and step.u.shape == (6,)
    assert np.all(np.abs(step.u) <= core.limits + 1e-12)
    assert step.target is not None and step.target.samples == 1
    assert step.dy_px is not None


BAD = [
    ("nan pixel", PointMeasurement(np.array([np.nan, 10.0]), 0.3), {}),
    ("nan depth", PointMeasurement(np.array([100.0, 10.0]), float("nan")), {}),
    ("zero depth", PointMeasurement(np.array([100.0, 10.0]), 0.0), {}),
    ("negative depth", PointMeasurement(np.array([100.0, 10.0]), -0.2), {}),
    ("outside image", PointMeasurement(np.array([700.0, 10.0]), 0.3), {}),
    ("wrong shape", PointMeasurement(np.array([1.0, 2.0, 3.0]), 0.3), {}),
    ("obstacle nan depth", PointMeasurement(np.array([100.0, 10.0]), 0.3),
     {"o": ObstacleMeasurement(np.array([200.0, 200.0]), 30.0, float("nan"))}),
    ("obstacle outside", PointMeasurement(np.array([100.0, 10.0]), 0.3),
     {"o": ObstacleMeasurement(np.array([-5.0, 200.0]), 30.0, 0.2)}),
]


@pytest.mark.parametrize(("label", "target", "obstacles"), BAD, ids=[b[0] for b in BAD])
def test_bad_measurement_raises_and_changes_nothing(primed, label, target, obstacles):
    core, sc, _, _ = primed
    theta = core.target.theta.copy()
    count = core.target.memory.count
    R = core.target.memory.R.copy()
    with pytest.raises(MeasurementError) as info:
        core.step(Q_START, 1 / 30, target, obstacles, y_d_px=sc.y_d_px)
    assert isinstance(info.value, VscbfError)
    assert str(info.value)  # a message that names the problem
    np.testing.assert_array_equal(core.target.theta, theta)
    assert core.target.memory.count == count
    np.testing.assert_array_equal(core.target.memory.R, R)
    assert "o" not in core.obstacles


def test_bad_time_step_raises(primed):
    core, sc, target, _ = primed
    with pytest.raises(MeasurementError, match="time step"):
        core.step(sc.q0, 0.0, target, {}, y_d_px=sc.y_d_px)


def test_sighting_box_contains_the_truth_for_any_camera_in_the_box():
    """The obstacle box refined at first sighting is sound: it holds the true θ_O."""
    from sim.kinematic import corner_camera, sample_camera
    from vscbf_service.control import camera_model as cm

    cfg = load_config()
    core = ControlCore(cfg)
    rng = np.random.default_rng(21)
    widths = []
    for i in range(400):
        cam = (sample_camera(cfg.camera.bounds, rng) if i % 2
               else corner_camera(cfg.camera.bounds, int(rng.integers(1024))))
        flange = core.kin.state(Q_START + rng.normal(scale=0.2, size=6))
        pixel, depth = rng.uniform([0, 0], [639, 479]), rng.uniform(0.06, 0.5)
        R_c, t_c = cam.extrinsic
        point = flange.R @ (R_c.T @ (np.linalg.solve(cam.K, np.r_[pixel, 1.0]) * depth - t_c)) + flange.xi
        ws = np.array(cfg.workspace.point_box_m)
        if np.any(point < ws[:, 0]) or np.any(point > ws[:, 1]):
            continue  # Assumption 1: tracked points lie in the workspace box
        y, z = cm.project(cam, flange, point)
        # a measurement within the configured tolerances
        y_meas = y + rng.uniform(-1, 1, 2) * cfg.workspace.sighting_pixel_tolerance_px
        z_meas = z * (1 + rng.uniform(-0.5, 0.5) * cfg.workspace.sighting_depth_tolerance_rel)
        box = core.sighting_box(flange, PointMeasurement(y_meas, z_meas))
        assert box.contains(cm.theta_from_physical(cam, point), tol=1e-9)
        widths.append(np.mean(box.hi - box.lo))
    assert len(widths) > 100
    # and it is tighter than the workspace box (median width ratio 0.46 with the camera looking
    # straight down, 0.50 with it tilted 0.6 rad towards the gripper: the interval enclosure of
    # the mounting's rotation is wider about -0.6 rad than about 0; issue 13)
    assert np.median(widths) < 0.6 * np.mean(core.box.hi - core.box.lo)
