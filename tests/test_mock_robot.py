"""The URSim-like mock robot, driven over raw sockets on 127.0.0.1 (ephemeral ports)."""

from __future__ import annotations

import contextlib
import itertools
import math
import socket
import struct
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.robot import RobotMode, RuntimeState, SafetyMode
from drivers.rtde import protocol
from drivers.rtde.control_script import ControlScriptParams, RegisterMap, render_control_script
from drivers.rtde.protocol import (
    IN_USE,
    NOT_FOUND,
    MessageLevel,
    Packet,
    PacketReader,
    PacketType,
    Recipe,
)
from drivers.rtde.secondary import send_script
from sim.mock_robot import KinematicBackend, MockRobot, MockRobotConfig
from sim.mock_robot.cli import build_parser, config_from_args, register
from sim.mock_robot.pose import TCPPoseModel
from vscbf_service.control.kinematics import UR3Kinematics

HOST = "127.0.0.1"


def _sdu_receive_variables(register_offset: int) -> list[str]:
    """The list ur_rtde's RTDEReceiveInterface requests when given no variables.

    From SDU ur_rtde src/rtde_receive_interface.cpp (setupRecipes) and FACTS.md: the
    base list, the version-dependent extras (payload/payload_cog from 5.5.1,
    ft_raw_wrench from 5.9) and output registers 2, 12-19 (+ the register offset).
    """
    names = [
        "timestamp", "target_q", "target_qd", "target_qdd", "target_current", "target_moment",
        "actual_q", "actual_qd", "actual_current", "joint_control_output", "actual_TCP_pose",
        "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose", "target_TCP_speed",
        "actual_digital_input_bits", "joint_temperatures", "actual_execution_time", "robot_mode",
        "joint_mode", "safety_mode", "actual_tool_accelerometer", "speed_scaling",
        "target_speed_fraction", "actual_momentum", "actual_main_voltage", "actual_robot_voltage",
        "actual_robot_current", "actual_joint_voltage", "actual_digital_output_bits",
        "runtime_state", "standard_analog_input0", "standard_analog_input1",
        "standard_analog_output0", "standard_analog_output1", "robot_status_bits",
        "safety_status_bits", "payload", "payload_cog", "ft_raw_wrench",
    ]
    names.append(f"output_int_register_{2 + register_offset}")
    names += [f"output_int_register_{i + register_offset}" for i in range(12, 20)]
    names += [f"output_double_register_{i + register_offset}" for i in range(12, 20)]
    return names


#: the types ur_rtde decodes those variables with (FACTS.md)
_SDU_TYPES = {
    **{n: "DOUBLE" for n in (
        "timestamp", "actual_execution_time", "speed_scaling", "target_speed_fraction",
        "actual_momentum", "actual_main_voltage", "actual_robot_voltage", "actual_robot_current",
        "standard_analog_input0", "standard_analog_input1", "standard_analog_output0",
        "standard_analog_output1", "payload")},
    **{n: "VECTOR6D" for n in (
        "target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q",
        "actual_qd", "actual_current", "joint_control_output", "actual_TCP_pose",
        "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose", "target_TCP_speed",
        "joint_temperatures", "actual_joint_voltage", "ft_raw_wrench")},
    "actual_tool_accelerometer": "VECTOR3D",
    "payload_cog": "VECTOR3D",
    "robot_mode": "INT32",
    "safety_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "runtime_state": "UINT32",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "actual_digital_input_bits": "UINT64",
    "actual_digital_output_bits": "UINT64",
}


class RawRTDE:
    """A minimal test-side RTDE peer that checks one reply per request."""

    def __init__(self, port: int):
        self.sock = socket.create_connection((HOST, port), timeout=2.0)
        self.reader = PacketReader()
        self.queue: list[Packet] = []

    def close(self) -> None:
        self.sock.close()

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def next_packet(self, timeout_s: float = 2.0) -> Packet | None:
        deadline = time.monotonic() + timeout_s
        while not self.queue:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                return None
            if not data:
                raise ConnectionError("closed")
            self.queue += self.reader.feed(data)
        return self.queue.pop(0)

    def request(self, data: bytes, reply: PacketType, quiet_s: float = 0.03) -> Packet:
        self.send(data)
        packet = self.next_packet()
        assert packet is not None and packet.type == reply, packet
        # exactly one reply: nothing else follows a handshake reply
        assert self.next_packet(quiet_s) is None
        return packet

    def setup_outputs(self, names, hz):
        packet = self.request(protocol.encode_setup_outputs(names, hz), PacketType.SETUP_OUTPUTS)
        return protocol.decode_setup_reply(packet)

    def setup_inputs(self, names):
        packet = self.request(protocol.encode_setup_inputs(names), PacketType.SETUP_INPUTS)
        return protocol.decode_setup_reply(packet)

    def start(self) -> bool:
        self.send(protocol.encode_start())
        packet = self.next_packet()
        assert packet is not None and packet.type == PacketType.START
        return protocol.decode_accepted(packet)


def _mock(**kwargs) -> MockRobot:
    base = dict(rtde_port=0, secondary_port=0, realtime_port=0, dashboard_port=0)
    base.update(kwargs)
    return MockRobot(MockRobotConfig(**base))


@pytest.fixture
def robot():
    with _mock(start_running=True) as r:
        yield r


@pytest.fixture
def lockstep():
    with _mock(start_running=True, lockstep=True) as r:
        yield r


def _dashboard(port: int):
    sock = socket.create_connection((HOST, port), timeout=2.0)
    f = sock.makefile("rw", encoding="utf-8", newline="\n")
    greeting = f.readline().strip()

    def ask(command: str) -> str:
        f.write(command + "\n")
        f.flush()
        return f.readline().strip()

    return sock, greeting, ask


# --------------------------------------------------------------------------- RTDE handshake


def test_handshake_like_sdu_ur_rtde_receive_interface(robot):
    peer = RawRTDE(robot.rtde_port)
    try:
        v = peer.request(protocol.encode_request_protocol_version(2), PacketType.REQUEST_PROTOCOL_VERSION)
        assert protocol.decode_accepted(v)
        for _ in range(2):  # ur_rtde asks for the version twice
            v = peer.request(protocol.encode_controller_version_request(), PacketType.GET_URCONTROL_VERSION)
            version = protocol.decode_controller_version(v)
        assert version.major == 5
        for offset in (0, 24):
            names = _sdu_receive_variables(offset)
            reply = peer.setup_outputs(names, 500.0)
            assert reply.accepted and reply.recipe_id >= 1
            expected = [_SDU_TYPES.get(n, "INT32" if "int_register" in n else "DOUBLE") for n in names]
            assert list(reply.types) == expected
        recipe = Recipe(reply.recipe_id, tuple(names), reply.types)
        assert peer.start()
        for _ in range(4):  # both output recipes stream; take the last one's package
            packet = peer.next_packet()
            assert packet is not None and packet.type == PacketType.DATA_PACKAGE
            if protocol.data_recipe_id(packet) == recipe.recipe_id:
                break
        values = recipe.decode(packet)
        assert values["robot_mode"] == RobotMode.RUNNING
        assert len(values["actual_q"]) == 6
    finally:
        peer.close()


def test_refuses_other_protocol_versions(robot):
    peer = RawRTDE(robot.rtde_port)
    try:
        v = peer.request(protocol.encode_request_protocol_version(7), PacketType.REQUEST_PROTOCOL_VERSION)
        assert not protocol.decode_accepted(v)
    finally:
        peer.close()


def test_unknown_output_is_not_found(robot):
    peer = RawRTDE(robot.rtde_port)
    try:
        reply = peer.setup_outputs(["actual_q", "no_such_variable"], 125.0)
        assert reply.types == ("VECTOR6D", NOT_FOUND)
        assert reply.recipe_id == protocol.INVALID_RECIPE_ID
        reply = peer.setup_inputs(["input_int_register_30", "actual_q"])
        assert reply.types == ("INT32", NOT_FOUND) and not reply.accepted
    finally:
        peer.close()


def test_cb3_personality_streams_at_most_125_hz():
    with _mock(cb3=True, start_running=True) as r:
        peer = RawRTDE(r.rtde_port)
        try:
            v = peer.request(protocol.encode_controller_version_request(), PacketType.GET_URCONTROL_VERSION)
            assert protocol.decode_controller_version(v).major == 3
            assert peer.setup_outputs(["timestamp"], 500.0).recipe_id == 0
            assert peer.setup_outputs(["timestamp"], 125.0).recipe_id >= 1
        finally:
            peer.close()


def test_input_in_use_by_another_client(robot):
    a, b = RawRTDE(robot.rtde_port), RawRTDE(robot.rtde_port)
    try:
        assert a.setup_inputs(["input_int_register_0", "input_double_register_0"]).accepted
        reply = b.setup_inputs(["input_double_register_1", "input_int_register_0"])
        assert reply.types == ("DOUBLE", IN_USE) and not reply.accepted
        a.close()
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:  # released when its owner leaves
            if b.setup_inputs(["input_int_register_0"]).accepted:
                break
            time.sleep(0.05)
        else:
            pytest.fail("input register not released after its owner disconnected")
    finally:
        b.close()


def test_streams_at_the_requested_rate_to_several_clients(robot):
    peers = [RawRTDE(robot.rtde_port) for _ in range(2)]
    try:
        recipes = []
        for peer, hz in zip(peers, (125.0, 50.0), strict=True):
            reply = peer.setup_outputs(["timestamp", "actual_q"], hz)
            recipes.append(Recipe(reply.recipe_id, ("timestamp", "actual_q"), reply.types))
            assert peer.start()
        window_s = 1.0
        stamps: list[list[float]] = [[], []]
        t0 = time.monotonic()
        while time.monotonic() - t0 < window_s:  # read both clients over the same window
            for peer, recipe, got in zip(peers, recipes, stamps, strict=True):
                while (packet := peer.next_packet(0.002)) is not None:
                    assert packet.type == PacketType.DATA_PACKAGE
                    got.append(recipe.decode(packet)["timestamp"])
        for got, hz in zip(stamps, (125.0, 50.0), strict=True):
            # loose wall-clock bound (the first client's backlog included); the
            # controller clock, though, must step by exactly one period
            assert 0.5 * hz * window_s < len(got) < 1.5 * hz * window_s + 10
            steps = [round((b - a) * hz, 6) for a, b in itertools.pairwise(got)]
            assert sorted(set(steps)) == [1.0]
    finally:
        for peer in peers:
            peer.close()


def test_data_follows_the_start_reply_immediately(robot):
    peer = RawRTDE(robot.rtde_port)
    try:
        peer.setup_outputs(["timestamp"], 500.0)
        peer.send(protocol.encode_start())
        first = peer.next_packet()
        assert first is not None and first.type == PacketType.START
        second = peer.next_packet(0.5)
        assert second is not None and second.type == PacketType.DATA_PACKAGE
        peer.send(protocol.encode_pause())
        while (packet := peer.next_packet(0.5)) is not None and packet.type != PacketType.PAUSE:
            assert packet.type == PacketType.DATA_PACKAGE
        assert packet is not None and protocol.decode_accepted(packet)
        assert peer.next_packet(0.1) is None  # paused: no more data
    finally:
        peer.close()


def test_malformed_packet_gets_an_error_and_others_are_served(robot):
    good, bad = RawRTDE(robot.rtde_port), RawRTDE(robot.rtde_port)
    try:
        reply = good.setup_outputs(["timestamp"], 125.0)
        recipe = Recipe(reply.recipe_id, ("timestamp",), reply.types)
        assert good.start()
        bad.send(struct.pack(">HB", 1, ord("V")))
        packet = bad.next_packet()
        assert packet is not None and packet.type == PacketType.TEXT_MESSAGE
        msg = protocol.decode_text_message(packet)
        assert msg.level == MessageLevel.EXCEPTION and "malformed" in msg.message
        with pytest.raises((ConnectionError, OSError)):
            for _ in range(10):
                bad.next_packet(0.5)
        # another bad client: a data package of the wrong size
        bad2 = RawRTDE(robot.rtde_port)
        reply = bad2.setup_inputs(["input_int_register_40"])
        assert bad2.start()
        bad2.send(protocol.encode_packet(PacketType.DATA_PACKAGE, bytes([reply.recipe_id, 1])))
        packet = bad2.next_packet()
        assert packet is not None and "malformed" in protocol.decode_text_message(packet).message
        bad2.close()
        assert robot.rtde.protocol_errors
        for _ in range(5):
            packet = good.next_packet()
            assert packet is not None and packet.type == PacketType.DATA_PACKAGE
            recipe.decode(packet)
    finally:
        good.close()
        bad.close()


# --------------------------------------------------------------------------- the program


def _inputs_peer(port: int, regs: RegisterMap) -> tuple[RawRTDE, Recipe]:
    peer = RawRTDE(port)
    names = regs.input_names()
    reply = peer.setup_inputs(names)
    assert reply.accepted
    assert peer.start()
    return peer, Recipe(reply.recipe_id, names, reply.types)


def _command(regs: RegisterMap, cmd: int, seq: int, qd=(0.0,) * 6, accel=1.0, t=0.0, gripper=0):
    values = {
        f"input_int_register_{regs.command}": cmd,
        f"input_int_register_{regs.seq}": seq,
        f"input_int_register_{regs.gripper}": gripper,
        f"input_double_register_{regs.accel}": accel,
        f"input_double_register_{regs.time}": t,
    }
    values.update({f"input_double_register_{regs.qd(j)}": qd[j] for j in range(6)})
    return values


def _wait(predicate, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return False


def test_program_on_secondary_runs_speedj_and_watchdog_stops_a_silent_client(robot):
    regs = RegisterMap()
    peer, recipe = _inputs_peer(robot.rtde_port, regs)
    try:
        peer.send(recipe.encode(_command(regs, 0, 0)))
        send_script(HOST, render_control_script(ControlScriptParams(regs)), robot.secondary_port)
        assert _wait(lambda: robot.controller.runtime_state == RuntimeState.PLAYING)
        seq = 1
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.4:  # the client keeps writing: motion continues
            peer.send(recipe.encode(_command(regs, 1, seq, qd=(0.5, 0, 0, 0, 0, 0), accel=5.0, t=0.2)))
            seq += 1
            time.sleep(0.02)
        assert robot.backend.state().qd_rad_s[0] == pytest.approx(0.5)
        silent_at = robot.controller.time_s
        # the client falls silent: the watchdog (10 Hz) stops program and arm
        assert _wait(lambda: robot.controller.program is None)
        assert _wait(lambda: abs(robot.backend.state().qd_rad_s[0]) < 1e-9)
        assert robot.controller.runtime_state == RuntimeState.STOPPED
        assert any("watchdog" in e for e in robot.controller.events)
        # The arm stopped within the watchdog period plus the speedj time and a ramp down
        assert robot.controller.time_s - silent_at < 2.0
    finally:
        peer.close()


def _step_fed(robot: MockRobot, n: int, values: dict, every: int = 10) -> None:
    """Step ``n`` ticks, re-writing ``values`` every ``every`` ticks (feeds the watchdog)."""
    for i in range(n):
        if i % every == 0:
            robot.controller.write_inputs(values)
        robot.step()


def test_speedj_time_expiry_decelerates_to_rest(lockstep):
    regs = RegisterMap()
    c = lockstep.controller
    assert c.load_program(render_control_script(ControlScriptParams(regs)), "test")
    c.tick()  # the program starts: it reads the sequence register it will compare
    command = _command(regs, 1, 1, qd=(0, 0.4, 0, 0, 0, 0), accel=4.0, t=0.3)
    _step_fed(lockstep, 75, command)  # 0.15 s: ramp 0.1 s then cruise
    assert lockstep.backend.state().qd_rad_s[1] == pytest.approx(0.4)
    assert c.registers.int_out[regs.seq_echo] == 1 and c.registers.int_out[regs.ready] == 1
    # the same package again and again: no new command, so t = 0.3 s runs out and the
    # arm decelerates (4 rad/s²: 0.1 s) although the client keeps the watchdog fed
    _step_fed(lockstep, 150, command)
    assert lockstep.backend.state().qd_rad_s[1] == pytest.approx(0.0, abs=1e-9)
    assert c.program is not None  # the program still runs


def test_acceleration_limit_and_stopj_and_gripper(lockstep):
    regs = RegisterMap()
    c = lockstep.controller
    c.load_program(render_control_script(ControlScriptParams(regs)), "test")
    c.tick()  # the program starts: it reads the sequence register it will compare
    _step_fed(lockstep, 50, _command(regs, 1, 1, qd=(1.0, -0.5, 0, 0, 0, 0), accel=2.0, t=0.4))
    # 0.1 s at 2 rad/s² on the leading axis; the other joint arrives at the same time
    qd = lockstep.backend.state().qd_rad_s
    assert qd[0] == pytest.approx(0.2, abs=0.005) and qd[1] == pytest.approx(-0.1, abs=0.003)
    stop = _command(regs, 3, 2, accel=10.0, gripper=1)
    _step_fed(lockstep, 5, stop)
    assert c.registers.int_out[regs.seq_echo] == 2
    assert isinstance(lockstep.backend, KinematicBackend) and lockstep.backend.gripper_closed
    _step_fed(lockstep, 20, stop)
    assert max(abs(v) for v in lockstep.backend.state().qd_rad_s) == 0.0
    assert lockstep.step().values["actual_digital_output_bits"] == 1 << 16


def test_position_limit_triggers_a_protective_stop(lockstep):
    regs = RegisterMap()
    c = lockstep.controller
    c.load_program(render_control_script(ControlScriptParams(regs, watchdog_min_hz=0.01)), "t")
    c.tick()  # the program starts: it reads the sequence register it will compare
    for seq in range(1, 31):  # 3 s of 3 rad/s on the last wrist: past 2π
        c.write_inputs(_command(regs, 1, seq, qd=(0, 0, 0, 0, 0, 3.0), accel=40.0, t=0.2))
        lockstep.step(50)
    snap = lockstep.step()
    assert snap.values["safety_mode"] == SafetyMode.PROTECTIVE_STOP
    assert snap.values["safety_status_bits"] & (1 << 2)
    assert snap.values["runtime_state"] == RuntimeState.PAUSED
    assert lockstep.backend.state().q_rad[5] <= 2 * math.pi + 1e-9


def test_script_ports_stream_no_state_and_a_reading_client_blocks_nothing(robot):
    # a client that only reads (as a state monitor would) gets nothing: the mock
    # streams no robot-state messages on 30002/30003 ...
    readers = [socket.create_connection((HOST, port), timeout=2.0)
               for port in (robot.secondary_port, robot.realtime_port)]
    try:
        for sock in readers:
            sock.settimeout(0.2)
            with pytest.raises(TimeoutError):
                sock.recv(4096)
        # ... and neither the server nor other clients wait for it
        send_script(HOST, render_control_script(ControlScriptParams()), robot.secondary_port)
        assert _wait(lambda: robot.controller.program is not None)
    finally:
        for sock in readers:
            sock.close()


def test_script_port_cuts_off_an_endless_line(robot, monkeypatch):
    from sim.mock_robot import secondary_server

    monkeypatch.setattr(secondary_server, "MAX_LINE_CHARS", 10_000)
    with socket.create_connection((HOST, robot.secondary_port), timeout=2.0) as sock:
        with contextlib.suppress(OSError):  # the server may close while we still send
            for _ in range(10):
                sock.sendall(b"x" * 4096)
        assert _wait(lambda: any("client dropped" in u for u in robot.controller.unsupported))
        sock.settimeout(2.0)
        with contextlib.suppress(OSError):
            assert sock.recv(4096) == b""  # closed by the server
    assert robot.controller.program is None
    # the port still serves
    send_script(HOST, render_control_script(ControlScriptParams()), robot.secondary_port)
    assert _wait(lambda: robot.controller.program is not None)


def test_any_program_runs_and_a_syntax_error_is_reported_and_not_run(robot):
    # a one-line command (as python-urx sends) is a program of its own
    send_script(HOST, "speedj([0.1,0,0,0,0,0], 1.0, 0.5)\n", robot.secondary_port)
    assert _wait(lambda: robot.backend.state().qd_rad_s[0] > 0.05)
    assert _wait(lambda: robot.controller.program is None)  # it ends after its t
    broken = render_control_script(ControlScriptParams()).replace("if seq != last_seq:", "if seq != :")
    send_script(HOST, broken, robot.realtime_port)
    assert _wait(lambda: any(m.kind == "error" for m in robot.controller.messages))
    error = [m for m in robot.controller.messages if m.kind == "error"][-1]
    assert error.text.startswith("Syntax error on line 15:") and error.line == 15
    assert robot.controller.program is None
    # the real-time port accepts a program as well
    send_script(HOST, render_control_script(ControlScriptParams()), robot.realtime_port)
    assert _wait(lambda: robot.controller.program is not None)


# --------------------------------------------------------------------------- dashboard


def test_dashboard_commands():
    with _mock() as r:
        sock, greeting, ask = _dashboard(r.dashboard_port)
        try:
            assert greeting == "Connected: Universal Robots Dashboard Server"
            assert ask("robotmode") == "Robotmode: POWER_OFF"
            assert ask("PolyscopeVersion").startswith("URSoftware 5.")
            assert ask("play") == "Failed to execute: play"
            assert ask("power on") == "Powering on"
            assert ask("robotmode") == "Robotmode: IDLE"
            assert ask("brake release") == "Brake releasing"
            assert ask("robotmode") == "Robotmode: RUNNING"
            assert ask("programState") == "STOPPED <unnamed>"
            assert ask("stop") == "Failed to execute: stop"  # nothing to stop
            send_script(HOST, render_control_script(ControlScriptParams()), r.secondary_port)
            assert _wait(lambda: r.controller.program is not None)
            assert ask("programState") == "PLAYING vscbf_control"
            assert ask("stop") == "Stopped"
            assert ask("programState") == "STOPPED vscbf_control"
            assert ask("stop") == "Stopped"  # a stopped program stops again (ur_rtde relies on it)
            r.controller.trigger_protective_stop()
            assert ask("safetymode") == "Safetymode: PROTECTIVE_STOP"
            assert ask("close safety popup") == "closing safety popup"
            assert ask("unlock protective stop") == "Protective stop releasing"
            assert ask("safetymode") == "Safetymode: NORMAL"
            assert ask("play") == "Starting program"
            assert ask("programState") == "PLAYING vscbf_control"
            assert ask("power off") == "Powering off"
            assert ask("robotmode") == "Robotmode: POWER_OFF"
            assert ask("programState").startswith("STOPPED")
            assert ask("make coffee").startswith("could not understand")
            assert ask("quit") == "Disconnected"
        finally:
            sock.close()


# --------------------------------------------------------------------------- misc


def test_tcp_pose_is_pinocchios_flange_pose_as_position_and_rotation_vector():
    pose = TCPPoseModel()
    kin = UR3Kinematics()
    rng = np.random.default_rng(0)
    for q in [np.zeros(6), np.array([0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0]),
              *rng.uniform(-math.pi, math.pi, (5, 6))]:
        x, y, z, rx, ry, rz = pose(q)
        R, p = kin.flange_pose(q)
        np.testing.assert_allclose((x, y, z), p, atol=1e-12)
        rotvec = np.array((rx, ry, rz))
        assert np.linalg.norm(rotvec) <= math.pi + 1e-9  # UR: angle in [0, π]
        np.testing.assert_allclose(Rotation.from_rotvec(rotvec).as_matrix(), R, atol=1e-9)
    # upright arm (UR "zero" with the shoulder lifted): the flange straight above the base
    x, y, z, *_ = pose((0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0))
    assert z == pytest.approx(0.1519 + 0.24365 + 0.21325 + 0.08535, abs=1e-6)
    assert x == pytest.approx(0.0, abs=1e-6)
    assert y == pytest.approx(-(0.11235 + 0.0819), abs=1e-6)


def test_kinematic_backend_reports_the_pinocchio_tcp_pose(lockstep):
    state = lockstep.step().values
    _, p = UR3Kinematics().flange_pose(np.array(state["actual_q"]))
    np.testing.assert_allclose(state["actual_TCP_pose"][:3], p, atol=1e-12)


def test_cli_defaults_bind_loopback_and_standard_ports():
    cfg = config_from_args(build_parser().parse_args([]))
    assert cfg.host == "127.0.0.1"
    assert (cfg.rtde_port, cfg.secondary_port, cfg.dashboard_port) == (30004, 30002, 29999)
    cfg = config_from_args(build_parser().parse_args(["--cb3", "--lockstep", "--rtde-port", "0"]))
    assert cfg.cb3 and cfg.lockstep and cfg.rtde_port == 0
    args = build_parser().parse_args([])
    assert args.backend == "mujoco" and args.scene is None
    args = build_parser().parse_args(["--backend", "kinematic"])
    assert args.backend == "kinematic"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--backend", "gazebo"])


def test_register_adds_the_mock_robot_subcommand():
    import argparse

    parser = argparse.ArgumentParser(prog="vscbf")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(["mock-robot", "--backend", "kinematic", "--cb3", "--rtde-port", "0"])
    assert args.command == "mock-robot" and callable(args.func)
    cfg = config_from_args(args)
    assert cfg.cb3 and cfg.rtde_port == 0 and cfg.host == "127.0.0.1"
