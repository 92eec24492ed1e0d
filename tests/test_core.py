"""ControlCore: one cycle, and refusal of bad measurements without state change."""

from __future__ import annotations

import numpy as np
import pytest

from sim.kinematic import Q_START, default_scenario, measure
from vscbf_service.cbf import ObstacleMeasurement
from vscbf_service.config import load_config
from vscbf_service.core import ControlCore, PointMeasurement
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
