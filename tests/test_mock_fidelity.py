"""The mock controller's RTDE and dashboard servers behave as a UR controller's do.

Each test is one fidelity item of issue 16: the documented variables with their types,
UR's own RTDE client example (``examples/record.py``), separate recipe ID spaces,
input packages before START, protocol version 1, connection limits, slow readers and
bounded lines.
"""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_mock_robot import HOST, RawRTDE, _dashboard, _mock, _wait

from drivers.rtde import protocol
from drivers.rtde.protocol import INVALID_RECIPE_ID, NOT_FOUND, PacketType

_GUIDE = Path(__file__).parent / "data" / "rtde_guide_variables.tsv"

#: the output recipe of UR's RTDE client example, examples/record_configuration.xml
#: (UniversalRobots/RTDE_Python_Client_Library): the fields it does not comment out
RECORD_EXAMPLE_OUTPUTS = """
timestamp target_q target_qd target_qdd target_current target_moment actual_q actual_qd
actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force
target_TCP_pose target_TCP_speed actual_digital_input_bits joint_temperatures
actual_execution_time robot_mode joint_mode safety_status actual_tool_accelerometer
speed_scaling target_speed_fraction actual_momentum actual_main_voltage actual_robot_voltage
actual_robot_current actual_joint_voltage actual_digital_output_bits runtime_state
joint_position_deviation_ratio
""".split()  # noqa: SIM905


def _guide() -> list[tuple[str, str, str]]:
    rows = []
    for line in _GUIDE.read_text().splitlines():
        if line and not line.startswith("#"):
            name, type_name, direction = line.split("\t")
            rows.append((name, type_name, direction))
    return rows


def _chunks(names: list[str], limit: int = protocol.MAX_NAMES_BYTES - 16) -> list[list[str]]:
    """Name lists that each fit one setup request."""
    chunks: list[list[str]] = [[]]
    for name in names:
        if len(",".join([*chunks[-1], name])) > limit:
            chunks.append([])
        chunks[-1].append(name)
    return chunks


@pytest.fixture
def robot():
    with _mock(start_running=True) as r:
        yield r


def test_every_variable_of_the_rtde_guide_has_its_documented_type(robot):
    rows = _guide()
    assert len(rows) > 400
    outputs = [(n, t) for n, t, _ in rows]  # inputs can be read back as outputs
    inputs = [(n, t) for n, t, d in rows if d == "input"]
    peer = RawRTDE(robot.rtde_port)
    try:
        recipes = []
        for chunk in _chunks([n for n, _ in outputs]):
            reply = peer.setup_outputs(chunk, 125)
            documented = [dict(outputs)[n] for n in chunk]
            assert list(reply.types) == documented
            assert reply.recipe_id != INVALID_RECIPE_ID
            recipes.append(protocol.Recipe(reply.recipe_id, tuple(chunk), reply.types))
        # every input a client may write, with its type (another client holds none of them)
        for chunk in _chunks([n for n, _ in inputs]):
            reply = peer.setup_inputs(chunk)
            assert list(reply.types) == [dict(inputs)[n] for n in chunk]
        assert peer.start()
        # every output recipe streams, and its packages decode with the documented types
        seen: set[int] = set()
        deadline = time.monotonic() + 3.0
        while len(seen) < len(recipes) and time.monotonic() < deadline:
            packet = peer.next_packet()
            assert packet is not None
            if packet.type != PacketType.DATA_PACKAGE:
                continue
            rid = protocol.data_recipe_id(packet)
            recipes[rid - 1].decode(packet)
            seen.add(rid)
        assert seen == {r.recipe_id for r in recipes}
    finally:
        peer.close()


def test_a_name_the_controller_does_not_know_is_not_found_and_the_recipe_refused(robot):
    peer = RawRTDE(robot.rtde_port)
    try:
        reply = peer.setup_outputs(["actual_q", "actual_q_typo", "timestamp"], 125)
        assert reply.recipe_id == INVALID_RECIPE_ID
        assert list(reply.types) == ["VECTOR6D", NOT_FOUND, "DOUBLE"]
        # an output is not an input
        reply = peer.setup_inputs(["actual_q"])
        assert reply.recipe_id == INVALID_RECIPE_ID and list(reply.types) == [NOT_FOUND]
    finally:
        peer.close()


def test_the_record_example_recipe_of_urs_client_streams_at_125_hz(robot):
    peer = RawRTDE(robot.rtde_port)
    try:
        reply = peer.setup_outputs(RECORD_EXAMPLE_OUTPUTS, 125)
        assert NOT_FOUND not in reply.types and reply.recipe_id == 1
        recipe = protocol.Recipe(reply.recipe_id, tuple(RECORD_EXAMPLE_OUTPUTS), reply.types)
        assert peer.start()
        stamps = []
        while len(stamps) < 60:
            packet = peer.next_packet()
            assert packet is not None
            values = recipe.decode(packet)
            stamps.append(values["timestamp"])
            assert 0.0 <= values["joint_position_deviation_ratio"] <= 1.0
        steps = [b - a for a, b in itertools.pairwise(stamps)]
        assert all(s == pytest.approx(0.008, abs=1e-9) for s in steps)
    finally:
        peer.close()


@pytest.mark.skipif(
    not os.environ.get("VSCBF_UR_RTDE_CLIENT"),
    reason="VSCBF_UR_RTDE_CLIENT (a checkout of UR's RTDE_Python_Client_Library) is not set",
)
def test_urs_record_example_records_from_the_mock(robot, tmp_path):
    """UR's examples/record.py with its default configuration, unchanged, against the mock."""
    checkout = Path(os.environ["VSCBF_UR_RTDE_CLIENT"])
    examples = checkout / "examples"
    out = tmp_path / "robot_data.csv"
    result = subprocess.run(
        [sys.executable, "record.py", "--host", HOST, "--port", str(robot.rtde_port),
         "--samples", "250", "--output", str(out)],
        cwd=examples, capture_output=True, text=True, timeout=60,
        env={**os.environ, "PYTHONPATH": str(checkout)},
    )
    assert result.returncode == 0, result.stderr
    assert "Complete!" in result.stdout
    lines = out.read_text().splitlines()
    header = lines[0].split()
    assert "joint_position_deviation_ratio" in header and "timestamp" in header
    assert 240 <= len(lines) - 1 <= 250  # record.py stops near --samples
    column = header.index("timestamp")
    stamps = [float(line.split()[column]) for line in lines[1:]]
    assert all(b - a == pytest.approx(0.008, abs=1e-9) for a, b in itertools.pairwise(stamps))


def test_output_and_input_recipes_are_numbered_apart(robot):
    peer = RawRTDE(robot.rtde_port)
    try:
        assert peer.setup_outputs(["timestamp"], 10).recipe_id == 1
        assert peer.setup_inputs(["input_int_register_30"]).recipe_id == 1
        assert peer.setup_outputs(["actual_q"], 10).recipe_id == 2
        assert peer.setup_inputs(["input_double_register_30"]).recipe_id == 2
        # same-sized input recipes reach their own registers
        peer.send(protocol.Recipe(1, ("input_int_register_30",), ("INT32",)).encode(
            {"input_int_register_30": 7}))
        peer.send(protocol.Recipe(2, ("input_double_register_30",), ("DOUBLE",)).encode(
            {"input_double_register_30": 2.5}))
        assert _wait(lambda: robot.controller.registers.double_in[30] == 2.5)
        assert robot.controller.registers.int_in[30] == 7
    finally:
        peer.close()


def test_input_packages_before_start_are_applied(robot):
    # ur_rtde's RTDEIOInterface sets up inputs and writes without ever sending START
    peer = RawRTDE(robot.rtde_port)
    try:
        reply = peer.setup_inputs(["standard_digital_output_mask", "standard_digital_output"])
        names = ("standard_digital_output_mask", "standard_digital_output")
        recipe = protocol.Recipe(reply.recipe_id, names, reply.types)
        peer.send(recipe.encode({"standard_digital_output_mask": 0b100, "standard_digital_output": 0b100}))
        assert _wait(lambda: robot.controller.digital_outputs[2])
        assert not any(robot.controller.digital_outputs[i] for i in (0, 1, 3))
    finally:
        peer.close()


def test_protocol_version_1_is_accepted(robot):
    peer = RawRTDE(robot.rtde_port)
    try:
        request = protocol.encode_request_protocol_version(1)
        packet = peer.request(request, PacketType.REQUEST_PROTOCOL_VERSION)
        assert protocol.decode_accepted(packet)
    finally:
        peer.close()


def test_idle_connections_never_lock_out_a_new_client(robot):
    idle = [socket.create_connection((HOST, robot.rtde_port)) for _ in range(robot.rtde.max_clients + 4)]
    streamer = RawRTDE(robot.rtde_port)
    try:
        time.sleep(0.2)
        # the newest client is served: its handshake is answered
        fresh = RawRTDE(robot.rtde_port)
        assert fresh.setup_outputs(["timestamp"], 10).recipe_id == 1
        fresh.close()
        assert robot.rtde.evicted >= 4
        # a dashboard and a script port full of idle connections take a stop and a program too
        dash_idle = [socket.create_connection((HOST, robot.dashboard_port)) for _ in range(20)]
        sock, greeting, ask = _dashboard(robot.dashboard_port)
        assert greeting.startswith("Connected")
        assert ask("robotmode") == "Robotmode: RUNNING"
        sock.close()
        script_idle = [socket.create_connection((HOST, robot.secondary_port)) for _ in range(20)]
        with socket.create_connection((HOST, robot.secondary_port)) as s:
            s.sendall(b"def vscbf_stop():\n  stopj(4.0)\nend\n")
        assert _wait(lambda: robot.controller.stop_programs == 1)
        for s in dash_idle + script_idle:
            s.close()
    finally:
        streamer.close()
        for s in idle:
            s.close()


def test_idle_connections_do_not_evict_a_streaming_client(robot):
    streamer = RawRTDE(robot.rtde_port)
    try:
        reply = streamer.setup_outputs(["timestamp"], 125)
        assert streamer.start()
        idle = [socket.create_connection((HOST, robot.rtde_port)) for _ in range(robot.rtde.max_clients + 2)]
        time.sleep(0.3)
        assert streamer.next_packet() is not None  # still streaming
        assert reply.recipe_id == 1
        for s in idle:
            s.close()
    finally:
        streamer.close()


def test_a_client_that_stops_reading_is_dropped_without_a_stale_backlog(robot):
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 * 1024)
    sock.connect((HOST, robot.rtde_port))
    names = [f"output_double_register_{i}" for i in range(48)] + ["timestamp", "actual_q", "actual_qd"]
    sock.sendall(protocol.encode_setup_outputs(names, 500))
    sock.sendall(protocol.encode_start())
    time.sleep(3.0)  # 3 s at 500 Hz of ~450-byte packages would be 0.7 MB
    received, closed = 0, False
    sock.settimeout(2.0)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        data = sock.recv(65536)
        if not data:
            closed = True
            break
        received += len(data)
    sock.close()
    assert closed
    assert received < 400_000
    # and the server goes on serving others
    peer = RawRTDE(robot.rtde_port)
    try:
        assert peer.setup_outputs(["timestamp"], 10).recipe_id == 1
    finally:
        peer.close()


def test_dashboard_line_is_bounded_and_the_connection_closed(robot):
    sock = socket.create_connection((HOST, robot.dashboard_port), timeout=5.0)
    sock.recv(1024)  # greeting
    t0 = time.monotonic()
    chunk = b"x" * 65536
    sent = 0
    try:
        while sent < 20_000_000:
            sock.sendall(chunk)
            sent += len(chunk)
    except OSError:
        pass  # closed by the server once the line was too long
    reply = b""
    try:
        while not reply.endswith(b"\n"):
            data = sock.recv(4096)
            if not data:
                break
            reply += data
    except OSError:
        pass
    sock.close()
    assert reply.startswith(b"could not understand")
    assert sent < 20_000_000  # it did not read on without bound
    assert time.monotonic() - t0 < 10.0


def test_dashboard_cb3_and_e_series_command_sets():
    with _mock(start_running=True, cb3=True) as r:
        sock, _, ask = _dashboard(r.dashboard_port)
        try:
            assert ask("PolyscopeVersion").startswith("URSoftware 3.")
            assert ask("setUserRole operator") == "Setting user role: operator"
            assert ask("getUserRole") == "operator"
            assert ask("is in remote control").startswith("could not understand")
            assert ask("get serial number").isdigit()
            assert ask("get robot model") == "UR3"
        finally:
            sock.close()
    with _mock(start_running=True) as r:
        sock, _, ask = _dashboard(r.dashboard_port)
        try:
            assert ask("setUserRole operator").startswith("could not understand")
            assert ask("is in remote control") == "true"
            assert ask("get loaded program") == "No program loaded"
            assert ask("load /programs/x.urp") == "File not found: /programs/x.urp"
            assert ask("addToLog hello") == "Added log message"
        finally:
            sock.close()
