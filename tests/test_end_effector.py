"""y_ξ measured from the gripper's fiducial (MATH.md §10), the calibrate command, the slip fault."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from sim.camera_source import MujocoSource
from sim.closed_loop import ClosedLoop
from sim.experiment import preset_config
from sim.scene import load_scene
from sim.scene.ur3 import TCP_IN_FLANGE_M
from sim.truth import true_camera
from vscbf_service.cli import main as vscbf_main
from vscbf_service.perception.end_effector import EndEffectorPixel, SelfMask, measure_end_effector
from vscbf_service.perception.results import MarkerDetection


def _det(u, v, marker_id=9, visible=True):
    c = np.array([u, v], dtype=float)
    corners = c + np.array([[-10, -10], [10, -10], [10, 10], [-10, 10]], dtype=float)
    return MarkerDetection(marker_id, corners, c, visible)


def test_median_of_the_first_sightings_then_every_sighting_checked():
    ee = EndEffectorPixel(9, 3, 2.0)
    assert ee.observe([_det(300, 400)]).status == "measuring"
    assert ee.observe([_det(0, 0, marker_id=4)]).status == "unseen"  # another marker
    assert ee.observe([_det(250, 400, visible=False)]).status == "unseen"  # cut by the border
    assert ee.observe([_det(301, 401)]).status == "measuring"
    r = ee.observe([_det(300.5, 399)])
    assert r.status == "measured" and r.y_px == pytest.approx([300.5, 400.0])
    assert r.spread_px == pytest.approx(np.hypot(0.5, 1.0))
    assert ee.observe([_det(301.5, 400.5)]).status == "ok"
    slipped = ee.observe([_det(300.5, 403.0)])
    assert slipped.status == "slipped" and slipped.fault and slipped.offset_px == pytest.approx(3.0)
    assert "moved on its mount" in slipped.cause(2.0)


def test_sightings_that_spread_beyond_the_tolerance_are_a_fault_not_a_value():
    ee = EndEffectorPixel(9, 3, 2.0)
    for u in (300, 303):
        ee.observe([_det(u, 400)])
    r = ee.observe([_det(306, 400)])
    assert r.status == "spread" and r.fault and not ee.measured and r.y_px is None
    assert "not constant" in r.cause(2.0)


def test_given_y_xi_without_a_fiducial():
    ee = EndEffectorPixel(-1, 10, 3.0, (320.0, 355.0))
    assert ee.measured and ee.observe([_det(10, 10)]).status == "given"
    with pytest.raises(ValueError, match="must be given"):
        EndEffectorPixel(-1, 10, 3.0)


def test_measured_from_the_rendered_gripper_is_the_tool_centre_points_image():
    spec = load_scene("paper")
    start = tuple(spec.robot.start_q_rad)
    with MujocoSource(spec, joints=lambda: start) as source:
        reading, read = measure_end_effector(source.frames(), 9, 5, 1.0)
    assert reading.status == "measured" and read == 5
    # the truth: the true camera's projection of the tool centre point (flange frame)
    cam = true_camera(spec)
    R_c, t_c = cam.extrinsic
    p = R_c @ np.array(TCP_IN_FLANGE_M) + t_c
    truth = (cam.K @ p)[:2] / p[2]
    assert np.linalg.norm(reading.y_px - truth) < 0.5
    # inside the image with at least 40 px margin (the mounting's must-hold)
    w, h = spec.camera.width_px, spec.camera.height_px
    assert min(truth[0], truth[1], w - truth[0], h - truth[1]) >= 40


def test_the_fingertips_are_in_view():
    spec = load_scene("paper")
    cam = true_camera(spec)
    R_c, t_c = cam.extrinsic
    for x in (-0.045, 0.045):  # the fingers' inner faces at their tips (open gripper), flange frame
        p = R_c @ np.array([x, 0.0, 0.10]) + t_c
        u, v = (cam.K @ p)[:2] / p[2]
        assert 0 <= u < spec.camera.width_px and 0 <= v < spec.camera.height_px
        assert p[2] > spec.camera.depth_range_m[0]  # and measurable (beyond the blind range)


def test_calibrate_command_prints_the_configuration_line(capsys):
    assert vscbf_main(["calibrate", "end-effector", "--frames", "3"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("[camera]\nend_effector_px = [")
    u, v = (float(x) for x in out.split("[")[2].split("]")[0].split(","))
    assert abs(u - 310.6) < 1.0 and abs(v - 411.9) < 1.0


def test_calibrate_command_refuses_a_config_without_fiducial(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    base = os.path.join(os.path.dirname(__file__), "..", "config", "sim.toml")
    cfg.write_text(f'extends = "{base}"\n[camera]\nend_effector_fiducial_id = -1\n')
    assert vscbf_main(["calibrate", "end-effector", "--config", str(cfg)]) == 2
    assert "no fiducial" in capsys.readouterr().err


def test_closed_loop_measures_y_xi_and_stops_when_the_camera_slips():
    cfg = preset_config("tuned")
    spec = load_scene("paper")
    loop = ClosedLoop(cfg, spec)
    try:
        reading = loop.calibrate_end_effector()
        assert reading.status == "measured" and reading.spread_px < 0.5
        assert loop.core.y_xi == pytest.approx(reading.y_px)
        assert loop.core.filter.y_xi == pytest.approx(reading.y_px)
        assert loop.perception.self_mask is not None and loop.perception.self_mask.pixels > 1000
        out = loop.cycle("excite", u_reference=np.full(6, 0.05))
        assert out.step is not None and out.step.ok and np.any(out.step.u) and not loop.stats.reasons
        # the camera slips 8 mm on its mount: the fiducial moves in the image
        body = mujoco.mj_name2id(loop.model, mujoco.mjtObj.mjOBJ_BODY, "camera")
        loop.model.body_pos[body] += np.array([0.008, 0.0, 0.0])
        mujoco.mj_forward(loop.model, loop.sim.data)
        loop.cycle("excite", u_reference=np.full(6, 0.05))
        assert loop.slipped_cycles == 1
        assert loop.end_effector_reading is not None and loop.end_effector_reading.status == "slipped"
        assert loop.stats.reasons.get("end_effector_slipped") == 1
    finally:
        loop.close()


def test_self_mask_hides_the_gripper_pixels_depth_only():
    from vscbf_service.frame import Frame

    spec = load_scene("paper")
    start = tuple(spec.robot.start_q_rad)
    with MujocoSource(spec, joints=lambda: start) as source:
        frame = source.read()
    mask = SelfMask.from_frames([frame], 0.15)
    near = np.asarray(frame.depth_m) < 0.15
    assert mask.mask[near].all() and mask.pixels < near.size // 2
    masked = mask.apply(frame)
    assert isinstance(masked, Frame)
    assert np.isnan(np.asarray(masked.depth_m)[mask.mask]).all()
    assert np.array_equal(np.asarray(masked.depth_m)[~mask.mask], np.asarray(frame.depth_m)[~mask.mask])
    assert np.array_equal(np.asarray(masked.color), np.asarray(frame.color))
