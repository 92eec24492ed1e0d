"""UR RTDE wire protocol, version 2 (port 30004): framing, packets, data types.

Every packet is ``>HB`` (uint16 size including the 3 header bytes, uint8 type)
followed by a payload, big-endian throughout. This module holds no socket: it turns
bytes into typed packets and back, for the client (``drivers.rtde.client``) and the
mock controller (``sim.mock_robot``) alike. Anything that the protocol does not
allow raises :class:`~vscbf_service.errors.ProtocolError` with the packet named.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum

from vscbf_service.errors import ProtocolError

PROTOCOL_VERSION = 2
HEADER = struct.Struct(">HB")
HEADER_SIZE = HEADER.size
MAX_PACKET_SIZE = 0xFFFF
#: the controller's limit on a setup request's comma-separated name list [bytes]
MAX_NAMES_BYTES = 2048
#: the recipe id that a refused setup comes back with
INVALID_RECIPE_ID = 0

NOT_FOUND = "NOT_FOUND"
IN_USE = "IN_USE"


class PacketType(IntEnum):
    """RTDE packet types (the ASCII letter of each)."""

    REQUEST_PROTOCOL_VERSION = ord("V")  # 86
    GET_URCONTROL_VERSION = ord("v")  # 118
    TEXT_MESSAGE = ord("M")  # 77
    DATA_PACKAGE = ord("U")  # 85
    SETUP_OUTPUTS = ord("O")  # 79
    SETUP_INPUTS = ord("I")  # 73
    START = ord("S")  # 83
    PAUSE = ord("P")  # 80


class MessageLevel(IntEnum):
    """Text message severity."""

    EXCEPTION = 0
    ERROR = 1
    WARNING = 2
    INFO = 3


#: struct format (without byte order) of each RTDE data type
TYPE_FORMATS: Mapping[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
#: how many scalars each type carries
TYPE_LENGTHS: Mapping[str, int] = {
    name: int(fmt[:-1]) if len(fmt) > 1 else 1 for name, fmt in TYPE_FORMATS.items()
}

Value = bool | int | float | tuple[float, ...] | tuple[int, ...]


def _table(pairs: Iterable[tuple[str, Iterable[str]]]) -> dict[str, str]:
    return {name: type_name for type_name, names in pairs for name in names}


_N_REGISTERS = 48

#: the controller's output variables and their types (FACTS.md, UR's RTDE guide)
OUTPUT_TYPES: Mapping[str, str] = _table(
    [
        (
            "DOUBLE",
            [
                "timestamp",
                "speed_scaling",
                "target_speed_fraction",
                "actual_execution_time",
                "actual_momentum",
                "actual_main_voltage",
                "actual_robot_voltage",
                "actual_robot_current",
                "standard_analog_input0",
                "standard_analog_input1",
                "standard_analog_output0",
                "standard_analog_output1",
                "tool_analog_input0",
                "tool_analog_input1",
                "tool_output_current",
                "tool_temperature",
                "io_current",
                "payload",
                "target_execution_time",
                "actual_robot_energy_consumed",
                "actual_robot_braking_energy_dissipated",
                "euromap67_24V_voltage",
                "euromap67_24V_current",
                "tcp_force_scalar",
                "joint_position_deviation_ratio",
                "collision_detection_ratio",
                *(f"output_double_register_{i}" for i in range(_N_REGISTERS)),
            ],
        ),
        (
            "VECTOR6D",
            [
                "target_q",
                "target_qd",
                "target_qdd",
                "target_current",
                "target_moment",
                "actual_q",
                "actual_qd",
                "actual_current",
                "joint_control_output",
                "actual_TCP_pose",
                "actual_TCP_speed",
                "actual_TCP_force",
                "target_TCP_pose",
                "target_TCP_speed",
                "joint_temperatures",
                "actual_joint_voltage",
                "ft_raw_wrench",
                "payload_inertia",
                "tcp_offset",
                "actual_current_window",
                "actual_current_as_torque",
                "actual_TCP_acceleration",
                "target_TCP_acceleration",
                "wrench_calc_from_currents",
                "target_base_acceleration",
                "target_base_wrench",
            ],
        ),
        (
            "VECTOR3D",
            [
                "actual_tool_accelerometer",
                "payload_cog",
                "elbow_position",
                "elbow_velocity",
                "target_gravity",
            ],
        ),
        (
            "INT32",
            [
                "robot_mode",
                "safety_mode",
                "safety_status",
                "tool_output_voltage",
                "encoder0_raw",
                "encoder1_raw",
                "time_scale_source",
                *(f"output_int_register_{i}" for i in range(_N_REGISTERS)),
            ],
        ),
        ("VECTOR6INT32", ["joint_mode"]),
        (
            "UINT32",
            [
                "runtime_state",
                "robot_status_bits",
                "safety_status_bits",
                "analog_io_types",
                "tool_mode",
                "tool_analog_input_types",
                "script_control_line",
                "euromap67_input_bits",
                "euromap67_output_bits",
                "output_bit_registers0_to_31",
                "output_bit_registers32_to_63",
            ],
        ),
        (
            "UINT64",
            [
                "actual_digital_input_bits",
                "actual_digital_output_bits",
                "actual_configurable_digital_input_bits",
                "actual_configurable_digital_output_bits",
                "control_step",
            ],
        ),
        ("UINT8", ["tool_output_mode", "tool_digital_output0_mode", "tool_digital_output1_mode"]),
        ("BOOL", [f"output_bit_register_{i}" for i in range(64, 128)]),
    ]
)

#: the controller's input variables (what a client may write) and their types
INPUT_TYPES: Mapping[str, str] = _table(
    [
        ("INT32", [f"input_int_register_{i}" for i in range(_N_REGISTERS)]),
        (
            "DOUBLE",
            [
                "speed_slider_fraction",
                "standard_analog_output_0",
                "standard_analog_output_1",
                *(f"input_double_register_{i}" for i in range(_N_REGISTERS)),
            ],
        ),
        (
            "UINT32",
            ["speed_slider_mask", "input_bit_registers0_to_31", "input_bit_registers32_to_63"],
        ),
        (
            "UINT8",
            [
                "standard_digital_output_mask",
                "standard_digital_output",
                "configurable_digital_output_mask",
                "configurable_digital_output",
                "tool_digital_output_mask",
                "tool_digital_output",
                "standard_analog_output_mask",
                "standard_analog_output_type",
            ],
        ),
        ("VECTOR6D", ["external_force_torque"]),
        ("BOOL", [f"input_bit_register_{i}" for i in range(64, 128)]),
    ]
)


def output_type(name: str) -> str:
    """Return an output variable's type (inputs can be read back too), or ``NOT_FOUND``."""
    return OUTPUT_TYPES.get(name) or INPUT_TYPES.get(name) or NOT_FOUND


def input_type(name: str) -> str:
    """Return an input variable's type, or ``NOT_FOUND``."""
    return INPUT_TYPES.get(name, NOT_FOUND)


def zero_value(type_name: str) -> Value:
    """Return the zero of a type: what the controller sends for what it does not model."""
    n = TYPE_LENGTHS[type_name]
    if type_name == "BOOL":
        return False
    if type_name.endswith("D"):
        return (0.0,) * n if n > 1 else 0.0
    return (0,) * n if n > 1 else 0


# --------------------------------------------------------------------------- framing


def encode_packet(packet_type: int, payload: bytes = b"") -> bytes:
    """One framed packet."""
    size = HEADER_SIZE + len(payload)
    if size > MAX_PACKET_SIZE:
        raise ProtocolError(f"RTDE packet {chr(packet_type)!r} too large: {size} bytes")
    return HEADER.pack(size, packet_type) + payload


@dataclass(frozen=True)
class Packet:
    """One received packet: its type byte and its payload (without the header)."""

    type: int
    payload: bytes

    @property
    def name(self) -> str:
        """The packet type's letter, for messages."""
        return chr(self.type) if 32 <= self.type < 127 else f"0x{self.type:02x}"


class PacketReader:
    """Cut a byte stream into packets. Feed it what ``recv`` returned."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        """Append ``data``; return every complete packet. Raise ProtocolError on bad framing."""
        self._buffer += data
        packets = []
        while len(self._buffer) >= HEADER_SIZE:
            size, packet_type = HEADER.unpack_from(self._buffer)
            if size < HEADER_SIZE:
                raise ProtocolError(
                    f"malformed RTDE header: size {size} is smaller than the {HEADER_SIZE}-byte"
                    f" header (type byte 0x{packet_type:02x})"
                )
            if len(self._buffer) < size:
                break
            packets.append(Packet(packet_type, bytes(self._buffer[HEADER_SIZE:size])))
            del self._buffer[:size]
        return packets

    @property
    def pending_bytes(self) -> int:
        """Bytes received but not yet a whole packet."""
        return len(self._buffer)


def _expect_size(packet: Packet, what: str, size: int) -> None:
    if len(packet.payload) != size:
        raise ProtocolError(
            f"malformed RTDE {what} ({packet.name}): payload is {len(packet.payload)} bytes, expected {size}"
        )


def _decode_names(raw: bytes, what: str) -> list[str]:
    if len(raw) > MAX_NAMES_BYTES:
        raise ProtocolError(f"RTDE {what}: name list is {len(raw)} bytes, limit {MAX_NAMES_BYTES}")
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as error:
        raise ProtocolError(f"malformed RTDE {what}: name list is not ASCII") from error
    names = text.split(",")
    if names and names[-1] == "":  # clients may send a trailing comma
        names.pop()
    if not names or any(not name.strip() for name in names):
        raise ProtocolError(f"malformed RTDE {what}: empty variable name in {text!r}")
    return [name.strip() for name in names]


# --------------------------------------------------------------------------- packets


def encode_request_protocol_version(version: int = PROTOCOL_VERSION) -> bytes:
    """V request: the protocol version the client wants."""
    return encode_packet(PacketType.REQUEST_PROTOCOL_VERSION, struct.pack(">H", version))


def decode_request_protocol_version(packet: Packet) -> int:
    """V request → the version asked for."""
    _expect_size(packet, "protocol version request", 2)
    return int(struct.unpack(">H", packet.payload)[0])


def encode_accepted(packet_type: int, accepted: bool) -> bytes:
    """Encode the uint8 'accepted' reply to V, S and P."""
    return encode_packet(packet_type, struct.pack(">B", 1 if accepted else 0))


def decode_accepted(packet: Packet) -> bool:
    """Decode a V, S or P reply → accepted."""
    _expect_size(packet, "reply", 1)
    return packet.payload[0] != 0


@dataclass(frozen=True)
class ControllerVersion:
    """The controller's software version (v reply)."""

    major: int
    minor: int
    bugfix: int
    build: int

    @property
    def is_cb3(self) -> bool:
        """CB3 controllers are software 3.x and stream at 125 Hz."""
        return self.major <= 3

    @property
    def max_frequency_hz(self) -> float:
        """The controller's RTDE rate [Hz]: 125 on CB3, 500 on e-Series."""
        return 125.0 if self.is_cb3 else 500.0

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.bugfix}.{self.build}"


def encode_controller_version_request() -> bytes:
    """V request (empty)."""
    return encode_packet(PacketType.GET_URCONTROL_VERSION)


def encode_controller_version(version: ControllerVersion) -> bytes:
    """V reply."""
    payload = struct.pack(">IIII", version.major, version.minor, version.bugfix, version.build)
    return encode_packet(PacketType.GET_URCONTROL_VERSION, payload)


def decode_controller_version(packet: Packet) -> ControllerVersion:
    """V reply → version."""
    _expect_size(packet, "controller version", 16)
    return ControllerVersion(*struct.unpack(">IIII", packet.payload))


@dataclass(frozen=True)
class SetupOutputsRequest:
    """O request: stream ``names`` at ``frequency_hz`` [Hz]."""

    frequency_hz: float
    names: tuple[str, ...]


def encode_setup_outputs(names: Sequence[str], frequency_hz: float) -> bytes:
    """O request."""
    payload = struct.pack(">d", frequency_hz) + ",".join(names).encode("ascii")
    return encode_packet(PacketType.SETUP_OUTPUTS, payload)


def decode_setup_outputs(packet: Packet) -> SetupOutputsRequest:
    """O request → frequency and names."""
    if len(packet.payload) < 8:
        raise ProtocolError(
            f"malformed RTDE setup outputs (O): {len(packet.payload)} bytes, need a frequency"
            " (8 bytes) and names"
        )
    (frequency,) = struct.unpack_from(">d", packet.payload)
    return SetupOutputsRequest(frequency, tuple(_decode_names(packet.payload[8:], "setup outputs")))


def encode_setup_inputs(names: Sequence[str]) -> bytes:
    """I request."""
    return encode_packet(PacketType.SETUP_INPUTS, ",".join(names).encode("ascii"))


def decode_setup_inputs(packet: Packet) -> tuple[str, ...]:
    """I request → names."""
    return tuple(_decode_names(packet.payload, "setup inputs"))


@dataclass(frozen=True)
class SetupReply:
    """O or I reply: the recipe id (0 when refused) and one type per name."""

    recipe_id: int
    types: tuple[str, ...]

    @property
    def accepted(self) -> bool:
        """Every name was known and free."""
        return self.recipe_id != INVALID_RECIPE_ID and all(t in TYPE_FORMATS for t in self.types)


def encode_setup_reply(packet_type: int, reply: SetupReply) -> bytes:
    """O or I reply."""
    payload = struct.pack(">B", reply.recipe_id) + ",".join(reply.types).encode("ascii")
    return encode_packet(packet_type, payload)


def decode_setup_reply(packet: Packet) -> SetupReply:
    """O or I reply → recipe id and types."""
    if len(packet.payload) < 1:
        raise ProtocolError(f"malformed RTDE setup reply ({packet.name}): empty payload")
    try:
        types = packet.payload[1:].decode("ascii").split(",")
    except UnicodeDecodeError as error:
        raise ProtocolError(f"malformed RTDE setup reply ({packet.name}): not ASCII") from error
    return SetupReply(packet.payload[0], tuple(types))


def encode_start() -> bytes:
    """S request."""
    return encode_packet(PacketType.START)


def encode_pause() -> bytes:
    """P request."""
    return encode_packet(PacketType.PAUSE)


@dataclass(frozen=True)
class TextMessage:
    """M packet: a message, its source and its level."""

    message: str
    source: str
    level: MessageLevel


def encode_text_message(message: str, source: str, level: MessageLevel) -> bytes:
    """M packet (protocol version 2)."""
    msg = message.encode("utf-8")[:255]
    src = source.encode("utf-8")[:255]
    payload = bytes([len(msg)]) + msg + bytes([len(src)]) + src + bytes([int(level)])
    return encode_packet(PacketType.TEXT_MESSAGE, payload)


def decode_text_message(packet: Packet) -> TextMessage:
    """M packet → message."""
    data = packet.payload
    try:
        n = data[0]
        message = data[1 : 1 + n]
        m = data[1 + n]
        source = data[2 + n : 2 + n + m]
        level = data[2 + n + m]
        if len(message) != n or len(source) != m or len(data) != 3 + n + m:
            raise IndexError
    except IndexError as error:
        raise ProtocolError(f"malformed RTDE text message: {len(data)} bytes") from error
    try:
        level_enum = MessageLevel(level)
    except ValueError as error:
        raise ProtocolError(f"malformed RTDE text message: level {level} not in 0..3") from error
    return TextMessage(message.decode("utf-8", "replace"), source.decode("utf-8", "replace"), level_enum)


# --------------------------------------------------------------------------- recipes


@dataclass(frozen=True)
class Recipe:
    """A negotiated recipe: names, types and the struct that packs their values."""

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]

    def __post_init__(self) -> None:
        if len(self.names) != len(self.types):
            raise ProtocolError(
                f"recipe {self.recipe_id}: {len(self.names)} names but {len(self.types)} types"
            )
        unknown = [f"{n}: {t}" for n, t in zip(self.names, self.types, strict=True) if t not in TYPE_FORMATS]
        if unknown:
            raise ProtocolError(f"recipe {self.recipe_id} has unusable types: {', '.join(unknown)}")
        if not 0 < self.recipe_id < 256:
            raise ProtocolError(f"recipe id {self.recipe_id} is not in 1..255")

    @property
    def struct(self) -> struct.Struct:
        """``>B`` (recipe id) followed by every value's format."""
        return _recipe_struct(self.types)

    def encode(self, values: Mapping[str, Value]) -> bytes:
        """Encode a U packet with ``values`` in recipe order; a missing name is an error."""
        flat: list[Value] = [self.recipe_id]
        for name, type_name in zip(self.names, self.types, strict=True):
            try:
                value = values[name]
            except KeyError as error:
                raise ProtocolError(f"recipe {self.recipe_id}: no value for {name!r}") from error
            if TYPE_LENGTHS[type_name] > 1:
                assert isinstance(value, tuple | list)
                flat.extend(value)
            else:
                flat.append(value)
        try:
            return encode_packet(PacketType.DATA_PACKAGE, self.struct.pack(*flat))
        except struct.error as error:
            raise ProtocolError(f"recipe {self.recipe_id}: cannot pack values: {error}") from error

    def decode(self, packet: Packet) -> dict[str, Value]:
        """Decode a U packet of this recipe → name → value (vectors as tuples)."""
        if len(packet.payload) != self.struct.size:
            raise ProtocolError(
                f"malformed RTDE data package for recipe {self.recipe_id}: "
                f"{len(packet.payload)} bytes, expected {self.struct.size}"
            )
        flat = self.struct.unpack(packet.payload)
        if flat[0] != self.recipe_id:
            raise ProtocolError(f"RTDE data package has recipe id {flat[0]}, expected {self.recipe_id}")
        result: dict[str, Value] = {}
        i = 1
        for name, type_name in zip(self.names, self.types, strict=True):
            n = TYPE_LENGTHS[type_name]
            result[name] = tuple(flat[i : i + n]) if n > 1 else flat[i]
            i += n
        return result


_STRUCT_CACHE: dict[tuple[str, ...], struct.Struct] = {}


def _recipe_struct(types: tuple[str, ...]) -> struct.Struct:
    cached = _STRUCT_CACHE.get(types)
    if cached is None:
        cached = struct.Struct(">B" + "".join(TYPE_FORMATS[t] for t in types))
        _STRUCT_CACHE[types] = cached
    return cached


def data_recipe_id(packet: Packet) -> int:
    """Return the recipe id of a U packet."""
    if not packet.payload:
        raise ProtocolError("malformed RTDE data package: no recipe id")
    return packet.payload[0]
