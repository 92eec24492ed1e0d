"""The kinematic proof of the control core (issue 2): closed loop through the true projection.

Cameras come from anywhere in the box of Assumption 1: random draws and corners of
the box (the extreme miscalibrations). The default run covers 4 draws and 4 corners;
``pytest -m slow`` runs 24 draws and 32 corners.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.kinematic import (
    corner_camera,
    proof_cameras,
    run_kinematic,
    sample_camera,
    scenario_for_camera,
)
from vscbf_service.config import load_config
from vscbf_service.control.camera_model import CameraTruth
from vscbf_service.control.kinematics import UR3Kinematics

CFG = load_config()
KIN = UR3Kinematics()
_ALL = proof_cameras(24, 32)
_FAST_SET = {("seed", s) for s in range(4)} | {("corner", k) for k in (0, 1023, 341, 682)}
FAST = [c for c in _ALL if c in _FAST_SET]
SLOW = [c for c in _ALL if c not in FAST]


def camera(kind: str, k: int) -> CameraTruth:
    if kind == "seed":
        return sample_camera(CFG.camera.bounds, np.random.default_rng(k))
    return corner_camera(CFG.camera.bounds, k)


_cache: dict[tuple[str, int], dict] = {}


def runs(kind: str, k: int) -> dict:
    if (kind, k) not in _cache:
        scenario = scenario_for_camera(CFG, camera(kind, k), kinematics=KIN)
        _cache[(kind, k)] = {
            mode: run_kinematic(CFG, scenario, mode=mode, max_time_s=25.0, kinematics=KIN)
            for mode in ("exact", "paper", "off")
        }
    return _cache[(kind, k)]


def check_proof(kind: str, k: int, *, exact_first: bool = True) -> None:
    r = runs(kind, k)
    exact, paper, off = r["exact"], r["paper"], r["off"]
    # convergence from a miscalibrated camera
    assert exact.dy_norm_px[-1] < 0.5
    assert exact.final_theta_rel_err < 0.01
    assert exact.theta_rel_err[0] > 0.02  # the estimator did the work
    # safety: every h_i >= 0 at every cycle under `exact`; `off` violates
    hs = np.array(exact.h)
    assert np.any(np.isfinite(hs)), "no obstacle was ever seen"
    assert np.nanmin(hs) >= 0.0
    assert all(exact.ok)
    assert off.min_h() < 0.0
    assert math.isfinite(exact.time_to_goal_s)
    # `exact` is the less conservative filter
    if exact_first:
        assert exact.time_to_goal_s <= paper.time_to_goal_s


@pytest.mark.parametrize(("kind", "k"), FAST, ids=[f"{a}{b}" for a, b in FAST])
def test_kinematic_proof(kind, k):
    check_proof(kind, k)


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "k"), SLOW, ids=[f"{a}{b}" for a, b in SLOW])
def test_kinematic_proof_extended(kind, k):
    check_proof(kind, k, exact_first=False)


@pytest.mark.slow
def test_exact_no_later_than_paper_over_the_sweep():
    """Over all 56 cameras, `exact` reaches the goal no later than `paper` in >= 90 %.

    Not in every case: `paper`'s bound is out of reach whenever an obstacle is visible,
    so it flees along ĝ at once, and a flight that takes the obstacle out of view early
    can beat `exact`'s sliding along its (sound, tighter) boundary. Measured: 54 of 56.
    """
    wins = [
        runs(kind, k)["exact"].time_to_goal_s <= runs(kind, k)["paper"].time_to_goal_s for kind, k in _ALL
    ]
    assert sum(wins) >= 0.9 * len(wins)


def test_off_converges_too_without_obstacles():
    """The adaptive servo alone (no obstacles, no filter) converges from a corner camera."""
    scenario = scenario_for_camera(CFG, corner_camera(CFG.camera.bounds, 1023), with_obstacles=False,
                                   kinematics=KIN)
    run = run_kinematic(CFG, scenario, mode="off", kinematics=KIN)
    assert run.dy_norm_px[-1] < 0.5
    assert run.final_theta_rel_err < 0.01


def test_truth_is_really_miscalibrated():
    nominal = CameraTruth.from_config(CFG.camera.nominal)
    for kind, k in FAST:
        cam = camera(kind, k)
        assert abs(cam.fx_px - nominal.fx_px) > 1.0 or abs(cam.cx_px - nominal.cx_px) > 1.0
