"""RTDEClient against the in-process mock robot on 127.0.0.1 (ephemeral ports)."""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import pytest

from drivers.robot import (
    CommandLimits,
    CommandRefusedError,
    RobotState,
    RuntimeState,
    SafetyMode,
    check_speedj,
)
from drivers.rtde.client import RTDEClient, RTDEClientConfig, RTDEInUseError
from drivers.rtde.control_script import RegisterMap
from sim.mock_robot import KinematicBackend, MockRobot, MockRobotConfig
from vscbf_service.errors import RobotConnectionError


def _mock(**kwargs) -> MockRobot:
    base = dict(rtde_port=0, secondary_port=0, realtime_port=0, dashboard_port=0)
    base.update(kwargs)
    return MockRobot(MockRobotConfig(**base))


def _client(robot: MockRobot, **kwargs) -> RTDEClient:
    cfg = RTDEClientConfig(
        port=robot.rtde_port, secondary_port=robot.secondary_port, **kwargs
    )
    return RTDEClient(cfg)


@pytest.fixture
def robot():
    with _mock(start_running=True) as r:
        yield r


@pytest.fixture
def client(robot):
    c = _client(robot)
    c.connect()
    yield c
    c.close()


def _wait(predicate, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return False


def _running_state(**changes) -> RobotState:
    state = RobotState(
        timestamp_s=1.0, q_rad=(0.0,) * 6, qd_rad_s=(0.0,) * 6, tcp_pose=(0.0,) * 6,
        target_q_rad=(0.0,) * 6, robot_mode=7, safety_mode=1, safety_status_bits=1,
        runtime_state=2, speed_scaling=1.0, command_seq=0, program_running=True,
        received_monotonic_s=time.monotonic(),
    )
    return dataclasses.replace(state, **changes)


# --------------------------------------------------------------------------- refusal rules


@pytest.mark.parametrize(
    ("qd", "accel", "t", "reason"),
    [
        ((math.nan, 0, 0, 0, 0, 0), 1.0, 0.1, "non_finite"),
        ((0, math.inf, 0, 0, 0, 0), 1.0, 0.1, "non_finite"),
        ((0, 0, 0, 0, 0, 0), math.nan, 0.1, "non_finite"),
        ((0, 0, 0, 0, 0, 0), 1.0, math.inf, "non_finite"),
        ((3.2, 0, 0, 0, 0, 0), 1.0, 0.1, "over_limit"),
        ((0, 0, 0, 0, 0, -6.3), 1.0, 0.1, "over_limit"),
        ((0, 0, 0, 0, 0, 0), 100.0, 0.1, "over_limit"),
        ((0, 0, 0, 0, 0, 0), 1.0, 5.0, "over_limit"),
        ((0, 0, 0, 0, 0, 0), -1.0, 0.1, "over_limit"),
        ((0, 0, 0), 1.0, 0.1, "bad_shape"),
    ],
)
def test_check_speedj_refuses_bad_values(qd, accel, t, reason):
    with pytest.raises(CommandRefusedError) as info:
        check_speedj(qd, accel, t, _running_state(), CommandLimits())
    assert info.value.reason == reason


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"robot_mode": 5}, "not_running"),
        ({"safety_mode": 3}, "not_running"),
        ({"runtime_state": 1}, "not_running"),
        ({"program_running": False}, "not_running"),
        ({"received_monotonic_s": time.monotonic() - 10}, "stale_state"),
    ],
)
def test_check_speedj_refuses_a_robot_not_running_normally(changes, reason):
    with pytest.raises(CommandRefusedError) as info:
        check_speedj((0.1,) * 6, 1.0, 0.1, _running_state(**changes), CommandLimits())
    assert info.value.reason == reason
    with pytest.raises(CommandRefusedError, match="no robot state"):
        check_speedj((0.1,) * 6, 1.0, 0.1, None, CommandLimits())


def test_check_speedj_accepts_a_good_command():
    qd, a, t = check_speedj([0.1, -0.2, 0, 0, 0, 1.0], 2.0, 0.1, _running_state(), CommandLimits())
    assert qd == (0.1, -0.2, 0.0, 0.0, 0.0, 1.0) and (a, t) == (2.0, 0.1)


# --------------------------------------------------------------------------- against the mock


def test_connect_streams_the_state_and_runs_the_program(client, robot):
    assert client.frequency_hz == 500.0
    assert client.controller_version is not None and client.controller_version.major == 5
    state = client.state()
    assert state.program_running and state.runtime_state == RuntimeState.PLAYING
    assert client.is_running_normally()
    assert client.state_age_s() < 0.1
    n = client.packages_received
    time.sleep(0.2)
    assert client.packages_received - n > 30  # loose: 500 Hz nominal


def test_state_at_is_the_newest_state_received_by_then(client, robot):
    time.sleep(0.1)
    mid = time.monotonic()
    time.sleep(0.05)
    at = client.state_at(mid)
    assert at is not None and at.received_monotonic_s <= mid
    newer = client.latest_state()
    assert newer is not None and newer.received_monotonic_s > mid
    assert mid - at.received_monotonic_s < 0.05  # the last one before it, not an old one
    assert client.state_at(mid - 10.0) is None  # older than the kept history


def test_speedj_moves_the_joints_at_the_commanded_velocity(client, robot):
    qd_cmd = (0.3, -0.2, 0.0, 0.0, 0.0, 0.5)
    t_end = time.monotonic() + 0.6
    seq = 0
    while time.monotonic() < t_end:
        seq = client.speedj(qd_cmd, 3.0, 0.1)
        time.sleep(0.01)
    s0 = client.wait_for_state(after_seq=seq)
    while time.monotonic() < t_end + 0.3:
        seq = client.speedj(qd_cmd, 3.0, 0.1)
        time.sleep(0.01)
    s1 = client.wait_for_state(after_seq=seq)
    assert s1.qd_rad_s == pytest.approx(qd_cmd, abs=1e-6)
    dt = s1.timestamp_s - s0.timestamp_s
    rates = [(b - a) / dt for a, b in zip(s0.q_rad, s1.q_rad, strict=True)]
    assert rates == pytest.approx(qd_cmd, abs=1e-3)
    assert s1.command_seq == seq


def test_speedj_refusals_send_nothing(client, robot):
    echoed = client.state().command_seq
    for bad in ((math.nan,) * 6, (math.inf, 0, 0, 0, 0, 0), (4.0, 0, 0, 0, 0, 0)):
        with pytest.raises(CommandRefusedError):
            client.speedj(bad, 1.0, 0.1)
    time.sleep(0.05)
    assert client.state().command_seq == echoed
    assert max(abs(v) for v in robot.backend.state().qd_rad_s) == 0.0


def test_speed_stop_stopj_and_gripper(client, robot):
    for _ in range(20):
        client.speedj((0.4, 0, 0, 0, 0, 0), 4.0, 0.2)
        time.sleep(0.01)
    client.wait_for_state(after_seq=client.speed_stop(8.0))
    assert _wait(lambda: client.state().qd_rad_s[0] == 0.0, 1.0)
    seq = client.set_gripper(True)
    client.wait_for_state(after_seq=seq)
    assert isinstance(robot.backend, KinematicBackend) and robot.backend.gripper_closed
    for _ in range(20):
        client.speedj((0, 0.4, 0, 0, 0, 0), 4.0, 0.2)
        time.sleep(0.01)
    client.stopj(8.0)
    assert _wait(lambda: client.state().qd_rad_s[1] == 0.0, 1.0)
    client.wait_for_state(after_seq=client.set_gripper(False))
    assert not robot.backend.gripper_closed


def test_protective_stop_makes_speedj_refuse(client, robot):
    robot.controller.trigger_protective_stop()
    assert _wait(lambda: client.state().safety_mode == SafetyMode.PROTECTIVE_STOP)
    state = client.state()
    assert state.safety_status_bits & (1 << 2)
    assert not client.is_running_normally()
    with pytest.raises(CommandRefusedError, match="PROTECTIVE_STOP") as info:
        client.speedj((0.1,) * 6, 1.0, 0.1)
    assert info.value.reason == "not_running"
    client.speed_stop(5.0)  # stops are never refused
    robot.controller.unlock_protective_stop()
    assert robot.controller.play()
    assert _wait(client.is_running_normally)
    client.speedj((0.1,) * 6, 1.0, 0.1)


def test_powered_off_robot_refuses_and_program_is_not_uploaded():
    with _mock() as r:  # starts powered off, like URSim
        c = _client(r)
        c.connect()
        try:
            assert not c.state().program_running
            with pytest.raises(CommandRefusedError, match="POWER_OFF"):
                c.speedj((0.1,) * 6, 1.0, 0.1)
            r.controller.brake_release()
            c.start_program()
            assert _wait(c.is_running_normally)
        finally:
            c.close()


def test_watchdog_stops_the_arm_when_the_client_falls_silent(client, robot):
    for _ in range(10):
        client.speedj((0.5, 0, 0, 0, 0, 0), 5.0, 0.5)
        time.sleep(0.01)
    assert _wait(lambda: robot.backend.state().qd_rad_s[0] > 0.4)
    conn = client._conn
    assert conn is not None
    conn.stop.set()  # the client's thread dies: no more input packages, socket left open
    assert conn.thread is not None
    conn.thread.join(1.0)
    assert _wait(lambda: robot.controller.program is None, 2.0)
    assert _wait(lambda: robot.backend.state().qd_rad_s[0] == 0.0, 2.0)
    assert any("watchdog" in e for e in robot.controller.events)


def test_stall_is_noticed_within_two_periods_and_margin_then_reconnect():
    with _mock(start_running=True, lockstep=True) as r:
        stepping = threading.Event()
        stepping.set()
        done = threading.Event()

        def stepper():
            next_t = time.perf_counter()
            while not done.is_set():
                if stepping.is_set():
                    r.step()
                next_t += r.controller.period_s
                time.sleep(max(0.0, next_t - time.perf_counter()))

        thread = threading.Thread(target=stepper, daemon=True)
        thread.start()
        c = _client(r, stall_margin_s=0.05)
        try:
            c.connect()
            assert c.stall_timeout_s == pytest.approx(2 * 0.002 + 0.05)
            stepping.clear()
            stopped_at = time.monotonic()
            assert _wait(lambda: c.connection_error is not None, 2.0)
            noticed_after = time.monotonic() - stopped_at
            assert noticed_after < c.stall_timeout_s + 0.25  # loose: noisy machines
            assert "stalled" in str(c.connection_error)
            with pytest.raises(RobotConnectionError, match="stalled"):
                c.state()
            with pytest.raises(CommandRefusedError):
                c.speedj((0.1,) * 6, 1.0, 0.1)
            stepping.set()
            c.connect()  # reconnect on request
            assert c.connection_error is None and c.is_running_normally()
        finally:
            c.close()
            done.set()
            thread.join(1.0)


def test_closed_connection_is_noticed(robot):
    c = _client(robot)
    c.connect()
    try:
        assert robot.rtde is not None
        robot.rtde.stop()
        assert _wait(lambda: c.connection_error is not None, 1.0)
        assert not c.is_connected
    finally:
        c.close()


def test_in_use_registers_suggest_the_upper_range(robot):
    first = _client(robot, registers=RegisterMap(0), upload_program=False)
    first.connect()
    try:
        second = _client(robot, registers=RegisterMap(0), upload_program=False)
        with pytest.raises(RTDEInUseError, match="24–47") as info:
            second.connect()
        assert "input_int_register_0" in info.value.names
        third = _client(robot, registers=RegisterMap(24), upload_program=False)
        third.connect()  # the upper range is free
        third.close()
    finally:
        first.close()


def test_cb3_controller_gives_125_hz():
    with _mock(cb3=True, start_running=True) as r:
        c = _client(r)
        c.connect()
        try:
            assert c.frequency_hz == 125.0
            assert c.stall_timeout_s == pytest.approx(2 / 125 + 0.1)
            c.speedj((0.1, 0, 0, 0, 0, 0), 1.0, 0.1)
        finally:
            c.close()


def test_configured_frequency_over_the_controller_rate_is_refused():
    with _mock(cb3=True, start_running=True) as r:
        c = _client(r, frequency_hz=500.0)
        with pytest.raises(RobotConnectionError, match="exceeds"):
            c.connect()


def test_connect_to_nothing_is_a_clear_error():
    c = RTDEClient(RTDEClientConfig(port=1, connect_timeout_s=0.5))
    with pytest.raises(RobotConnectionError, match="cannot connect"):
        c.connect()
