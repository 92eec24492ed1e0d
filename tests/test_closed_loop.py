"""The kinematic proof of the control core (issue 2): closed loop through the true projection."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.kinematic import default_scenario, run_kinematic
from vscbf_service.config import load_config
from vscbf_service.kinematics import UR3Kinematics

SEEDS = [0, 1, 2, 3]


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def kin():
    return UR3Kinematics()


@pytest.fixture(scope="module")
def runs(cfg, kin):
    out = {}
    for seed in SEEDS:
        scenario = default_scenario(cfg, seed)
        out[seed] = {
            mode: run_kinematic(cfg, scenario, mode=mode, max_time_s=25.0, kinematics=kin)
            for mode in ("exact", "paper", "off")
        }
    return out


@pytest.mark.parametrize("seed", SEEDS)
def test_miscalibrated_camera_converges(runs, seed):
    """Image error below 0.5 px; θ̂ within 1 % after the excitation phase."""
    run = runs[seed]["exact"]
    assert run.dy_norm_px[-1] < 0.5
    assert run.final_theta_rel_err < 0.01
    # the error at the start was far above 1 %: the estimator did the work
    assert run.theta_rel_err[0] > 0.05


def test_truth_is_really_miscalibrated(cfg):
    nominal = default_scenario(cfg, None, with_obstacles=False).camera
    for seed in SEEDS:
        cam = default_scenario(cfg, seed, with_obstacles=False).camera
        assert abs(cam.fx_px - nominal.fx_px) > 1.0 or abs(cam.cx_px - nominal.cx_px) > 1.0


@pytest.mark.parametrize("seed", SEEDS)
def test_exact_keeps_every_h_nonnegative(runs, seed):
    run = runs[seed]["exact"]
    hs = np.array(run.h)
    assert np.any(np.isfinite(hs)), "no obstacle was ever seen"
    assert np.nanmin(hs) >= 0.0
    assert all(run.ok)


@pytest.mark.parametrize("seed", SEEDS)
def test_off_drives_some_h_negative(runs, seed):
    assert runs[seed]["off"].min_h() < 0.0


@pytest.mark.parametrize("seed", SEEDS)
def test_exact_reaches_goal_no_later_than_paper(runs, seed):
    exact, paper = runs[seed]["exact"], runs[seed]["paper"]
    assert math.isfinite(exact.time_to_goal_s)
    assert exact.time_to_goal_s <= paper.time_to_goal_s
