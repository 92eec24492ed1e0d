import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from sim.closed_loop import ClosedLoop, ExperimentSettings
from sim.experiment import preset_config, run_paper_task, with_mode
from sim.scene import load_scene
from vscbf_service.cli import main as vscbf_main
from vscbf_service.control.core import PointMeasurement
from vscbf_service.errors import VscbfError
from vscbf_service.perception import ObstacleObservation, RegionSource
from vscbf_service.perception.measurements import obstacle_measurements
from vscbf_service.record.run_record import CycleRecord, RunRecorder, load_run_record
from vscbf_service.report.plots import plot_run, series_from_record

_NOT_PLACED = pytest.mark.xfail(strict=True, reason=(
    "issue 13, not done: with the camera tilted towards the gripper the carried object fills the "
    "image over y_d2 and the place marker is not seen after the lift; README 'Not achieved in "
    "the new geometry'"))


def test_gain_presets():
    tuned, paper = preset_config("tuned"), preset_config("paper")
    assert np.diag(paper.controller.B) == pytest.approx([5e-7, 5e-7])
    assert paper.estimator.gamma == 18000.0 and paper.estimator.scaling == "none"
    assert paper.estimator.K[0][0] == 0.004
    # λ is the paper's; d_s re-derived for the tilted camera (issue 13: the fingertips are up to 0.149 m deep)
    assert (paper.filter.lambda_m_per_px2, paper.filter.d_s_m) == (1e-5, 0.15)
    assert tuned.controller.B != paper.controller.B
    with pytest.raises(VscbfError, match="known: paper, tuned"):
        preset_config("fast")
    with pytest.raises(VscbfError, match="exact, paper, off"):
        with_mode(tuned, "none")


class _Result:
    def __init__(self, observations):
        self._obs = observations

    def visible_obstacles(self):
        return self._obs


def _obs(marker_id, centre, r):
    return ObstacleObservation(marker_id, np.array(centre, float), r, 0.2, np.array(centre, float),
                               RegionSource.DEPTH, False, 100)


def test_discs_outside_the_image_are_enlarged_not_dropped():
    result = _Result([_obs(2, (100.0, 50.0), 30.0), _obs(3, (-20.0, 500.0), 40.0)])
    out = obstacle_measurements(result, {2: "a", 3: "b"}, (640, 480))
    assert out["a"].center_px == pytest.approx([100, 50]) and out["a"].radius_px == 30.0
    b = out["b"]
    assert b.center_px == pytest.approx([0, 479])
    # the new disc contains the old one: radius grows by the shift of the centre
    assert b.radius_px == pytest.approx(40.0 + np.hypot(20.0, 21.0))


def test_run_record_round_trip(tmp_path):
    with RunRecorder(tmp_path / "record.jsonl") as rec:
        for k in range(3):
            rec.write(CycleRecord(
                t_s=k / 30, phase="servo", q_rad=[0.0] * 6, y_px=None if k == 1 else [1.0, 2.0],
                y_d_px=[3.0, 4.0], dy_px=None if k == 1 else [-2.0, -2.0], h_m={"a": 0.1 * k} if k else {},
                u_nom_rad_s=[0.1] * 6, u_rad_s=[0.05] * 6, theta_rel_err=float("nan"),
                clearance_m=0.2, clearance_per_obstacle_m={"a": 0.2}, ok=k != 2, reason="x" if k == 2 else "",
                solver_status="solved", slack=0.0, target_outcome="ok",
            ))
    run = load_run_record(tmp_path)
    assert run.names == ("a",)
    assert np.isnan(run.h[0, 0]) and run.h[2, 0] == pytest.approx(0.2)
    assert np.isnan(run.y_px[1]).all() and run.dy_norm_px[0] == pytest.approx(np.hypot(2, 2))
    assert list(run.ok) == [True, True, False] and run.reason[2] == "x"


def test_closed_loop_records_every_cycle_and_fails_closed(tmp_path):
    cfg = preset_config("tuned")
    spec = load_scene("paper")
    broken = {"on": False}

    def noise(target, obstacles):
        if broken["on"] and target is not None:
            return PointMeasurement(np.array([np.nan, 1.0]), target.depth_m), obstacles
        return target, obstacles

    loop = ClosedLoop(cfg, spec, record_path=tmp_path / "record.jsonl", noise=noise)
    try:
        loop.calibrate_end_effector()  # y_ξ and the gripper's silhouette first, the arm held
        calibration = loop.stats.cycles
        for _ in range(3):
            out = loop.cycle("excite", u_reference=np.full(6, 0.05))
            assert out.step is not None and out.step.ok
        broken["on"] = True
        loop.cycle("servo", y_d_px=np.array([461.0, 460.0]))
        assert np.abs(loop.sim.commanded_qd).max() < 1e-12  # zero commanded and reached
        assert loop.stats.failed_cycles == 1 and "MeasurementError" in loop.stats.reasons
    finally:
        loop.close()
    run = load_run_record(tmp_path)
    assert len(run.t_s) == calibration + 4 and run.phase[:calibration] == ["calibrate"] * calibration
    assert run.phase[calibration:calibration + 3] == ["excite"] * 3
    assert run.u[calibration + 3] == pytest.approx(np.zeros(6)) and not run.ok[calibration + 3]
    assert np.all(np.isfinite(run.clearance_m)) and run.clearance_m.min() > 0
    assert np.isfinite(run.theta_rel_err[calibration:calibration + 3]).all()
    files = plot_run(series_from_record(run), tmp_path / "plots")
    assert {f.name for f in files} >= {"h.png", "pixel_error.png", "theta_error.png", "joint_speeds.png",
                                       "image_trajectory.png", "clearance.png"}


@pytest.mark.slow
@_NOT_PLACED
def test_paper_task_on_the_default_scene(tmp_path):
    result = run_paper_task(preset_config("tuned"), out_dir=tmp_path, settings=ExperimentSettings())
    s = result.summary
    assert s["converged"] and s["placed"], s["failure"]
    assert s["min_h"] >= 0 and s["min_clearance_m"] > 0
    assert s["final_pixel_error_px"] < 1.0 and s["collisions"] == 0


@pytest.mark.slow
@_NOT_PLACED
def test_experiment_paper_command_writes_summary_record_and_plots(tmp_path):
    assert vscbf_main(["experiment", "paper", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in ("min_h", "min_clearance_m", "final_pixel_error_px", "converged", "placed", "collisions",
                "sim_time_s", "wall_time_s", "mode"):
        assert key in summary
    assert (tmp_path / "record.jsonl").is_file() and (tmp_path / "h.png").is_file()


def test_bench_reports_the_realtime_factor_and_per_frame_costs():
    from sim.bench import bench_closed_loop

    result = bench_closed_loop(sim_seconds=0.4)
    for key in ("realtime_factor", "render_median_ms", "perception_median_ms", "control_median_ms",
                "physics_median_ms", "render_cpu_ms", "cycle_median_ms", "perception_mean_ms"):
        assert result[key] > 0, key
    assert result["frames"] == 12 and result["physics_hz"] == 500.0
    assert result["sim_time_s"] == pytest.approx(12 / 30.0, abs=1e-9)  # 500 Hz steps, 30 Hz frames
    assert (result["width_px"], result["height_px"]) == (640.0, 480.0)
    beyond = sum(result[f"{k}_median_ms"] for k in ("perception", "control", "physics"))
    assert result["beyond_render_fraction"] == pytest.approx(beyond / (beyond + result["render_median_ms"]))
    assert 0 < result["beyond_render_fraction_mean"] < 1
    assert result["frames_with_target"] == 12  # the object's marker is in view from the start
    assert result["failed_cycles"] == 0


def test_bench_starts_where_it_is_told():
    from sim.bench import bench_closed_loop

    result = bench_closed_loop(sim_seconds=0.1, start="obstacles")
    assert result["frames"] == 3 and result["obstacles_visible_mean"] >= 2
    with pytest.raises(VscbfError):
        bench_closed_loop(sim_seconds=0.1, start="nowhere")
