"""The mock robot's MuJoCo backend, end to end through the RTDE client on 127.0.0.1."""

from __future__ import annotations

import argparse
import math
import threading
import time

import numpy as np
import pinocchio as pin
import pytest

from drivers.robot import CommandRefusedError, RuntimeState, SafetyMode
from drivers.rtde import protocol
from drivers.rtde.client import RTDEClient, RTDEClientConfig
from drivers.rtde.control_script import ControlScriptParams, RegisterMap, render_control_script
from drivers.rtde.protocol import PacketType, Recipe
from sim.mock_robot import MockRobot, MockRobotConfig
from sim.mock_robot.cli import _run_lockstep, backend_factory, build_parser, main
from sim.mock_robot.mujoco_backend import MuJoCoBackend
from sim.scene import build_model, load_scene
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.errors import ConfigError

HOST = "127.0.0.1"
PORTS = dict(rtde_port=0, secondary_port=0, realtime_port=0, dashboard_port=0)


@pytest.fixture(scope="module")
def scene():
    return load_scene("paper")


@pytest.fixture(scope="module")
def model(scene):
    return build_model(scene)


@pytest.fixture(scope="module")
def kin():
    return UR3Kinematics()


def _mock(scene, model, *, q0=None, **kwargs) -> MockRobot:
    cfg = MockRobotConfig(host=HOST, start_running=True, **{**PORTS, **kwargs})
    return MockRobot(cfg, lambda: MuJoCoBackend(scene, model=model, q0_rad=q0))


@pytest.fixture
def robot(scene, model):
    with _mock(scene, model) as r:
        yield r


@pytest.fixture
def client(robot):
    c = RTDEClient(RTDEClientConfig(host=HOST, port=robot.rtde_port, secondary_port=robot.secondary_port))
    c.connect()
    try:
        yield c
    finally:
        c.close()


def _drive(client: RTDEClient, qd, accel: float, duration_s: float, *, t: float = 0.1) -> list:
    """Command ``speedj(qd, accel, t)`` every 20 ms for ``duration_s`` [s]; return the states seen."""
    states = []
    seq = client.speedj(qd, accel, t)
    first = client.wait_for_state(after_seq=seq)
    states.append(first)
    next_send = time.monotonic() + 0.02
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        if time.monotonic() >= next_send:
            client.speedj(qd, accel, t)
            next_send += 0.02
        state = client.wait_for_state(timeout_s=0.5)
        if state is not states[-1]:
            states.append(state)
    return states


def _wait(predicate, timeout_s=2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return False


# --------------------------------------------------------------------------- end to end


def test_speedj_through_the_client_moves_the_mujoco_joints(robot, client):
    backend = robot.backend
    assert isinstance(backend, MuJoCoBackend)
    accel = 1.0
    qd = np.array([0.3, -0.15, 0.0, 0.0, 0.0, 0.2])
    q_start = np.array(client.state().q_rad)
    states = _drive(client, qd, accel, 0.9)
    t0 = states[0].timestamp_s
    # the controller clock is the physics clock
    assert backend.simulation.time_s == pytest.approx(robot.controller.time_s, abs=1e-9)
    ramp_s = 0.3 / accel
    lag_s = 0.05  # the servos follow the ramped command with a small lag
    for s in states:
        dt = s.timestamp_s - t0
        v = np.array(s.qd_rad_s)
        # within the acceleration limit: the leading axis no faster than a · t (+ the ramp's first period)
        assert abs(v[0]) <= accel * (dt + 0.004) + 0.01, (dt, v)
        if dt > ramp_s + lag_s:
            np.testing.assert_allclose(v, qd, atol=0.01, err_msg=f"at {dt:.3f} s")
        elif 0.05 < dt < ramp_s - 0.05:
            # accelerating, every joint in proportion (they arrive together)
            assert 0 < v[0] < 0.3
            assert v[1] == pytest.approx(-0.5 * v[0], abs=0.01)
            assert v[5] == pytest.approx(2 / 3 * v[0], abs=0.01)
    last = states[-1]
    assert last.timestamp_s - t0 > ramp_s + lag_s + 0.2  # enough cruise was seen
    # the displacement is the integral of the trapezoid (ramp at a, then cruise)
    elapsed = last.timestamp_s - t0
    expected = qd * (elapsed - ramp_s / 2)
    np.testing.assert_allclose(np.array(last.q_rad) - q_start, expected, atol=0.02)
    assert robot.controller.safety_mode == SafetyMode.NORMAL


def test_stopj_brings_the_arm_to_rest_at_the_deceleration(robot, client):
    _drive(client, (0.0, 0.0, 0.0, 0.0, 0.0, 0.6), 6.0, 0.3)
    assert client.state().qd_rad_s[5] == pytest.approx(0.6, abs=0.02)
    seq = client.stopj(2.0)
    first = client.wait_for_state(after_seq=seq)
    t_stop = first.timestamp_s
    states = [first]
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        states.append(client.wait_for_state(timeout_s=0.5))
    for s in states:  # 0.6 rad/s down at 2 rad/s²: on the ramp, within the servo's lag
        dt = s.timestamp_s - t_stop
        ramp = max(0.0, 0.6 - 2.0 * dt)
        assert s.qd_rad_s[5] == pytest.approx(ramp, abs=0.06), f"at {dt:.3f} s"
    rest = states[-1]
    assert rest.timestamp_s - t_stop > 0.6
    assert max(abs(v) for v in rest.qd_rad_s) < 1e-3
    assert client.wait_for_state().q_rad == pytest.approx(rest.q_rad, abs=1e-4)  # and stays


def test_set_gripper_closes_and_opens_the_sim_gripper(robot, client):
    backend = robot.backend
    assert isinstance(backend, MuJoCoBackend)
    open_m = backend.gripper_opening_m
    assert open_m == pytest.approx(backend.gripper_open_m, abs=2e-3)
    seq = client.set_gripper(True)
    client.wait_for_state(after_seq=seq)
    assert backend.gripper_closed
    assert _wait(lambda: backend.gripper_opening_m < 0.005, 2.0), backend.gripper_opening_m
    assert backend.tool_outputs == [True, False]  # RTDE reports it as actual_digital_output_bits
    seq = client.set_gripper(False)
    client.wait_for_state(after_seq=seq)
    assert not backend.gripper_closed
    assert _wait(lambda: backend.gripper_opening_m > open_m - 0.003, 2.0), backend.gripper_opening_m


def test_rtde_tool_digital_output_drives_the_gripper_too(scene, model):
    with _mock(scene, model, lockstep=True, rtde_port=None) as r:
        backend = r.backend
        r.controller.write_inputs({"tool_digital_output_mask": 0b10, "tool_digital_output": 0b11})
        assert backend.tool_outputs == [False, True] and not backend.gripper_closed  # masked out
        r.controller.write_inputs({"tool_digital_output_mask": 0b01, "tool_digital_output": 0b01})
        assert backend.gripper_closed
        snap = r.step(250)
        assert backend.gripper_opening_m < 0.005
        assert snap.values["actual_digital_output_bits"] == 0b11 << 16


def test_a_period_that_is_not_whole_physics_steps_is_refused(scene, model):
    backend = MuJoCoBackend(scene, model=model)
    with pytest.raises(ValueError, match="whole number"):
        backend.step(0.003)


def test_actual_tcp_pose_is_pinocchios_flange_pose(robot, client, kin):
    _drive(client, (0.2, -0.2, 0.3, 0.2, -0.3, 0.4), 4.0, 0.3)
    for _ in range(5):
        state = client.wait_for_state()
        R, p = kin.flange_pose(np.array(state.q_rad))
        np.testing.assert_allclose(state.tcp_pose[:3], p, atol=1e-9)
        np.testing.assert_allclose(pin.exp3(np.array(state.tcp_pose[3:])), R, atol=1e-9)
        assert np.linalg.norm(state.tcp_pose[3:]) <= math.pi + 1e-9


def test_the_simulation_is_the_streamed_state(scene, model, kin):
    backend = MuJoCoBackend(scene, model=model)
    sim = backend.simulation
    state = backend.state()
    np.testing.assert_allclose(state.q_rad, scene.robot.start_q_rad, atol=1e-12)
    np.testing.assert_array_equal(state.q_rad, sim.q)
    # at rest MuJoCo's tool0 and Pinocchio's flange are the same frame
    R_mj, p_mj = sim.flange_pose()
    R, p = kin.flange_pose(sim.q)
    np.testing.assert_allclose(p_mj, p, atol=1e-6)
    np.testing.assert_allclose(R_mj, R, atol=1e-6)
    backend.set_velocity_target((0.5, 0, 0, 0, 0, 0), 5.0)
    for _ in range(100):
        state = backend.step(0.002)
    with backend.lock:  # what a renderer does: the same physics, read under the lock
        np.testing.assert_array_equal(state.q_rad, sim.q)
        assert sim.time_s == pytest.approx(0.2)


# --------------------------------------------------------------------------- safety, lockstep


def _command(regs: RegisterMap, cmd: int, seq: int, qd=(0.0,) * 6, accel=1.0, t=0.0):
    values = {
        f"input_int_register_{regs.command}": cmd,
        f"input_int_register_{regs.seq}": seq,
        f"input_int_register_{regs.gripper}": 0,
        f"input_double_register_{regs.accel}": accel,
        f"input_double_register_{regs.time}": t,
    }
    values.update({f"input_double_register_{regs.qd(j)}": qd[j] for j in range(6)})
    return values


def test_position_limit_is_a_protective_stop_and_the_arm_may_leave_it(scene, model):
    q0 = (*scene.robot.start_q_rad[:5], 2 * math.pi - 0.2)
    regs = RegisterMap()
    with _mock(scene, model, q0=q0, lockstep=True, rtde_port=None) as r:
        backend = r.backend
        assert isinstance(backend, MuJoCoBackend)
        hi = backend.position_limits_rad[5][1]
        assert hi == pytest.approx(2 * math.pi - 0.01)
        c = r.controller
        c.load_program(render_control_script(ControlScriptParams(regs, watchdog_min_hz=0.01)), "test")
        c.tick()  # the program starts: it reads the sequence register it will compare
        seq = 0
        for _ in range(20):  # 2 s at +1 rad/s on wrist 3: through the limit
            seq += 1
            c.write_inputs(_command(regs, 1, seq, qd=(0, 0, 0, 0, 0, 1.0), accel=10.0, t=0.2))
            snap = r.step(50)
            if snap.values["safety_mode"] == SafetyMode.PROTECTIVE_STOP:
                break
        assert snap.values["safety_mode"] == SafetyMode.PROTECTIVE_STOP
        assert snap.values["runtime_state"] == RuntimeState.PAUSED
        assert any("position limit" in e for e in c.events)
        q_stop = snap.values["actual_q"][5]
        assert hi < q_stop < hi + 0.02  # halted where it crossed (servo lag only)
        snap = r.step(50)
        assert max(abs(v) for v in snap.values["actual_qd"]) < 1e-2
        assert snap.values["actual_q"][5] == pytest.approx(q_stop, abs=5e-3)
        # unlock and play: moving back inside is allowed ...
        assert c.unlock_protective_stop() and c.play()
        seq += 1
        c.write_inputs(_command(regs, 1, seq, qd=(0, 0, 0, 0, 0, -0.5), accel=10.0, t=0.2))
        snap = r.step(50)
        assert snap.values["safety_mode"] == SafetyMode.NORMAL
        assert snap.values["actual_q"][5] < q_stop
        # ... and pushing out again stops it again
        for _ in range(10):
            seq += 1
            c.write_inputs(_command(regs, 1, seq, qd=(0, 0, 0, 0, 0, 1.0), accel=10.0, t=0.2))
            snap = r.step(50)
        assert snap.values["safety_mode"] == SafetyMode.PROTECTIVE_STOP


def test_protective_stop_is_seen_by_the_client_and_refuses_speedj(robot, client):
    _drive(client, (0.3, 0, 0, 0, 0, 0), 3.0, 0.2)
    robot.controller.trigger_protective_stop("test")
    assert _wait(lambda: client.state().safety_mode == SafetyMode.PROTECTIVE_STOP)
    assert _wait(lambda: max(abs(v) for v in client.state().qd_rad_s) < 1e-3)
    with pytest.raises(CommandRefusedError) as info:
        client.speedj((0.1, 0, 0, 0, 0, 0), 1.0, 0.1)
    assert info.value.reason == "not_running"


def test_a_diverged_simulation_is_a_protective_stop(scene, model):
    with _mock(scene, model, lockstep=True, rtde_port=None) as r:
        r.backend.simulation.data.qvel[0] = math.nan  # what an unstable model would do
        snap = r.step()
        assert snap.values["safety_mode"] == SafetyMode.PROTECTIVE_STOP
        assert any("diverged" in e for e in r.controller.events)
        assert all(math.isfinite(v) for v in snap.values["actual_q"])


def test_cb3_mode_steps_four_physics_steps_per_tick(scene, model):
    with _mock(scene, model, cb3=True, lockstep=True, rtde_port=None) as r:
        snap = r.step(10)
        assert snap.time_s == pytest.approx(0.08)
        assert r.backend.simulation.time_s == pytest.approx(0.08)


# --------------------------------------------------------------------------- command line


def test_backend_factory_follows_the_arguments():
    parser = build_parser()
    factory = backend_factory(parser.parse_args(["--scene", "paper"]))
    backend = factory()
    assert isinstance(backend, MuJoCoBackend)
    from sim.mock_robot import KinematicBackend

    assert backend_factory(parser.parse_args(["--backend", "kinematic"])) is KinematicBackend
    with pytest.raises(ConfigError, match="bundled scenes"):
        backend_factory(parser.parse_args(["--scene", "no_such_scene"]))


def test_cli_with_a_bad_scene_fails_before_binding_any_port():
    assert main(["--scene", "no_such_scene", "--rtde-port", "0"]) == 2


def test_lockstep_from_the_command_line_steps_only_while_an_rtde_client_streams(scene, model):
    with _mock(scene, model, lockstep=True) as r:
        stop = threading.Event()
        loop = threading.Thread(target=_run_lockstep, args=(r, stop), daemon=True)
        loop.start()
        try:
            time.sleep(0.15)
            assert r.controller.ticks == 0  # no client: idle, no core burnt
            import socket

            from drivers.rtde.protocol import PacketReader

            with socket.create_connection((HOST, r.rtde_port), timeout=2.0) as sock:
                sock.sendall(protocol.encode_setup_outputs(["timestamp"], 500.0))
                reader = PacketReader()
                packets: list = []
                deadline = time.monotonic() + 2.0
                while not packets and time.monotonic() < deadline:
                    packets += reader.feed(sock.recv(65536))
                reply = protocol.decode_setup_reply(packets.pop(0))
                recipe = Recipe(reply.recipe_id, ("timestamp",), reply.types)
                sock.sendall(protocol.encode_start())
                got = 0
                deadline = time.monotonic() + 2.0
                while got < 20 and time.monotonic() < deadline:
                    packets += reader.feed(sock.recv(65536))
                    for packet in packets:
                        if packet.type == PacketType.DATA_PACKAGE:
                            recipe.decode(packet)
                            got += 1
                    packets.clear()
                assert got >= 20 and r.controller.ticks > 0
            assert _wait(lambda: r.rtde is not None and r.rtde.streaming_clients == 0)
            time.sleep(0.05)
            ticks = r.controller.ticks
            time.sleep(0.15)
            assert r.controller.ticks == ticks  # the client left: idle again
        finally:
            stop.set()
            loop.join(timeout=2.0)
        assert not loop.is_alive()


def test_register_runs_the_same_main_logic():
    from sim.mock_robot.cli import register, run

    parser = argparse.ArgumentParser(prog="vscbf")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["mock-robot", "--scene", "no_such_scene"])
    assert args.func is run and args.backend == "mujoco"
    assert args.func(args) == 2
