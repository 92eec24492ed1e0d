import os

os.environ.setdefault("MUJOCO_GL", "egl")

import tomllib

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from sim.clearance import ClearanceMonitor
from sim.scene import (
    ARM_JOINTS,
    Simulation,
    build_mjcf,
    build_model,
    load_scene,
    scene_from_mapping,
    scenes_dir,
)
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.errors import ConfigError


@pytest.fixture(scope="module")
def scene():
    return load_scene("paper")


@pytest.fixture(scope="module")
def model(scene):
    return build_model(scene)


@pytest.fixture(scope="module")
def kin():
    return UR3Kinematics()


def ik_down(kin, p, q_seed=None, R=None):
    """Flange at p [m] pointing down (yawed with the base, or orientation R), by damped least squares."""
    home = np.array([0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
    R0, p0 = kin.flange_pose(home)
    yaw = np.arctan2(p[1], p[0]) - np.arctan2(p0[1], p0[0])
    q = home.copy() if q_seed is None else np.array(q_seed, float)
    if q_seed is None:
        q[0] += yaw
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R0 if R is None else R
    target = pin.SE3(R, np.asarray(p, float))
    for _ in range(300):
        st = kin.state(q)
        err = pin.log6(pin.SE3(st.R, st.xi).inverse() * target).vector
        if np.linalg.norm(err) < 1e-10:
            break
        J = st.J_local
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), err)
        q += dq * min(1.0, 0.2 / np.linalg.norm(dq))
    assert np.linalg.norm(err) < 1e-8
    return q


def paper_data():
    with open(scenes_dir() / "paper.toml", "rb") as fh:
        return tomllib.load(fh)


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d["object"].pop("marker_id"), "object.marker_id"),
        (lambda d: d["camera"].update(fy_px="615"), "camera.fy_px"),
        (lambda d: d["camera"].update(colour=True), "camera.colour"),
        (lambda d: d["obstacles"][1].update(shape="cone"), "obstacles[1].shape"),
        (lambda d: d["obstacles"][0].update(size_m=[0.1]), "obstacles[0].size_m"),
        (lambda d: d["obstacles"][2].update(marker_id=1), "obstacles[2].marker_id"),
        (lambda d: d["robot"]["start_q_rad"].__setitem__(2, 4.0), "robot.start_q_rad[2]"),
        (lambda d: d["camera"].update(depth_range_m=[2.0, 1.0]), "camera.depth_range_m"),
        (lambda d: d["object"].update(marker_size_m=0.2), "object.marker_size_m"),
        (lambda d: d.pop("place"), "place"),
        # an obstacle's id
        (lambda d: d.update(gripper={"fiducial_marker_id": 3}), "gripper.fiducial_marker_id"),
        (lambda d: d.update(gripper={"fiducial_size_m": -0.004}), "gripper.fiducial_size_m"),
    ],
)
def test_scene_errors_name_the_key(edit, key):
    data = paper_data()
    edit(data)
    with pytest.raises(ConfigError) as info:
        scene_from_mapping(data, file="x.toml")
    assert info.value.key == key
    assert str(info.value).startswith(f"x.toml: {key}: ")


def test_unknown_scene_lists_the_bundled_ones():
    with pytest.raises(ConfigError, match="paper"):
        load_scene("no_such_scene")


def test_paper_scene_compiles(scene, model):
    assert len(scene.obstacles) == 3 and scene.obstacle_ids == (2, 3, 4)
    assert "<mujoco" in build_mjcf(scene)
    for name in ("tool0", "gripper", "camera", "object", "place", *(o.name for o in scene.obstacles)):
        assert model.body(name).id >= 0
    assert model.nu == 8 and model.ncam == 1
    for joint, lo in zip(
        ARM_JOINTS, (-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi), strict=True
    ):
        assert model.jnt_range[model.joint(joint).id][0] == pytest.approx(lo)


def test_flange_pose_equals_pinocchio(scene, model, kin):
    sim = Simulation(scene, model)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 6)
        sim.reset(q)
        R, p = sim.flange_pose()
        R_pin, p_pin = kin.flange_pose(q)
        assert np.allclose(R, R_pin, atol=1e-9) and np.allclose(p, p_pin, atol=1e-9)


def test_speedj_follows_with_the_acceleration_limit(scene, model):
    sim = Simulation(scene, model)
    target = np.array([0.3, -0.2, 0.2, 0.0, 0.0, 0.6])
    a = 1.4
    q0 = sim.q
    sim.speedj(target, a)
    integral = np.zeros(6)
    for _ in range(100):  # 0.2 s
        sim.step()
        integral += sim.commanded_qd * sim.dt
    # the leading axis (wrist 3) ramps at a; the others in proportion
    assert sim.commanded_qd == pytest.approx(target * (a * 0.2 / 0.6), abs=1e-9)
    # the servo lags the ramp by about kv/kp = 20 ms
    assert sim.qd == pytest.approx(sim.commanded_qd, abs=0.035)
    for _ in range(400):  # to 1.0 s: the ramp ended at 0.43 s
        sim.step()
        integral += sim.commanded_qd * sim.dt
    assert sim.commanded_qd == pytest.approx(target, abs=1e-12)
    assert sim.qd == pytest.approx(target, abs=0.005)
    # position: the integrated command, less the servo's steady lag (<= 0.02 s x v)
    assert sim.q - q0 == pytest.approx(integral, abs=0.02 * 0.6 + 2e-3)
    assert integral[5] == pytest.approx(0.6 * (1.0 - 0.6 / a / 2), abs=2e-3)
    sim.stopj(a)
    sim.step(0.6)
    assert np.abs(sim.qd).max() < 0.01


def test_gripper_carries_the_object(scene, model, kin):
    sim = Simulation(scene, model)
    ox, oy = scene.object.xy_m
    height = scene.object.size_m[2]
    # finger pads span tool0 z in [0.04, 0.10]: grip the object's top 3 cm
    # fingers close along tool0's x: align it with the object's x axis, z down
    R = np.diag([1.0, -1.0, -1.0])
    q_grasp = ik_down(kin, [ox, oy, height + 0.10 - 0.03], R=R)
    q_lift = ik_down(kin, [ox, oy, height + 0.10 + 0.07], q_grasp, R=R)
    sim.reset(q_grasp)
    sim.step(0.3)
    z0 = sim.body_pose("object")[1][2]
    sim.set_gripper(0.0)
    sim.step(0.6)
    assert 0.035 < sim.gripper_opening_m < scene.object.size_m[0]  # stopped by the object
    T = 1.5
    sim.speedj((q_lift - q_grasp) / T, 5.0)
    sim.step(T)
    sim.stopj(5.0)
    sim.step(0.3)
    _, p_obj = sim.body_pose("object")
    _, p_tool = sim.flange_pose()
    assert p_obj[2] - z0 > 0.06
    assert np.linalg.norm(p_obj[:2] - p_tool[:2]) < 0.01


def test_clearance_is_mj_geom_distance(scene, model, kin):
    sim = Simulation(scene, model)
    obstacle = scene.obstacles[0]
    x, y = obstacle.xy_m
    # tool0 8 cm above the obstacle's top face, pointing down: the finger pads end 2 cm above it
    sim.reset(ik_down(kin, [x, y, obstacle.height_m + 0.12]))
    # fingers closed, so that they stand over the obstacle's top face whatever its width
    sim.set_gripper(0.0)
    for _ in range(100):
        sim.step(0.002)
    clearance = ClearanceMonitor(model, scene)(sim.data)
    assert clearance.per_obstacle_m[0] == pytest.approx(0.02, abs=2e-3)
    assert clearance.min_m == pytest.approx(min(clearance.per_obstacle_m))
    assert clearance.robot_geom.startswith("finger") and clearance.obstacle_geom == f"{obstacle.name}_geom"
    # a point pair that lies on the two geoms
    assert np.linalg.norm(clearance.fromto_m[1] - clearance.fromto_m[0]) == pytest.approx(
        clearance.min_m, abs=1e-6
    )
    assert mujoco.mj_geomDistance is not None


def test_the_gripper_fiducial_is_on_by_default_and_can_be_left_off():
    data = paper_data()
    assert scene_from_mapping(data).gripper.fiducial is not None
    assert 'name="fiducial_marker"' in build_mjcf(scene_from_mapping(data))
    data["gripper"] = {"fiducial_marker_id": -1}
    bare = scene_from_mapping(data)
    assert bare.gripper.fiducial is None and 'name="fiducial_marker"' not in build_mjcf(bare)
