"""The robot's geometry: sound covers of the UR3's links, and the MuJoCo scene built from it."""

from __future__ import annotations

import struct
from pathlib import Path

import mujoco
import numpy as np
import pytest

from sim.scene import build_model, load_scene
from vscbf_service.control.camera_model import rpy_matrix
from vscbf_service.control.distances import RobotDistances
from vscbf_service.control.kinematics import UR3Kinematics, ur3_urdf_path
from vscbf_service.control.robot_geometry import (
    ARM_SHAPES,
    CAMERA_HOUSING_CENTRE_M,
    CAMERA_HOUSING_HALF_EXTENTS_M,
    GRIPPER_MAX_OPENING_M,
    RobotShape,
    camera_housing,
    camera_mount_margin_m,
    finger_pad,
    robot_shapes,
)

_MESHES = {"forearm": "forearm", "wrist_1": "wrist1", "wrist_2": "wrist2", "wrist_3": "wrist3"}


def _stl_vertices(path: Path) -> np.ndarray:
    data = path.read_bytes()
    if data[:5] == b"solid" and b"facet" in data[:300]:
        rows = [ln.split()[1:4] for ln in data.decode().splitlines() if ln.strip().startswith("vertex")]
        return np.array(rows, dtype=float)
    (n,) = struct.unpack("<I", data[80:84])
    tri = np.frombuffer(
        data[84 : 84 + 50 * n], dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    )
    return tri["v"].reshape(-1, 3).astype(float)


def _in_shape(shape: RobotShape, points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Points given in the shape's frame: inside the shape? (a membership check, not a distance)."""
    local = (points - np.asarray(shape.xyz)) @ shape.rotation  # R^T (p - c)
    s = shape.size
    if shape.kind == "box":
        return (np.abs(local) <= np.asarray(s) + tol).all(axis=1)
    if shape.kind == "capsule":
        z = np.clip(local[:, 2], -s[1], s[1])
        return np.linalg.norm(local - np.c_[np.zeros((len(z), 2)), z], axis=1) <= s[0] + tol
    if shape.kind == "cylinder":
        return (np.hypot(local[:, 0], local[:, 1]) <= s[0] + tol) & (np.abs(local[:, 2]) <= s[1] + tol)
    raise AssertionError(shape.kind)


def _box_corners(shape: RobotShape) -> np.ndarray:
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    return (signs * np.asarray(shape.size)) @ shape.rotation.T + np.asarray(shape.xyz)


@pytest.mark.parametrize("name", sorted(_MESHES))
def test_link_capsule_contains_every_collision_mesh_vertex(name):
    shape = next(s for s in ARM_SHAPES if s.name == name)
    mesh_dir = ur3_urdf_path().parent.parent / "meshes" / "ur3" / "collision"
    vertices = _stl_vertices(mesh_dir / f"{_MESHES[name]}.stl")
    assert len(vertices) > 1000
    inside = _in_shape(shape, vertices)
    assert inside.all(), f"{(~inside).sum()} vertices of {name} outside its capsule"


def test_swept_finger_contains_the_pad_at_every_closure():
    for side in ("left", "right"):
        swept = finger_pad(side)
        for s in np.linspace(0.0, GRIPPER_MAX_OPENING_M / 2, 7):
            assert _in_shape(swept, _box_corners(finger_pad(side, float(s)))).all()
    left_open = finger_pad("left", 0.0)
    assert left_open.xyz[0] > 0 > finger_pad("right", 0.0).xyz[0]
    with pytest.raises(Exception, match="closure"):
        finger_pad("left", 0.1)


def test_grown_camera_housing_contains_the_housing_at_every_mount_in_the_bounds():
    nominal_xyz, nominal_rpy = (0.0, -0.07, 0.02), (0.0, 0.0, 0.0)
    bounds_xyz = ((-0.02, 0.02), (-0.09, -0.05), (0.0, 0.04))
    bounds_rpy = ((-0.0873, 0.0873),) * 3
    margin = camera_mount_margin_m(nominal_xyz, nominal_rpy, bounds_xyz, bounds_rpy)
    grown = camera_housing(nominal_xyz, nominal_rpy, margin)
    rng = np.random.default_rng(0)
    corners = [(rng.integers(0, 2, 3), rng.integers(0, 2, 3)) for _ in range(64)]
    for ix, ia in corners:
        xyz = [b[i] for b, i in zip(bounds_xyz, ix, strict=True)]
        rpy = [b[i] for b, i in zip(bounds_rpy, ia, strict=True)]
        assert _in_shape(grown, _box_corners(camera_housing(xyz, rpy))).all()
    # the margin is needed: without it an extreme mount leaves the nominal housing
    extreme = camera_housing((0.02, -0.05, 0.04), (0.0873, 0.0873, 0.0873))
    assert not _in_shape(camera_housing(nominal_xyz, nominal_rpy), _box_corners(extreme)).all()


def _geom_pose(
    model: mujoco.MjModel, data: mujoco.MjData, name: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    assert gid >= 0, f"the scene has no geom {name!r}"
    return data.geom_xpos[gid].copy(), data.geom_xmat[gid].reshape(3, 3).copy(), model.geom_size[gid].copy()


_SIZE_LEN = {"box": 3, "capsule": 2, "cylinder": 2, "sphere": 1}
_GEOM_TYPE = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
}


def test_mujoco_scene_geoms_are_the_controllers_shapes():
    scene = load_scene("paper")
    model = build_model(scene)
    data = mujoco.MjData(model)
    kin = UR3Kinematics()
    rng = np.random.default_rng(1)
    arm_q = [
        model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)]
        for j in (
            "shoulder_pan_joint",
            "shoulder_lift_joint",
            "elbow_joint",
            "wrist_1_joint",
            "wrist_2_joint",
            "wrist_3_joint",
        )
    ]
    fingers = {
        side: model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"finger_{side}_joint")]
        for side in ("left", "right")
    }
    geom_names = {"finger_left": "finger_left_pad", "finger_right": "finger_right_pad"}
    for _ in range(5):
        q = rng.uniform(-2.5, 2.5, 6)
        closure = float(rng.uniform(0.0, GRIPPER_MAX_OPENING_M / 2))
        data.qpos[:] = model.qpos0
        data.qpos[arm_q] = q
        for adr in fingers.values():
            data.qpos[adr] = closure
        mujoco.mj_forward(model, data)
        shapes = robot_shapes(scene.camera.mount_xyz_m, scene.camera.mount_rpy_rad, finger_closure_m=closure)
        poses = RobotDistances(shapes, kin).shape_poses(q)
        for shape, pose in zip(shapes, poses, strict=True):
            pos, R, size = _geom_pose(model, data, geom_names.get(shape.name, shape.name))
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, geom_names.get(shape.name, shape.name))
            assert model.geom_type[gid] == _GEOM_TYPE[shape.kind], shape.name
            np.testing.assert_allclose(
                size[: _SIZE_LEN[shape.kind]], shape.size, atol=1e-12, err_msg=shape.name
            )
            np.testing.assert_allclose(pos, pose.translation, atol=1e-7, err_msg=shape.name)
            if shape.kind == "box":
                np.testing.assert_allclose(R, pose.rotation, atol=1e-7, err_msg=shape.name)
            else:  # axially symmetric: the axes (local z) agree
                np.testing.assert_allclose(R[:, 2], pose.rotation[:, 2], atol=1e-7, err_msg=shape.name)
            collides = model.geom_contype[gid] != 0 or model.geom_conaffinity[gid] != 0
            assert collides == shape.sim_collides, shape.name
            if not shape.sim_collides:  # drawn only: not in the camera's image
                assert model.geom_group[gid] >= 3, shape.name


def test_housing_in_the_scene_follows_the_camera_mount():
    scene = load_scene("paper")
    shape = camera_housing(scene.camera.mount_xyz_m, scene.camera.mount_rpy_rad)
    R = rpy_matrix(np.asarray(scene.camera.mount_rpy_rad))
    expected = R @ np.asarray(CAMERA_HOUSING_CENTRE_M) + np.asarray(scene.camera.mount_xyz_m)
    np.testing.assert_allclose(shape.xyz, expected)
    assert shape.size == CAMERA_HOUSING_HALF_EXTENTS_M
