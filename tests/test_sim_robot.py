import math

import numpy as np
import pytest

from drivers.robot import CommandRefusedError, RobotInterface, SafetyMode
from sim.scene import Simulation, build_model, load_scene
from sim.sim_robot import SimRobot, rotation_vector


@pytest.fixture(scope="module")
def model():
    scene = load_scene("paper")
    return scene, build_model(scene)


@pytest.fixture
def robot(model):
    scene, m = model
    r = SimRobot(Simulation(scene, m))
    r.connect()
    yield r
    r.close()


def test_is_a_robot_interface_with_the_scene_state(robot, model):
    scene, _ = model
    assert isinstance(robot, RobotInterface)
    state = robot.state()
    assert state.q_rad == pytest.approx(scene.robot.start_q_rad, abs=1e-9)
    assert state.is_running_normally()
    assert robot.state_age_s() < 0.05
    _, p = robot.sim.flange_pose()
    assert state.tcp_pose[:3] == pytest.approx(tuple(p))


def test_not_connected_has_no_state_and_refuses(model):
    scene, m = model
    r = SimRobot(Simulation(scene, m))
    assert r.latest_state() is None
    with pytest.raises(CommandRefusedError) as error:
        r.speedj([0.0] * 6, 1.0, 0.1)
    assert error.value.reason == "no_state"


def test_lockstep_speedj_moves_only_when_advanced(robot):
    q0 = np.array(robot.state().q_rad)
    robot.speedj([0, 0, 0, 0, 0, 0.4], 8.0, 0.5)
    assert np.array(robot.state().q_rad) == pytest.approx(q0)  # nothing moves between calls
    robot.advance(0.3)
    q = np.array(robot.state().q_rad)
    assert q[5] - q0[5] == pytest.approx(0.4 * (0.3 - 0.4 / 8.0 / 2), abs=0.02)
    assert np.abs(q[:5] - q0[:5]).max() < 2e-3
    assert robot.state().command_seq == 1


def test_speedj_expires_and_decelerates(robot):
    robot.speedj([0.3, 0, 0, 0, 0, 0], 8.0, 0.1)
    robot.advance(0.8)
    assert np.abs(np.array(robot.state().qd_rad_s)).max() < 0.01


def test_refusals_leave_the_arm_at_rest(robot):
    q0 = np.array(robot.state().q_rad)
    with pytest.raises(CommandRefusedError) as error:
        robot.speedj([4.0, 0, 0, 0, 0, 0], 8.0, 0.1)
    assert error.value.reason == "over_limit"
    with pytest.raises(CommandRefusedError) as error:
        robot.speedj([math.nan, 0, 0, 0, 0, 0], 8.0, 0.1)
    assert error.value.reason == "non_finite"
    robot.advance(0.2)
    assert np.array(robot.state().q_rad) == pytest.approx(q0, abs=1e-4)


def test_protective_stop_refuses_until_unlocked(robot):
    robot.speedj([0.3, 0, 0, 0, 0, 0], 8.0, 0.5)
    robot.advance(0.1)
    robot.protective_stop()
    assert robot.state().safety_mode == SafetyMode.PROTECTIVE_STOP
    with pytest.raises(CommandRefusedError) as error:
        robot.speedj([0.1, 0, 0, 0, 0, 0], 8.0, 0.1)
    assert error.value.reason == "not_running"
    robot.stopj(8.0)  # stops are never refused
    robot.advance(0.5)
    assert np.abs(np.array(robot.state().qd_rad_s)).max() < 0.01
    robot.unlock_protective_stop()
    robot.speedj([0.1, 0, 0, 0, 0, 0], 8.0, 0.1)


def test_gripper_closes(robot):
    opening = robot.sim.gripper_opening_m
    robot.set_gripper(True)
    robot.advance(0.6)
    assert robot.gripper_closed and robot.sim.gripper_opening_m < opening - 0.05
    robot.set_gripper(False)
    robot.advance(0.6)
    assert robot.sim.gripper_opening_m == pytest.approx(opening, abs=5e-3)


def test_close_stops_and_disconnects(robot):
    robot.speedj([0.3, 0, 0, 0, 0, 0], 8.0, 0.5)
    robot.advance(0.1)
    robot.close()
    assert robot.latest_state() is None
    robot.advance(0.5)
    assert np.abs(robot.sim.qd).max() < 0.01


def test_rotation_vector():
    c, s = math.cos(0.3), math.sin(0.3)
    assert rotation_vector(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])) == pytest.approx([0, 0, 0.3])
    assert rotation_vector(np.eye(3)) == pytest.approx([0, 0, 0])
