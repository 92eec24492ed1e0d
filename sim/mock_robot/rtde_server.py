"""The mock controller's RTDE server (port 30004), protocol version 2.

Faithful where clients notice: exactly one reply per request, the controller's
types for every variable (``NOT_FOUND`` for unknown names), ``IN_USE`` for an input
that another client holds, data packages at each output recipe's frequency from the
moment the start reply went out, and several clients at once. A malformed packet
gets an exception text message and closes that client only. A client that stops
reading is dropped once its send buffer (:data:`SEND_BUFFER_BYTES`) is full, as the
real controller does, and never receives a stale backlog. Idle connections cannot lock
out a new client (:class:`~sim.mock_robot.tcp.ThreadedTCPServer`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

from drivers.rtde import protocol
from drivers.rtde.protocol import (
    IN_USE,
    INVALID_RECIPE_ID,
    NOT_FOUND,
    MessageLevel,
    Packet,
    PacketReader,
    PacketType,
    Recipe,
    SetupReply,
    Value,
)
from sim.mock_robot.controller import MockController, Snapshot
from sim.mock_robot.tcp import ThreadedTCPServer
from vscbf_service.errors import ProtocolError

_log = logging.getLogger(__name__)
_SOURCE = "RTDE"
#: the kernel send buffer of a client's connection [bytes] (the kernel doubles it): a
#: client that stops reading is dropped once this much is queued, instead of being
#: handed a backlog of stale packages (loopback autotuning grows it to megabytes)
SEND_BUFFER_BYTES = 128 * 1024


@dataclass
class _OutputRecipe:
    recipe: Recipe
    period_s: float
    next_s: float = 0.0


@dataclass
class _Session:
    sock: socket.socket
    name: str
    send_lock: threading.Lock = field(default_factory=threading.Lock)
    protocol_version: int = 1
    started: bool = False
    closed: bool = False
    outputs: dict[int, _OutputRecipe] = field(default_factory=dict)
    inputs: dict[int, Recipe] = field(default_factory=dict)
    # the controller numbers output and input recipes apart, each from 1
    next_output_id: int = 1
    next_input_id: int = 1

    def send(self, data: bytes) -> None:
        with self.send_lock:
            self.sock.sendall(data)


class RTDEServer(ThreadedTCPServer):
    """RTDE for one :class:`MockController`; call :meth:`publish` after every tick."""

    name = "rtde"

    def __init__(self, controller: MockController, host: str = "127.0.0.1", port: int = 0):
        super().__init__(host, port)
        self.controller = controller
        self._sessions: list[_Session] = []
        self._owners: dict[str, _Session] = {}  # input name -> the session that holds it
        self._lock = threading.Lock()
        self.protocol_errors: list[str] = []
        controller.wanted_outputs = frozenset()

    # ------------------------------------------------------------------ streaming

    @property
    def streaming_clients(self) -> int:
        """How many clients are connected and synchronised (started, not paused)."""
        with self._lock:
            return sum(1 for s in self._sessions if s.started and not s.closed)

    def publish(self, snapshot: Snapshot) -> None:
        """Send a data package to every started recipe that is due at ``snapshot.time_s``."""
        with self._lock:
            sessions = [s for s in self._sessions if s.started and not s.closed]
        for session in sessions:
            for out in list(session.outputs.values()):
                if snapshot.time_s + 1e-9 < out.next_s:
                    continue
                out.next_s += out.period_s
                if out.next_s <= snapshot.time_s:
                    out.next_s = snapshot.time_s + out.period_s
                self._send_data(session, out.recipe, snapshot.values)

    def _send_data(self, session: _Session, recipe: Recipe, values: Mapping[str, Value]) -> None:
        packet = recipe.encode(
            {
                n: values.get(n, protocol.zero_value(t))
                for n, t in zip(recipe.names, recipe.types, strict=True)
            }
        )
        # never blocks the motion loop: what the send buffer cannot take at once means the
        # client stopped reading (a part sent would leave its stream cut mid-package)
        try:
            with session.send_lock:
                sent = session.sock.send(packet, socket.MSG_DONTWAIT)
        except BlockingIOError:
            sent = 0
        except (OSError, ValueError) as error:  # ValueError: closed by its handler meanwhile
            self._drop(session, f"send failed: {error}")
            return
        if sent < len(packet):
            self._drop(session, f"not reading its data (send buffer full: {sent} of {len(packet)} bytes)")

    def busy(self, sock: socket.socket) -> bool:
        """A client that streams is active although it only reads."""
        with self._lock:
            return any(s.sock is sock and s.started and not s.closed for s in self._sessions)

    def drop_clients(self, reason: str = "dropped on request") -> int:
        """Cut every client's connection (a pulled cable, a controller reboot); how many."""
        with self._lock:
            sessions = [s for s in self._sessions if not s.closed]
        for session in sessions:
            self._drop(session, reason)
        return len(sessions)

    def _drop(self, session: _Session, reason: str) -> None:
        if session.closed:
            return
        session.closed = True
        _log.warning("rtde: dropping %s: %s", session.name, reason)
        with contextlib.suppress(OSError):
            session.sock.shutdown(socket.SHUT_RDWR)

    # ------------------------------------------------------------------ one client

    def serve(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        """Answer one client's requests until it leaves."""
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        session = _Session(sock, f"{addr[0]}:{addr[1]}")
        with self._lock:
            self._sessions.append(session)
        reader = PacketReader()
        try:
            while not self.stopping and not session.closed:
                data = self.recv(sock)
                if data is None:
                    continue
                if not data:
                    return
                try:
                    for packet in reader.feed(data):
                        self._handle(session, packet)
                except ProtocolError as error:
                    self._malformed(session, str(error))
                    return
        finally:
            self._release(session)

    def _malformed(self, session: _Session, message: str) -> None:
        _log.warning("rtde: %s sent a malformed packet: %s", session.name, message)
        self.protocol_errors.append(message)
        try:
            session.send(
                protocol.encode_text_message(
                    f"{message}; closing the connection", _SOURCE, MessageLevel.EXCEPTION
                )
            )
            # half-close and drain, so that the message is not lost to a reset
            session.sock.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + 0.2
            while time.monotonic() < deadline and session.sock.recv(65536):
                pass
        except OSError:
            pass
        session.closed = True

    def _release(self, session: _Session) -> None:
        session.closed = True
        with self._lock:
            if session in self._sessions:
                self._sessions.remove(session)
            for name in [n for n, owner in self._owners.items() if owner is session]:
                del self._owners[name]
        self._update_wanted()

    def _update_wanted(self) -> None:
        """Tell the controller which outputs some client's recipe holds."""
        with self._lock:
            sessions = list(self._sessions)
        self.controller.wanted_outputs = frozenset(
            name for s in sessions for out in list(s.outputs.values()) for name in out.recipe.names
        )

    def _handle(self, session: _Session, packet: Packet) -> None:
        kind = packet.type
        if kind != PacketType.DATA_PACKAGE:
            _log.debug("rtde: %s sent %s (%d bytes)", session.name, packet.name, len(packet.payload))
        if kind == PacketType.REQUEST_PROTOCOL_VERSION:
            version = protocol.decode_request_protocol_version(packet)
            accepted = version in (1, protocol.PROTOCOL_VERSION)
            if accepted:
                session.protocol_version = version
            session.send(protocol.encode_accepted(kind, accepted))
        elif kind == PacketType.GET_URCONTROL_VERSION:
            session.send(protocol.encode_controller_version(self.controller.version))
        elif kind == PacketType.SETUP_OUTPUTS:
            session.send(protocol.encode_setup_reply(kind, self._setup_outputs(session, packet)))
        elif kind == PacketType.SETUP_INPUTS:
            session.send(protocol.encode_setup_reply(kind, self._setup_inputs(session, packet)))
        elif kind == PacketType.START:
            self._start(session)
        elif kind == PacketType.PAUSE:
            session.started = False
            session.send(protocol.encode_accepted(kind, True))
        elif kind == PacketType.DATA_PACKAGE:
            recipe = session.inputs.get(protocol.data_recipe_id(packet))
            if recipe is None:
                raise ProtocolError(
                    f"data package for input recipe {protocol.data_recipe_id(packet)},"
                    f" which this client has not set up (known: {sorted(session.inputs) or 'none'})"
                )
            # applied whether or not the client started synchronising: a client that only
            # writes (ur_rtde's RTDEIOInterface) never sends START
            self.controller.write_inputs(recipe.decode(packet))
        elif kind == PacketType.TEXT_MESSAGE:
            msg = protocol.decode_text_message(packet)
            _log.info("rtde: message from %s (%s): %s", session.name, msg.source, msg.message)
        else:
            _log.warning("rtde: %s sent unsupported packet type %s", session.name, packet.name)
            session.send(
                protocol.encode_text_message(
                    f"unsupported RTDE packet type {packet.name!r}", _SOURCE, MessageLevel.ERROR
                )
            )

    def _setup_outputs(self, session: _Session, packet: Packet) -> SetupReply:
        request = protocol.decode_setup_outputs(packet)
        types = tuple(protocol.output_type(n) for n in request.names)
        max_hz = self.controller.version.max_frequency_hz
        ok = (
            NOT_FOUND not in types
            and 0 < request.frequency_hz <= max_hz
            and not session.started
            and session.next_output_id < 256
        )
        if not ok:
            _log.info(
                "rtde: %s output setup refused (%g Hz, not found: %s, started: %s)",
                session.name,
                request.frequency_hz,
                [n for n, t in zip(request.names, types, strict=True) if t == NOT_FOUND],
                session.started,
            )
            return SetupReply(INVALID_RECIPE_ID, types)
        recipe_id = session.next_output_id
        session.next_output_id += 1
        session.outputs[recipe_id] = _OutputRecipe(
            Recipe(recipe_id, request.names, types), 1.0 / request.frequency_hz
        )
        self._update_wanted()
        return SetupReply(recipe_id, types)

    def _setup_inputs(self, session: _Session, packet: Packet) -> SetupReply:
        names = protocol.decode_setup_inputs(packet)
        with self._lock:
            types = tuple(
                IN_USE
                if protocol.input_type(n) != NOT_FOUND and self._owners.get(n, session) is not session
                else protocol.input_type(n)
                for n in names
            )
            if NOT_FOUND in types or IN_USE in types or session.started or session.next_input_id >= 256:
                return SetupReply(INVALID_RECIPE_ID, types)
            for name in names:
                self._owners[name] = session
        recipe_id = session.next_input_id
        session.next_input_id += 1
        session.inputs[recipe_id] = Recipe(recipe_id, names, types)
        return SetupReply(recipe_id, types)

    def _start(self, session: _Session) -> None:
        accepted = bool(session.outputs or session.inputs)
        with session.send_lock:
            # the reply goes out before any data package: streaming starts after it
            session.sock.sendall(protocol.encode_accepted(PacketType.START, accepted))
            if accepted:
                for out in session.outputs.values():
                    out.next_s = -math.inf  # the first tick sends; the period counts from it
                session.started = True
