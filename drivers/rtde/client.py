"""A standard-library RTDE client that reads a UR3 and drives it with speedj.

:class:`RTDEClient` negotiates RTDE protocol version 2 on port 30004, streams the
state at the controller's rate (125 Hz CB3, 500 Hz e-Series, or a configured rate)
in its own thread, and writes commands into the input registers that the control
program (``drivers.rtde.control_script``) carries out. It notices a stalled or closed
connection within two periods plus ``stall_margin_s``, keeps the cause in
:attr:`RTDEClient.connection_error`, and reconnects when :meth:`RTDEClient.connect`
is called again.
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from drivers.robot import (
    CommandLimits,
    CommandRefusedError,
    RobotInterface,
    RobotState,
    RuntimeState,
    check_decel,
)
from drivers.rtde import protocol
from drivers.rtde.control_script import (
    Command,
    ControlScriptParams,
    RegisterMap,
    render_control_script,
)
from drivers.rtde.protocol import (
    IN_USE,
    NOT_FOUND,
    ControllerVersion,
    Packet,
    PacketReader,
    PacketType,
    Recipe,
)
from drivers.rtde.secondary import SECONDARY_PORT, send_script
from vscbf_service.errors import ConfigError, ProtocolError, RobotConnectionError

if TYPE_CHECKING:  # the configuration (numpy) is not needed at run time
    from vscbf_service.config import VscbfConfig

RTDE_PORT = 30004
#: the name of the program :meth:`RTDEClient.stop_out_of_band` sends
STOP_PROGRAM_NAME = "vscbf_stop"
_log = logging.getLogger(__name__)
_INT32_MAX = 2**31 - 1

#: the state variables the client reads, besides the program's output registers
STATE_OUTPUTS: tuple[str, ...] = (
    "timestamp",
    "actual_q",
    "actual_qd",
    "actual_TCP_pose",
    "target_q",
    "robot_mode",
    "safety_mode",
    "safety_status_bits",
    "runtime_state",
    "speed_scaling",
)


class RTDEInUseError(RobotConnectionError):
    """An input register that the client needs is taken by another client or a fieldbus."""

    def __init__(self, names: list[str], registers: RegisterMap):
        self.names = names
        hint = (
            "set the RTDE register base (rtde.register_base) to 24 to use the external-client"
            " range 24–47, which fieldbuses do not use"
            if registers.base < 24
            else f"another RTDE client (e.g. ur_rtde with upper-range registers, or a URCap)"
            f" holds registers {registers.base}–{registers.base + 7}; stop it, or set"
            " rtde.register_base to 0 if no fieldbus uses registers 0–7"
        )
        super().__init__(f"RTDE inputs already in use: {', '.join(names)}; {hint}")


@dataclass(frozen=True)
class RTDEClientConfig:
    """Where the robot is and how to talk to it.

    ``frequency_hz`` None takes the controller's rate [Hz]; ``stall_margin_s`` is added
    to two periods to decide that the stream stalled [s]; ``connect_timeout_s`` bounds
    every handshake step [s]; ``program_timeout_s`` bounds the wait for the control
    program to report ready [s]; ``keepalive_s`` is the longest gap between two input
    packages, which feed the program's watchdog [s]. ``speedj_acceleration_rad_s2``
    [rad/s²] and ``speedj_time_s`` [s] are the ``a`` and ``t`` that the service passes
    to every :meth:`RTDEClient.speedj` (carried here from ``[rtde]``; the client itself
    does not use them).
    """

    host: str = "127.0.0.1"
    port: int = RTDE_PORT
    secondary_port: int = SECONDARY_PORT
    frequency_hz: float | None = None
    registers: RegisterMap = field(default_factory=RegisterMap)
    stall_margin_s: float = 0.1
    connect_timeout_s: float = 2.0
    program_timeout_s: float = 2.0
    upload_program: bool = True
    watchdog_min_hz: float = 10.0
    keepalive_s: float = 0.02
    gripper_output: int = 0
    speedj_acceleration_rad_s2: float = 1.4
    speedj_time_s: float = 0.1

    def __post_init__(self) -> None:
        if not (self.speedj_acceleration_rad_s2 > 0 and self.speedj_time_s > 0):
            raise ValueError(
                "speedj_acceleration_rad_s2 and speedj_time_s must be > 0, got"
                f" {self.speedj_acceleration_rad_s2} and {self.speedj_time_s}"
            )
        if self.frequency_hz is not None and not 0 < self.frequency_hz <= 500:
            raise ValueError(f"frequency_hz must be in (0, 500], got {self.frequency_hz}")
        if not self.stall_margin_s >= 0:
            raise ValueError(f"stall_margin_s must be >= 0, got {self.stall_margin_s}")
        if not 0 < self.keepalive_s < 1 / self.watchdog_min_hz:
            raise ValueError(
                f"keepalive_s ({self.keepalive_s}) must be shorter than the watchdog period"
                f" (1/{self.watchdog_min_hz} s)"
            )


class _Connection:
    """One live RTDE session: socket, recipes and the reader thread's buffers."""

    def __init__(self, sock: socket.socket, output: Recipe, inputs: Recipe, period_s: float):
        self.sock = sock
        self.output = output
        self.inputs = inputs
        self.period_s = period_s
        self.reader = PacketReader()
        self.send_lock = threading.Lock()
        self.stop = threading.Event()
        self.thread: threading.Thread | None = None


class RTDEClient(RobotInterface):
    """A UR controller over RTDE, commanded through the project's control program."""

    def __init__(self, config: RTDEClientConfig | None = None, limits: CommandLimits | None = None):
        super().__init__(limits)
        self.config = config if config is not None else RTDEClientConfig()
        self.controller_version: ControllerVersion | None = None
        self.frequency_hz: float | None = None
        self._conn: _Connection | None = None
        self._lock = threading.Lock()
        self._state: RobotState | None = None
        #: the last 0.5 s of states at 500 Hz (for :meth:`state_at`)
        self._history: deque[RobotState] = deque(maxlen=256)
        self._state_event = threading.Condition(self._lock)
        self._error: RobotConnectionError | None = None
        self._seq = 0
        self._inputs: dict[str, Any] = {}
        self._gripper_closed = False
        self._last_send_s = 0.0
        self.packages_received = 0

    @classmethod
    def from_config(cls, cfg: VscbfConfig) -> RTDEClient:
        """Build a client from the ``[rtde]`` section, limited to ``robot.operating_speed_limits_rad_s``.

        The command limits are the operating speed limits [rad/s] with the default
        acceleration and time limits; ``rtde.speedj_acceleration_rad_s2`` and
        ``rtde.speedj_time_s``, the values that the service passes to every
        :meth:`speedj`, are checked against them here, so that a configuration whose
        commands would all be refused fails now and names its key. Raises
        :class:`~vscbf_service.errors.ConfigError`.
        """
        r = cfg.rtde
        limits = CommandLimits(speed_limits_rad_s=tuple(cfg.robot.operating_speed_limits_rad_s))
        if r.speedj_acceleration_rad_s2 > limits.max_accel_rad_s2:
            raise ConfigError(
                f"{r.speedj_acceleration_rad_s2} exceeds the command limit {limits.max_accel_rad_s2} rad/s²",
                key="rtde.speedj_acceleration_rad_s2",
            )
        if r.speedj_time_s > limits.max_time_s:
            raise ConfigError(
                f"{r.speedj_time_s} exceeds the command limit {limits.max_time_s} s", key="rtde.speedj_time_s"
            )
        loop_period_s = 1.0 / cfg.loop.rate_hz
        if r.speedj_time_s < loop_period_s:
            raise ConfigError(
                f"{r.speedj_time_s} s is shorter than the loop period {loop_period_s:.4g} s"
                " (loop.rate_hz): the arm would stop between two commands",
                key="rtde.speedj_time_s",
            )
        try:
            config = RTDEClientConfig(
                host=r.host,
                port=r.rtde_port,
                secondary_port=r.secondary_port,
                frequency_hz=r.frequency_hz if r.frequency_hz > 0 else None,
                registers=RegisterMap(r.register_base),
                stall_margin_s=r.stall_margin_s,
                watchdog_min_hz=r.watchdog_hz,
                # feed the watchdog at least four times per period it allows
                keepalive_s=min(0.02, 0.25 / r.watchdog_hz),
                speedj_acceleration_rad_s2=r.speedj_acceleration_rad_s2,
                speedj_time_s=r.speedj_time_s,
            )
        except ValueError as error:
            raise ConfigError(str(error), key="rtde") from error
        return cls(config, limits)

    # ------------------------------------------------------------------ lifecycle

    def connect(self) -> None:
        """(Re)connect, negotiate, start streaming, upload the program if configured.

        Raises RobotConnectionError (RTDEInUseError for taken registers) or ProtocolError.
        """
        self.close()
        cfg = self.config
        try:
            sock = socket.create_connection((cfg.host, cfg.port), timeout=cfg.connect_timeout_s)
        except OSError as error:
            raise RobotConnectionError(f"cannot connect to RTDE at {cfg.host}:{cfg.port}: {error}") from error
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        reader = PacketReader()
        try:
            conn = self._handshake(sock, reader)
        except (OSError, RobotConnectionError, ProtocolError) as error:
            sock.close()
            if isinstance(error, OSError):
                raise RobotConnectionError(
                    f"RTDE handshake with {cfg.host}:{cfg.port} failed: {error}"
                ) from error
            raise
        conn.reader = reader
        with self._lock:
            self._state = None
            self._history.clear()
            self._error = None
            self._conn = conn
        conn.thread = threading.Thread(target=self._run, args=(conn,), name="rtde-client", daemon=True)
        conn.thread.start()
        self._wait_for_state(cfg.connect_timeout_s)
        if cfg.upload_program:
            state = self.latest_state()
            if state is not None and state.robot_mode == 7 and state.safety_mode in (1, 2):
                self.start_program()
            else:
                _log.warning(
                    "robot not ready (%s): control program not uploaded; call start_program()",
                    state.why_not_running() if state else "no state",
                )

    def close(self) -> None:
        """Stop the arm (best effort), pause the stream, stop the thread, close. Idempotent."""
        with self._lock:
            conn, self._conn = self._conn, None
        if conn is None:
            return
        try:
            if self._error is None:
                self._write_command(conn, Command.SPEED_STOP, decel=self.limits.max_accel_rad_s2 / 2)
                with conn.send_lock:
                    conn.sock.sendall(protocol.encode_pause())
        except (OSError, RobotConnectionError, ProtocolError):
            pass
        conn.stop.set()
        if conn.thread is not None and conn.thread is not threading.current_thread():
            conn.thread.join(timeout=1.0)
        with contextlib.suppress(OSError):
            conn.sock.close()

    def start_program(self) -> None:
        """Send the control program to the secondary interface and wait until it reports ready."""
        cfg = self.config
        period = 1.0 / (self.controller_version.max_frequency_hz if self.controller_version else 500.0)
        script = render_control_script(
            ControlScriptParams(cfg.registers, period, cfg.watchdog_min_hz, cfg.gripper_output)
        )
        send_script(cfg.host, script, cfg.secondary_port, cfg.connect_timeout_s)
        deadline = time.monotonic() + cfg.program_timeout_s
        with self._lock:
            while True:
                self._raise_if_failed()
                st = self._state
                # the ready register outlives a stopped program: PLAYING tells it runs again
                if st is not None and st.program_running and st.runtime_state == RuntimeState.PLAYING:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RobotConnectionError(
                        f"the control program did not report ready within {cfg.program_timeout_s} s"
                        f" (output_int_register_{cfg.registers.ready} != 1)"
                    )
                self._state_event.wait(left)

    @property
    def gripper_closed(self) -> bool:
        """The gripper state last commanded (closed True)."""
        return self._gripper_closed

    def stop_out_of_band(self, decel_rad_s2: float = 4.0, timeout_s: float = 0.5) -> None:
        """Stop the arm through the secondary interface, for when RTDE is gone.

        Sends a URScript program that stops the joints (``stopj``): the controller runs a
        new program at once, in place of the control program, so the arm stops even
        when the RTDE link that carried the commands is down. Raises
        RobotConnectionError when the secondary interface cannot be reached either.
        """
        decel = check_decel(decel_rad_s2, self.limits)
        script = f"def {STOP_PROGRAM_NAME}():\n  stopj({decel:.4f})\nend\n"
        send_script(self.config.host, script, self.config.secondary_port, timeout_s)

    @property
    def connection_error(self) -> RobotConnectionError | None:
        """Why the last connection ended (stall, close, protocol error), or None."""
        return self._error

    @property
    def is_connected(self) -> bool:
        """A session is up and has not failed."""
        return self._conn is not None and self._error is None

    @property
    def stall_timeout_s(self) -> float:
        """The silence after which the stream counts as stalled [s]: 2 periods + margin."""
        period = 1.0 / self.frequency_hz if self.frequency_hz else 0.008
        return 2 * period + self.config.stall_margin_s

    # ------------------------------------------------------------------ state

    def latest_state(self) -> RobotState | None:
        """Return the newest state received, or None."""
        return self._state

    def state_at(self, monotonic_s: float) -> RobotState | None:
        """The newest state received at or before host time ``monotonic_s`` [s] (last 0.5 s), or None.

        For matching a camera frame to the joint angles at its arrival.
        """
        with self._lock:  # newest first: the frame's state is a few samples back at most
            older = (st for st in reversed(self._history) if st.received_monotonic_s <= monotonic_s)
            return next(older, None)

    def state(self) -> RobotState:
        """Return the newest state; raise RobotConnectionError if the link failed or none came."""
        with self._lock:
            self._raise_if_failed()
        return super().state()

    def wait_for_state(self, after_seq: int | None = None, timeout_s: float = 1.0) -> RobotState:
        """Block until a new state arrives (with ``command_seq >= after_seq`` if given)."""
        return self._wait_for_state(timeout_s, after_seq, newer_than=self._state)

    def _wait_for_state(
        self, timeout_s: float, after_seq: int | None = None, newer_than: RobotState | None = None
    ) -> RobotState:
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                self._raise_if_failed()
                s = self._state
                if (
                    s is not None
                    and s is not newer_than
                    and (after_seq is None or s.command_seq >= after_seq)
                ):
                    return s
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RobotConnectionError(f"no RTDE state within {timeout_s} s")
                self._state_event.wait(left)

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise RobotConnectionError(f"RTDE connection lost: {self._error}") from self._error

    # ------------------------------------------------------------------ commands

    def _send_speedj(self, qd_rad_s: tuple[float, ...], accel_rad_s2: float, time_s: float) -> int:
        return self._write_command(self._live(), Command.SPEEDJ, qd_rad_s, accel_rad_s2, time_s)

    def _send_speed_stop(self, decel_rad_s2: float) -> int:
        return self._write_command(self._live(), Command.SPEED_STOP, decel=decel_rad_s2)

    def _send_stopj(self, decel_rad_s2: float) -> int:
        return self._write_command(self._live(), Command.STOPJ, decel=decel_rad_s2)

    def _send_gripper(self, closed: bool) -> int:
        self._gripper_closed = closed
        # Command NONE: the program applies the gripper and leaves the motion as it is.
        return self._write_command(self._live(), Command.NONE)

    def _live(self) -> _Connection:
        conn = self._conn
        if conn is None or self._error is not None:
            raise CommandRefusedError(
                f"not connected{f': {self._error}' if self._error else ''}", reason="not_connected"
            )
        return conn

    def _write_command(
        self,
        conn: _Connection,
        command: Command,
        qd: tuple[float, ...] = (0.0,) * 6,
        decel: float = 1.0,
        time_s: float = 0.0,
    ) -> int:
        regs = self.config.registers
        with conn.send_lock:
            self._seq = self._seq + 1 if self._seq < _INT32_MAX else 1
            values: dict[str, Any] = {
                f"input_int_register_{regs.command}": int(command),
                f"input_int_register_{regs.seq}": self._seq,
                f"input_int_register_{regs.gripper}": 1 if self._gripper_closed else 0,
                f"input_double_register_{regs.accel}": float(decel),
                f"input_double_register_{regs.time}": float(time_s),
            }
            for j in range(6):
                values[f"input_double_register_{regs.qd(j)}"] = float(qd[j])
            self._inputs = values
            self._send_inputs_locked(conn)
            return self._seq

    def _send_inputs_locked(self, conn: _Connection) -> None:
        try:
            conn.sock.sendall(conn.inputs.encode(self._inputs))
        except OSError as error:
            self._fail(conn, RobotConnectionError(f"RTDE send failed: {error}"))
            raise RobotConnectionError(f"RTDE send failed: {error}") from error
        self._last_send_s = time.monotonic()

    # ------------------------------------------------------------------ handshake

    def _request(self, sock: socket.socket, reader: PacketReader, data: bytes, reply: PacketType) -> Packet:
        sock.sendall(data)
        deadline = time.monotonic() + self.config.connect_timeout_s
        while True:
            for packet in reader.feed(b""):
                if packet.type == reply:
                    return packet
                self._unexpected(packet, f"waiting for {chr(reply)}")
            left = deadline - time.monotonic()
            if left <= 0:
                raise RobotConnectionError(
                    f"no reply to RTDE request {chr(reply)!r} within {self.config.connect_timeout_s} s"
                )
            sock.settimeout(left)
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                raise RobotConnectionError(f"the controller closed the connection during {chr(reply)!r}")
            for packet in reader.feed(chunk):
                if packet.type == reply:
                    return packet  # what follows stays in the reader for the stream thread
                self._unexpected(packet, f"waiting for {chr(reply)}")

    def _unexpected(self, packet: Packet, when: str) -> None:
        if packet.type == PacketType.TEXT_MESSAGE:
            msg = protocol.decode_text_message(packet)
            _log.info("controller message (%s, %s): %s", msg.source, msg.level.name, msg.message)
        else:
            _log.debug("ignoring RTDE packet %s while %s", packet.name, when)

    def _handshake(self, sock: socket.socket, reader: PacketReader) -> _Connection:
        cfg = self.config
        reply = self._request(
            sock,
            reader,
            protocol.encode_request_protocol_version(),
            PacketType.REQUEST_PROTOCOL_VERSION,
        )
        if not protocol.decode_accepted(reply):
            raise ProtocolError(f"the controller refused RTDE protocol version {protocol.PROTOCOL_VERSION}")
        reply = self._request(
            sock,
            reader,
            protocol.encode_controller_version_request(),
            PacketType.GET_URCONTROL_VERSION,
        )
        version = protocol.decode_controller_version(reply)
        frequency = cfg.frequency_hz if cfg.frequency_hz is not None else version.max_frequency_hz
        if frequency > version.max_frequency_hz:
            raise RobotConnectionError(
                f"configured RTDE frequency {frequency} Hz exceeds the controller's"
                f" {version.max_frequency_hz} Hz (software {version})"
            )
        output_names = (*STATE_OUTPUTS, *cfg.registers.output_names())
        reply = self._request(
            sock,
            reader,
            protocol.encode_setup_outputs(output_names, frequency),
            PacketType.SETUP_OUTPUTS,
        )
        setup = protocol.decode_setup_reply(reply)
        missing = [n for n, t in zip(output_names, setup.types, strict=False) if t == NOT_FOUND]
        if missing or not setup.accepted or len(setup.types) != len(output_names):
            raise ProtocolError(
                f"the controller (software {version}) refused the RTDE outputs"
                + (f": not found: {', '.join(missing)}" if missing else f": types {setup.types}")
            )
        output = Recipe(setup.recipe_id, output_names, setup.types)
        input_names = cfg.registers.input_names()
        reply = self._request(
            sock, reader, protocol.encode_setup_inputs(input_names), PacketType.SETUP_INPUTS
        )
        setup = protocol.decode_setup_reply(reply)
        in_use = [n for n, t in zip(input_names, setup.types, strict=False) if t == IN_USE]
        if in_use:
            raise RTDEInUseError(in_use, cfg.registers)
        missing = [n for n, t in zip(input_names, setup.types, strict=False) if t == NOT_FOUND]
        if missing or not setup.accepted or len(setup.types) != len(input_names):
            raise ProtocolError(
                "the controller refused the RTDE inputs"
                + (f": not found: {', '.join(missing)}" if missing else f": types {setup.types}")
            )
        inputs = Recipe(setup.recipe_id, input_names, setup.types)
        reply = self._request(sock, reader, protocol.encode_start(), PacketType.START)
        if not protocol.decode_accepted(reply):
            raise ProtocolError("the controller refused to start RTDE synchronisation")
        self.controller_version = version
        self.frequency_hz = frequency
        conn = _Connection(sock, output, inputs, 1.0 / frequency)
        # First input package: no command. It feeds the watchdog and, if a program
        # still runs from an earlier session, asks it to stand still.
        self._write_command(conn, Command.SPEED_STOP, decel=self.limits.max_accel_rad_s2 / 2)
        _log.info(
            "RTDE connected to %s:%d (software %s) at %g Hz",
            cfg.host,
            cfg.port,
            version,
            frequency,
        )
        return conn

    # ------------------------------------------------------------------ stream thread

    def _run(self, conn: _Connection) -> None:
        stall_s = self.stall_timeout_s
        last_rx = time.monotonic()
        try:
            for packet in conn.reader.feed(b""):
                self._on_packet(conn, packet)
            while not conn.stop.is_set():
                now = time.monotonic()
                if now - last_rx > stall_s:
                    raise RobotConnectionError(
                        f"RTDE stream stalled: no data for {(now - last_rx) * 1e3:.0f} ms"
                        f" (limit {stall_s * 1e3:.0f} ms = 2 periods + margin)"
                    )
                if now - self._last_send_s >= self.config.keepalive_s:
                    with conn.send_lock:
                        self._send_inputs_locked(conn)
                wait = min(stall_s - (now - last_rx), self.config.keepalive_s, conn.period_s)
                readable, _, _ = select.select([conn.sock], [], [], max(wait, 0.0))
                if not readable:
                    continue
                chunk = conn.sock.recv(65536)
                if not chunk:
                    raise RobotConnectionError("the controller closed the RTDE connection")
                last_rx = time.monotonic()
                for packet in conn.reader.feed(chunk):
                    self._on_packet(conn, packet)
        except (RobotConnectionError, ProtocolError) as error:
            if not conn.stop.is_set():
                self._fail(
                    conn,
                    error if isinstance(error, RobotConnectionError) else RobotConnectionError(str(error)),
                )
        except OSError as error:
            if not conn.stop.is_set():
                self._fail(conn, RobotConnectionError(f"RTDE socket error: {error}"))

    def _fail(self, conn: _Connection, error: RobotConnectionError) -> None:
        _log.error("RTDE connection failed: %s", error)
        with self._lock:
            if self._conn is conn and self._error is None:
                self._error = error
            self._state_event.notify_all()
        conn.stop.set()

    def _on_packet(self, conn: _Connection, packet: Packet) -> None:
        if packet.type == PacketType.DATA_PACKAGE:
            values = conn.output.decode(packet)
            state = self._to_state(values)
            with self._lock:
                self._state = state
                self._history.append(state)
                self.packages_received += 1
                self._state_event.notify_all()
        elif packet.type in (PacketType.TEXT_MESSAGE, PacketType.PAUSE):
            self._unexpected(packet, "streaming")  # P: the reply to close()'s pause
        else:
            _log.warning("unexpected RTDE packet %s while streaming", packet.name)

    def _to_state(self, v: dict[str, Any]) -> RobotState:
        regs = self.config.registers
        return RobotState(
            timestamp_s=float(v["timestamp"]),
            q_rad=tuple(v["actual_q"]),
            qd_rad_s=tuple(v["actual_qd"]),
            tcp_pose=tuple(v["actual_TCP_pose"]),
            target_q_rad=tuple(v["target_q"]),
            robot_mode=int(v["robot_mode"]),
            safety_mode=int(v["safety_mode"]),
            safety_status_bits=int(v["safety_status_bits"]),
            runtime_state=int(v["runtime_state"]),
            speed_scaling=float(v["speed_scaling"]),
            command_seq=int(v[f"output_int_register_{regs.seq_echo}"]),
            program_running=int(v[f"output_int_register_{regs.ready}"]) == 1,
            received_monotonic_s=time.monotonic(),
        )
