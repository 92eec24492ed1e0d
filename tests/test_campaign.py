import json
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from sim.campaign import (
    ARMS,
    SWEEP,
    CampaignSettings,
    FrameDistorter,
    TrialJob,
    ibvs_command,
    make_trial,
    mark_blocked,
    markdown_table,
    run_campaign,
    run_trial_arm,
    scaled_config,
    summarize,
)
from sim.experiment import preset_config
from sim.scene import load_scene
from vscbf_service.control import camera_model as cm
from vscbf_service.control.cbf import ObstacleMeasurement, barrier
from vscbf_service.control.core import PointMeasurement
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.errors import VscbfError
from vscbf_service.frame import Frame, Intrinsics
from vscbf_service.jsonable import jsonable

CFG = preset_config("tuned")
BASE = load_scene("paper")


def test_scaled_config_keeps_h_and_the_command():
    s = 0.5
    half = scaled_config(CFG, s)
    assert (half.camera.width_px, half.camera.height_px) == (320, 240)
    assert half.camera.nominal.fx_px == pytest.approx(CFG.camera.nominal.fx_px * s)
    full_meas = ObstacleMeasurement(np.array([300.0, 200.0]), 80.0, 0.15)
    half_meas = ObstacleMeasurement(np.array([150.0, 100.0]), 40.0, 0.15)
    h_full = barrier(full_meas, np.array(CFG.camera.end_effector_px), CFG.filter.lambda_m_per_px2, 0.08)
    h_half = barrier(half_meas, np.array(half.camera.end_effector_px), half.filter.lambda_m_per_px2, 0.08)
    assert h_half == pytest.approx(h_full)
    assert np.array(half.controller.B) == pytest.approx(np.array(CFG.controller.B) / s**2)
    assert half.estimator.K[2][2] == CFG.estimator.K[2][2]


def test_trials_are_seeded_and_draw_cameras_from_the_box():
    s = CampaignSettings()
    a, b = make_trial(CFG, BASE, 3, 7, s), make_trial(CFG, BASE, 3, 7, s)
    assert a.q0 == b.q0 and a.camera.fx_px == b.camera.fx_px and a.obstacles == b.obstacles
    assert make_trial(CFG, BASE, 4, 7, s).q0 != a.q0
    bounds = CFG.camera.bounds
    for i in range(6):
        cam = make_trial(CFG, BASE, i, 1, s).camera
        assert bounds.fx_px[0] <= cam.fx_px <= bounds.fx_px[1]
        assert bounds.cy_px[0] <= cam.cy_px <= bounds.cy_px[1]
        for (lo, hi), v in zip(bounds.mount_rpy_rad, cam.mount_rpy_rad, strict=True):
            assert lo <= v <= hi


def test_a_blocker_stands_on_the_unfiltered_fingertip_path():
    s = CampaignSettings()
    trials = [make_trial(CFG, BASE, i, 0, s) for i in range(12)]
    blocked = [t for t in trials if t.blocking]
    assert blocked, "no trial drew a blocker"
    for t in blocked:
        assert t.obstacles[0].name == "blocker"


def test_distorter_is_the_identity_for_the_render_camera():
    f = 300.0
    cam = cm.CameraTruth(f, f, 159.5, 119.5, np.zeros(3), np.zeros(3))
    s = CampaignSettings(depth_noise_a_m=0.0, depth_noise_b_per_m=0.0, hole_fraction=0.0, hole_blobs=0)
    distort = FrameDistorter(cam, 320, 240, f, s, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    color = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    depth = rng.uniform(0.2, 1.0, (240, 320)).astype(np.float32)
    k = Intrinsics(320, 240, f, f, 159.5, 119.5)
    out = distort(Frame(color, depth, k, k, 1.0, 0.0, 0.0, 1))
    assert np.array_equal(out.color, color) and np.array_equal(out.depth_m, depth)


def test_distorter_adds_holes_and_keeps_depth_valid():
    cam = cm.CameraTruth(320.0, 300.0, 150.0, 125.0, np.zeros(3), np.zeros(3))
    s = CampaignSettings()
    distort = FrameDistorter(cam, 320, 240, 280.0, s, np.random.default_rng(0))
    k = Intrinsics(320, 240, 280.0, 280.0, 159.5, 119.5)
    frame = Frame(np.zeros((240, 320, 3), np.uint8), np.full((240, 320), 0.5, np.float32), k, k, 1.0, 0, 0, 1)
    out = distort(frame)
    assert out.color_intrinsics.fx == 320.0 and out.color_intrinsics.ppy == 125.0
    holes = np.isnan(out.depth_m).mean()
    assert 0.005 < holes < 0.1
    assert np.nanstd(out.depth_m) == pytest.approx(0.0008 + 0.002 * 0.25, rel=0.2)


def test_ibvs_baseline_converges_through_the_true_projection():
    kin = UR3Kinematics()
    trial = make_trial(CFG, BASE, 1, 0, CampaignSettings())
    cam, q = trial.camera, np.array(trial.q0)
    point = np.array([*trial.place_xy_m, 0.003])
    y_d = np.array([359.0, 258.0])
    limits = np.array(CFG.robot.operating_speed_limits_rad_s)
    first = None
    for _ in range(300):
        y, z = cm.project(cam, kin.state(q), point)
        first = first if first is not None else float(np.linalg.norm(y - y_d))
        q = q + ibvs_command(cam, kin, q, PointMeasurement(y, z), y_d, 0.8, limits) / 30.0
    assert first > 100 and np.linalg.norm(cm.project(cam, kin.state(q), point)[0] - y_d) < 0.5


def test_summary_table_counts_per_arm():
    results = []
    for trial in range(4):
        for arm in ARMS:
            collided = arm in ("off", "ibvs") and trial % 2 == 0
            results.append({"trial": trial, "arm": arm, "blocking": trial % 2 == 0, "converged": True,
                            "collisions": int(collided), "min_h": -0.01 if arm == "paper" else 0.1,
                            "min_clearance_m": -0.002 if collided else 0.05, "time_to_goal_s": 2.0,
                            "collisions_with_h": int(collided and arm == "ibvs"),
                            "collisions_without_h": int(collided and arm == "off")})
    table = summarize(results, ARMS, CampaignSettings(), 4, 0)
    assert table["arms"]["exact"]["success_rate"] == 1.0
    assert table["arms"]["off"]["collision_rate_blocking"] == 1.0
    assert table["arms"]["off"]["collision_rate_free"] == 0.0
    off, ibvs = table["arms"]["off"], table["arms"]["ibvs"]
    assert off["blocked_trials_collided"] == 2 and off["free_trials_collided"] == 0
    assert off["collisions_without_h"] == 2 and ibvs["collisions_with_h"] == 2
    assert off["trials_collision_only_without_h"] == 2
    assert table["arms"]["paper"]["trials_min_h_below_0"] == 4
    md = markdown_table(table)
    assert md.count("\n| ") == 6 and "320x240" not in md and "480x360" in md
    assert "| off | 50% | 50% | 2 of 2 | 0 of 2 |" in md  # a collision is no success


def test_the_sweep_decides_which_trials_are_blocked():
    # a blocker was placed in trials 0 and 1, but only trial 1's sweep reaches it; trial 2 had
    # none placed yet its sweep reaches a bystander
    results = [{"trial": t, "arm": arm, "blocking": t < 2} for t in range(3) for arm in ARMS]
    results += [{"trial": t, "arm": SWEEP, "blocking": t < 2, "blocked_by": by}
                for t, by in ((0, []), (1, ["blocker"]), (2, ["bystander_0"]))]
    marked = mark_blocked(results)
    assert [r["blocking"] for r in marked if r["arm"] == "exact"] == [False, True, True]
    assert all(r["blocking"] == (r["trial"] > 0) for r in marked)
    assert results[0]["blocking"] is True  # the input is not changed
    # without a sweep, a placed blocker counts as blocking
    assert mark_blocked(results[:4])[0]["blocking"] is True


@pytest.mark.xfail(strict=True, reason=(
    "issue 13, not done: with the camera tilted towards the gripper the trials are new and none "
    "of seed 0's 100 is blocked (the posts stand 4.7-38.7 mm clear of the swept gripper); the "
    "blockers must be re-derived for the new view (docs/campaign.md)"))
def test_a_blocked_trial_is_swept_into_and_its_collision_explained():
    # trial 21 of seed 0 (camera looking straight down): the post stood under the gripper,
    # which the camera did not see
    s = CampaignSettings(servo_timeout_s=1.0)
    trial = make_trial(CFG, BASE, 21, 0, s)
    sweep = run_trial_arm(TrialJob(trial, SWEEP, s, CFG))
    assert sweep["blocked_by"] == ["blocker"] and sweep["collisions"] == 0  # passes through it
    assert sweep["swept_clearance_m"]["blocker"] < 0 < min(
        v for k, v in sweep["swept_clearance_m"].items() if k != "blocker"
    )
    off = run_trial_arm(TrialJob(trial, "off", s, CFG))
    assert off["collisions"] >= 1 and off["contacts"][0]["obstacle"] == "blocker"
    # the finding: no h_i for the post when it was hit (its marker not in the image)
    assert off["contacts"][0]["h"] is None and off["collisions_without_h"] == off["collisions"]
    assert off["contacts"][0]["outcome"] in ("lost", "missing_depth")


def test_one_short_trial_runs_for_every_arm():
    # at the campaign's render scale (0.75): at 0.5 the 4 mm gripper fiducial is 13 px across
    # and y_xi cannot be measured
    s = CampaignSettings(servo_timeout_s=3.0)
    trial = make_trial(preset_config("tuned"), BASE, 1, 0, s)
    for arm in ("exact", "ibvs"):
        r = run_trial_arm(TrialJob(trial, arm, s, CFG))
        assert r["arm"] == arm and r["sim_time_s"] > 4.0
        assert r["min_clearance_m"] > 0 and r["collisions"] == 0


@pytest.mark.slow
def test_hundred_trial_campaign(tmp_path):
    table = run_campaign(100, 0, out_dir=tmp_path, progress=False)
    exact, off = table["arms"]["exact"], table["arms"]["off"]
    assert table["blocking_trials"] > 0
    assert exact["trials_min_h_below_0"] == 0
    # blocked = the unfiltered arm's swept geometry reaches an obstacle: it collides there, only there
    assert off["blocked_trials_collided"] == table["blocking_trials"]
    assert off["free_trials_collided"] == 0
    # inside the paper's assumptions (the obstacle had an h_i when touched) exact never collides
    assert exact["collisions_with_h"] == 0
    assert math.isfinite(exact["median_time_to_goal_s"])
    if exact["collision_rate"] > 0:
        pytest.xfail(
            "finding: obstacles hit by exact had no h_i when touched (not in the image or inside the "
            "camera's blind range); h >= 0 held while the true clearance reached zero (docs/campaign.md)"
        )


def _without_wall_times(path):
    rows = json.loads(path.read_text())
    for r in rows:
        r.pop("wall_time_s")
    return rows


def test_dask_executor_on_a_local_cluster_gives_the_local_pools_results(tmp_path, capsys):
    pytest.importorskip("dask.distributed")
    s = CampaignSettings(servo_timeout_s=1.0)
    kw = dict(trials=1, seed=0, jobs=2, settings=s, arms=("off",))
    pool_table = run_campaign(**kw, out_dir=tmp_path / "pool", executor="process")
    progress = capsys.readouterr().err
    assert "2/2 runs" in progress and "failed" in progress and "eta" in progress
    dask_table = run_campaign(**kw, out_dir=tmp_path / "dask", executor="dask")  # LocalCluster, 127.0.0.1
    assert _without_wall_times(tmp_path / "pool" / "trials.json") == _without_wall_times(
        tmp_path / "dask" / "trials.json")
    pool_table.pop("wall_time_s"), dask_table.pop("wall_time_s")
    as_text = [json.dumps(jsonable(t), sort_keys=True) for t in (pool_table, dask_table)]
    assert as_text[0] == as_text[1]


def test_executor_errors_name_the_choices():
    with pytest.raises(VscbfError, match="known: process, dask"):
        run_campaign(1, 0, executor="ray", progress=False)
    with pytest.raises(VscbfError, match="needs --executor dask"):
        run_campaign(1, 0, scheduler="tcp://127.0.0.1:8786", progress=False)
