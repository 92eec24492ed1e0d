"""Property-based tests (hypothesis) of the RTDE codec and of every parser on arbitrary bytes.

The codec: whatever values a recipe of whatever types carries come back equal, however
the byte stream is cut. The parsers (the packet reader, every decoder, the mock's RTDE
server, the project's RTDE client, the mock's dashboard and URScript parser): on any
input, either a result or the protocol's own error, never another exception and never
a hang.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.robot import RobotConnectionError
from drivers.rtde import protocol
from drivers.rtde.client import RTDEClient, RTDEClientConfig
from drivers.rtde.protocol import TYPE_FORMATS, TYPE_LENGTHS, Packet, PacketReader, PacketType, Recipe
from sim.mock_robot.controller import MockController
from sim.mock_robot.dashboard import DashboardServer
from sim.mock_robot.kinematic import KinematicBackend
from sim.mock_robot.rtde_server import RTDEServer, _Session
from sim.mock_robot.urscript import URScriptSyntaxError, parse
from vscbf_service.errors import ProtocolError

_INT_RANGES = {"B": (0, 2**8 - 1), "I": (0, 2**32 - 1), "Q": (0, 2**64 - 1), "i": (-(2**31), 2**31 - 1)}


def _scalar(fmt: str) -> st.SearchStrategy[object]:
    if fmt == "?":
        return st.booleans()
    if fmt == "d":
        return st.floats(allow_nan=False, width=64)
    lo, hi = _INT_RANGES[fmt]
    return st.integers(lo, hi)


@st.composite
def _recipe_and_values(draw: st.DrawFn) -> tuple[Recipe, dict[str, object]]:
    types = draw(st.lists(st.sampled_from(sorted(TYPE_FORMATS)), min_size=1, max_size=12))
    names = tuple(f"v{i}" for i in range(len(types)))
    recipe = Recipe(draw(st.integers(1, 255)), names, tuple(types))
    values: dict[str, object] = {}
    for name, type_name in zip(names, types, strict=True):
        fmt = TYPE_FORMATS[type_name][-1]
        n = TYPE_LENGTHS[type_name]
        values[name] = (tuple(draw(st.lists(_scalar(fmt), min_size=n, max_size=n))) if n > 1
                        else draw(_scalar(fmt)))
    return recipe, values


@given(_recipe_and_values(), st.lists(st.integers(1, 64), max_size=8))
def test_data_package_round_trip_however_the_stream_is_cut(recipe_values, cuts):
    recipe, values = recipe_values
    data = recipe.encode(values) * 2
    reader, packets, pos = PacketReader(), [], 0
    for cut in cuts:
        packets += reader.feed(data[pos : pos + cut])
        pos += cut
    packets += reader.feed(data[pos:])
    assert len(packets) == 2 and reader.pending_bytes == 0
    for packet in packets:
        assert packet.type == PacketType.DATA_PACKAGE
        assert recipe.decode(packet) == values


@given(st.lists(st.from_regex(r"[a-z_0-9]{1,24}", fullmatch=True), min_size=1, max_size=40),
       st.floats(0.1, 500.0))
def test_setup_requests_round_trip(names, hz):
    reader = PacketReader()
    (out,) = reader.feed(protocol.encode_setup_outputs(names, hz))
    request = protocol.decode_setup_outputs(out)
    assert list(request.names) == names and request.frequency_hz == hz
    (inp,) = reader.feed(protocol.encode_setup_inputs(names))
    assert list(protocol.decode_setup_inputs(inp)) == names


@given(st.text(max_size=200).filter(lambda t: len(t.encode()) <= 255),
       st.text(max_size=50).filter(lambda t: len(t.encode()) <= 255),
       st.sampled_from(list(protocol.MessageLevel)))
def test_text_message_round_trip(message, source, level):
    (packet,) = PacketReader().feed(protocol.encode_text_message(message, source, level))
    decoded = protocol.decode_text_message(packet)
    assert (decoded.message, decoded.source, decoded.level) == (message, source, level)


_DECODERS = (
    protocol.decode_request_protocol_version,
    protocol.decode_accepted,
    protocol.decode_controller_version,
    protocol.decode_setup_outputs,
    protocol.decode_setup_inputs,
    protocol.decode_setup_reply,
    protocol.decode_text_message,
    protocol.data_recipe_id,
)


@given(st.binary(max_size=600), st.lists(st.integers(1, 50), max_size=6))
def test_packet_reader_and_every_decoder_on_arbitrary_bytes(data, cuts):
    reader, packets, pos = PacketReader(), [], 0
    try:
        for cut in [*cuts, len(data)]:
            packets += reader.feed(data[pos : pos + cut])
            pos += cut
    except ProtocolError:
        return
    assert sum(len(p.payload) + 3 for p in packets) + reader.pending_bytes == len(data)
    recipe = Recipe(1, ("a", "b"), ("VECTOR6D", "INT32"))
    for packet in packets:
        for decode in (*_DECODERS, recipe.decode):
            with contextlib.suppress(ProtocolError):
                decode(packet)


@given(st.integers(0, 255), st.binary(max_size=400))
def test_every_decoder_on_an_arbitrary_payload_of_every_type(packet_type, payload):
    packet = Packet(packet_type, payload)
    for decode in _DECODERS:
        with contextlib.suppress(ProtocolError):
            decode(packet)


# --------------------------------------------------------------------------- the mock's parsers


@pytest.fixture(scope="module")
def server():
    controller = MockController(KinematicBackend(), start_running=True)
    return RTDEServer(controller)


@settings(max_examples=200, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=800))
def test_the_mock_rtde_server_on_arbitrary_bytes(server, data):
    a, b = socket.socketpair()
    a.setblocking(False)
    try:
        session = _Session(a, "fuzz")
        try:
            for packet in PacketReader().feed(data):
                server._handle(session, packet)
        except ProtocolError:
            pass  # the server answers it with an exception message and closes that client
    finally:
        server._release(session)
        a.close()
        b.close()


@settings(max_examples=300)
@given(st.text(max_size=200))
def test_the_mock_dashboard_answers_any_line(text):
    controller = MockController(KinematicBackend(), start_running=True)
    reply = DashboardServer(controller).answer(text)
    assert isinstance(reply, str) and "\n" not in reply and "\r" not in reply


_URSCRIPT_ALPHABET = list("defn ():=+-*/%[]p,.0123456789abcxyz_\n\"'#<>!endwhileifthread")


@settings(max_examples=300)
@given(st.text(alphabet=st.sampled_from(_URSCRIPT_ALPHABET), max_size=200))
def test_the_urscript_parser_on_arbitrary_text(text):
    with contextlib.suppress(URScriptSyntaxError):
        parse(text)


# --------------------------------------------------------------------------- the client's parser


class _Garbage:
    """A server that answers every connection with the same bytes, then holds it open."""

    def __init__(self) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.1)
        self.port = self.listener.getsockname()[1]
        self.data = b""
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        held = []
        while not self.stop.is_set():
            try:
                sock, _ = self.listener.accept()
            except TimeoutError:
                continue
            with contextlib.suppress(OSError):
                sock.sendall(self.data)
            held.append(sock)
            held = held[-4:]
        for s in held:
            s.close()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.listener.close()


@pytest.fixture(scope="module")
def garbage():
    g = _Garbage()
    yield g
    g.close()


def _valid_prefix() -> bytes:
    """The replies up to the setup of a good handshake, so that fuzzing reaches further."""
    return (protocol.encode_accepted(PacketType.REQUEST_PROTOCOL_VERSION, True)
            + protocol.encode_controller_version(protocol.ControllerVersion(5, 11, 0, 1)))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.booleans(), st.binary(max_size=300))
def test_the_rtde_client_on_arbitrary_replies(garbage, prefixed, data):
    garbage.data = (_valid_prefix() if prefixed else b"") + data
    client = RTDEClient(RTDEClientConfig(port=garbage.port, connect_timeout_s=0.2, upload_program=False))
    t0 = time.monotonic()
    try:
        client.connect()
    except (RobotConnectionError, ProtocolError):
        pass
    finally:
        client.close()
    assert time.monotonic() - t0 < 5.0  # bounded: no hang


def test_a_float_that_is_nan_survives_the_codec_as_nan():
    recipe = Recipe(3, ("x",), ("DOUBLE",))
    (packet,) = PacketReader().feed(recipe.encode({"x": math.nan}))
    assert math.isnan(recipe.decode(packet)["x"])
    assert struct.unpack(">Bd", packet.payload)[0] == 3
