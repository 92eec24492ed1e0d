"""RTDE wire protocol and the control program's register contract (no sockets)."""

from __future__ import annotations

import math
import struct

import pytest

from drivers.rtde import protocol
from drivers.rtde.control_script import (
    ControlScriptParams,
    RegisterMap,
    render_control_script,
)
from drivers.rtde.protocol import (
    NOT_FOUND,
    ControllerVersion,
    MessageLevel,
    Packet,
    PacketReader,
    PacketType,
    Recipe,
    SetupReply,
)
from vscbf_service.errors import ProtocolError


def _one(data: bytes) -> Packet:
    packets = PacketReader().feed(data)
    assert len(packets) == 1
    return packets[0]


def test_header_is_size_then_type_big_endian():
    data = protocol.encode_request_protocol_version(2)
    assert data == struct.pack(">HBH", 5, ord("V"), 2)
    assert protocol.decode_request_protocol_version(_one(data)) == 2


def test_packet_types_are_the_ascii_letters():
    assert PacketType.REQUEST_PROTOCOL_VERSION == 86
    assert PacketType.GET_URCONTROL_VERSION == 118
    assert PacketType.TEXT_MESSAGE == 77
    assert PacketType.DATA_PACKAGE == 85
    assert PacketType.SETUP_OUTPUTS == 79
    assert PacketType.SETUP_INPUTS == 73
    assert PacketType.START == 83
    assert PacketType.PAUSE == 80


def test_reader_reassembles_packets_split_across_chunks():
    stream = protocol.encode_controller_version(ControllerVersion(5, 11, 0, 1)) + protocol.encode_start()
    reader = PacketReader()
    got = []
    for i in range(len(stream)):
        got += reader.feed(stream[i : i + 1])
    assert [p.type for p in got] == [PacketType.GET_URCONTROL_VERSION, PacketType.START]
    assert protocol.decode_controller_version(got[0]) == ControllerVersion(5, 11, 0, 1)
    assert reader.pending_bytes == 0


def test_reader_refuses_a_size_smaller_than_the_header():
    with pytest.raises(ProtocolError, match="smaller than the 3-byte header"):
        PacketReader().feed(struct.pack(">HB", 1, ord("V")))


def test_controller_version_rate():
    assert ControllerVersion(3, 15, 7, 0).max_frequency_hz == 125.0
    assert ControllerVersion(5, 11, 0, 0).max_frequency_hz == 500.0


def test_setup_outputs_round_trip_and_trailing_comma():
    data = protocol.encode_setup_outputs(["timestamp", "actual_q"], 125.0)
    request = protocol.decode_setup_outputs(_one(data))
    assert request.frequency_hz == 125.0 and request.names == ("timestamp", "actual_q")
    payload = struct.pack(">d", 500.0) + b"timestamp,actual_q,"
    request = protocol.decode_setup_outputs(Packet(PacketType.SETUP_OUTPUTS, payload))
    assert request.names == ("timestamp", "actual_q")


def test_setup_outputs_without_a_frequency_is_malformed():
    with pytest.raises(ProtocolError, match="setup outputs"):
        protocol.decode_setup_outputs(Packet(PacketType.SETUP_OUTPUTS, b"abc"))


def test_setup_names_too_long_are_refused():
    names = ",".join(f"output_int_register_{i % 48}" for i in range(120))
    with pytest.raises(ProtocolError, match="2048"):
        protocol.decode_setup_inputs(Packet(PacketType.SETUP_INPUTS, names.encode()))


def test_setup_reply_round_trip():
    reply = SetupReply(3, ("DOUBLE", "VECTOR6D"))
    data = protocol.encode_setup_reply(PacketType.SETUP_OUTPUTS, reply)
    assert protocol.decode_setup_reply(_one(data)) == reply
    assert reply.accepted
    assert not SetupReply(0, ("DOUBLE", NOT_FOUND)).accepted


def test_text_message_round_trip_and_malformed():
    data = protocol.encode_text_message("hello", "test", MessageLevel.WARNING)
    msg = protocol.decode_text_message(_one(data))
    assert (msg.message, msg.source, msg.level) == ("hello", "test", MessageLevel.WARNING)
    with pytest.raises(ProtocolError, match="text message"):
        protocol.decode_text_message(Packet(PacketType.TEXT_MESSAGE, b"\x09abc"))


def test_accepted_reply_must_be_one_byte():
    assert protocol.decode_accepted(_one(protocol.encode_accepted(PacketType.START, True)))
    with pytest.raises(ProtocolError, match="expected 1"):
        protocol.decode_accepted(Packet(PacketType.START, b""))


@pytest.mark.parametrize(
    ("name", "type_name"),
    [
        ("timestamp", "DOUBLE"),
        ("actual_q", "VECTOR6D"),
        ("actual_TCP_pose", "VECTOR6D"),
        ("actual_tool_accelerometer", "VECTOR3D"),
        ("robot_mode", "INT32"),
        ("joint_mode", "VECTOR6INT32"),
        ("runtime_state", "UINT32"),
        ("safety_status_bits", "UINT32"),
        ("actual_digital_output_bits", "UINT64"),
        ("output_int_register_47", "INT32"),
        ("output_double_register_0", "DOUBLE"),
        ("output_bit_registers32_to_63", "UINT32"),
        ("payload_cog", "VECTOR3D"),
        ("ft_raw_wrench", "VECTOR6D"),
        ("no_such_variable", NOT_FOUND),
    ],
)
def test_output_types_follow_the_controller(name, type_name):
    assert protocol.output_type(name) == type_name


def test_input_types():
    assert protocol.input_type("input_int_register_24") == "INT32"
    assert protocol.input_type("input_double_register_47") == "DOUBLE"
    assert protocol.input_type("tool_digital_output") == "UINT8"
    assert protocol.input_type("input_bit_register_64") == "BOOL"
    assert protocol.input_type("actual_q") == NOT_FOUND


def test_recipe_round_trip_every_type():
    types = tuple(protocol.TYPE_FORMATS)
    names = tuple(f"v{i}" for i in range(len(types)))
    values = {
        "v0": True,
        "v1": 7,
        "v2": 2**32 - 1,
        "v3": 2**64 - 1,
        "v4": -5,
        "v5": 1.5,
        "v6": (1.0, 2.0, 3.0),
        "v7": (0.1, 0.2, 0.3, 0.4, 0.5, 0.6),
        "v8": (-1, 2, -3, 4, -5, 6),
        "v9": (1, 2, 3, 4, 5, 6),
    }
    assert types == ("BOOL", "UINT8", "UINT32", "UINT64", "INT32", "DOUBLE", "VECTOR3D",
                     "VECTOR6D", "VECTOR6INT32", "VECTOR6UINT32")
    recipe = Recipe(4, names, types)
    packet = _one(recipe.encode(values))
    assert packet.type == PacketType.DATA_PACKAGE and packet.payload[0] == 4
    assert recipe.decode(packet) == values


def test_recipe_refuses_wrong_size_and_wrong_id():
    recipe = Recipe(1, ("timestamp",), ("DOUBLE",))
    with pytest.raises(ProtocolError, match="expected 9"):
        recipe.decode(Packet(PacketType.DATA_PACKAGE, b"\x01\x00"))
    other = Recipe(2, ("timestamp",), ("DOUBLE",))
    with pytest.raises(ProtocolError, match="recipe id 2, expected 1"):
        recipe.decode(_one(other.encode({"timestamp": 1.0})))
    with pytest.raises(ProtocolError, match="unusable types"):
        Recipe(1, ("x",), (NOT_FOUND,))


def test_zero_values_have_the_type_shape():
    assert protocol.zero_value("VECTOR6D") == (0.0,) * 6
    assert protocol.zero_value("INT32") == 0
    assert protocol.zero_value("BOOL") is False


# --------------------------------------------------------------------------- control program


def test_register_map_defaults_to_the_external_client_range():
    regs = RegisterMap()
    indices = [int(n.rsplit("_", 1)[1]) for n in (*regs.input_names(), *regs.output_names())]
    assert min(indices) >= 24 and max(indices) <= 47
    assert regs.watchdog_variable == "input_int_register_25"
    with pytest.raises(ValueError):
        RegisterMap(41)


def test_control_script_renders_the_parameters_and_parses_as_urscript():
    from sim.mock_robot.urscript import parse

    params = ControlScriptParams(RegisterMap(30), period_s=0.008, watchdog_min_hz=20.0)
    text = render_control_script(params)
    assert text.startswith("def vscbf_control():")
    assert 'rtde_set_watchdog("input_int_register_31", 20, "stop")' in text
    assert "speedj(qd, accel, 0.008)" in text and "stopj(accel)" in text
    program = parse(text)
    assert program.name == "vscbf_control" and {"seq", "last_seq", "mode"} <= program.globals


def test_control_script_params_validate():
    with pytest.raises(ValueError):
        ControlScriptParams(period_s=0.0)
    with pytest.raises(ValueError):
        ControlScriptParams(watchdog_min_hz=math.inf)
