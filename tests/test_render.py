import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from sim.render import RgbdRenderer
from sim.scene import CAMERA_NAME, Simulation, build_model, load_scene
from vscbf_service.perception import detect_markers


@pytest.fixture(scope="module")
def setup():
    scene = load_scene("paper")
    model = build_model(scene)
    sim = Simulation(scene, model)
    renderer = RgbdRenderer.for_scene(model, scene)
    yield scene, model, sim, renderer
    renderer.close()


def optical_pose(model, data):
    """Camera optical frame (x right, y down, z ahead) in the base frame."""
    cam = model.camera(CAMERA_NAME).id
    R_mj = data.cam_xmat[cam].reshape(3, 3)
    return R_mj @ np.diag([1.0, -1.0, -1.0]), data.cam_xpos[cam].copy()


def segmentation(model, data):
    """Geom id seen at each pixel of the camera (-1: none)."""
    seg = mujoco.Renderer(model, 480, 640)
    try:
        seg.enable_segmentation_rendering()
        seg.update_scene(data, camera=CAMERA_NAME)
        ids = seg.render()
    finally:
        seg.close()
    return np.where(ids[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, ids[..., 0], -1)


def test_frame_shapes_and_intrinsics(setup):
    _scene, _model, sim, renderer = setup
    frame = renderer.render(sim.data)
    assert frame.color.shape == (480, 640, 3) and frame.color.dtype == np.uint8
    assert frame.depth_m.shape == (480, 640) and frame.depth_m.dtype == np.float32
    k = frame.color_intrinsics
    assert k == frame.depth_intrinsics
    assert k.fx == pytest.approx(615.0, abs=1e-6) and k.fy == pytest.approx(615.0, abs=1e-6)
    assert (k.ppx, k.ppy) == (319.5, 239.5)
    assert frame.depth_scale_m == 1.0
    assert renderer.render(sim.data).frame_number == frame.frame_number + 1


def test_depth_matches_the_distance_to_the_table(setup):
    scene, model, sim, renderer = setup
    frame = renderer.render(sim.data)
    R, t = optical_pose(model, sim.data)
    k = frame.depth_intrinsics
    seen = segmentation(model, sim.data)
    table = model.geom("table").id
    checked = 0
    for u, v in [(40, 440), (100, 300), (320, 240), (200, 60), (600, 20), (500, 300), (150, 400), (450, 80)]:
        ray = R @ np.array([(u - k.ppx) / k.fx, (v - k.ppy) / k.fy, 1.0])
        z = (scene.table.top_z_m - t[2]) / ray[2]  # optical z-depth of the table at (u, v)
        if seen[v, u] != table:
            continue  # an object, obstacle or plate in front of the table
        assert frame.depth_m[v, u] == pytest.approx(z, abs=3e-3)
        checked += 1
    assert checked >= 4


def test_projection_finds_the_marker_centre(setup):
    scene, model, sim, renderer = setup
    frame = renderer.render(sim.data)
    R, t = optical_pose(model, sim.data)
    body = model.body("object").id
    centre = sim.data.xpos[body] + sim.data.xmat[body].reshape(3, 3) @ [
        0,
        0,
        scene.object.size_m[2] / 2 + 0.001,
    ]
    uv = frame.color_intrinsics.project((R.T @ (centre - t))[None])[0]
    (det,) = [d for d in detect_markers(frame) if d.marker_id == scene.object.marker.marker_id]
    assert np.linalg.norm(det.centre - uv) < 0.5


def test_out_of_range_depth_is_nan(setup):
    _scene, model, sim, renderer = setup
    near = RgbdRenderer(model, CAMERA_NAME, 320, 240, depth_range_m=(0.07, 0.2))
    wide = RgbdRenderer(model, CAMERA_NAME, 320, 240, depth_range_m=(0.001, 100.0))
    try:
        frame = near.render(sim.data)
        z = np.asarray(wide.render(sim.data).depth_m)
        # the table is ~0.3 m away and beyond the range; the gripper, in view, partly inside it
        outside = ~((z >= 0.07) & (z <= 0.2))
        assert outside.mean() > 0.5
        assert np.isnan(frame.depth_m[outside]).all()
        assert np.allclose(frame.depth_m[~outside], z[~outside], atol=1e-6)
        assert frame.color.shape == (240, 320, 3)
    finally:
        near.close()
        wide.close()
    # the far plane: reversed-Z buffer value 0 means nothing was hit
    assert np.isnan(renderer._metric_depth(np.zeros((2, 2), np.float32))).all()
    assert mujoco.mjtDepthMap.mjDEPTH_ZEROFAR is not None
