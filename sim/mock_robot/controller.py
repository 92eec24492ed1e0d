"""The mock UR controller: modes, safety, the running program and the RTDE registers.

Everything that the servers (RTDE, secondary, dashboard) do to the robot goes through
:class:`MockController`, under one lock; :meth:`MockController.tick` advances the
controller by one motion period and returns the snapshot that RTDE streams.

Programs are URScript, run by the mock's interpreter (:mod:`sim.mock_robot.program`):
any program, the project's own and ur_rtde's alike. A program that does not compile
is reported (``Syntax error on line N: ...`` / ``Compile error: ...``) and not
started; a runtime error stops it and is reported likewise. Reports go to the log,
:attr:`MockController.messages` and the script interfaces' clients.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from drivers.robot import RobotMode, RuntimeState, SafetyMode, SafetyStatusBit
from drivers.rtde.protocol import ControllerVersion, Value
from sim.mock_robot.backend import RobotBackend
from sim.mock_robot.motion import Kinematics, MotionController
from sim.mock_robot.program import Registers, RunningProgram
from sim.mock_robot.urscript import URScriptError, URScriptSyntaxError

_log = logging.getLogger(__name__)

E_SERIES_VERSION = ControllerVersion(5, 11, 0, 108249)
CB3_VERSION = ControllerVersion(3, 15, 7, 106331)
#: deceleration of a program stop (watchdog, dashboard stop, power off) [rad/s²]
PROGRAM_STOP_DECEL_RAD_S2 = 10.0
_JOINT_RUNNING, _JOINT_IDLE, _JOINT_POWER_OFF = 253, 255, 239
_TOOL_OUTPUT_BIT0 = 16  # tool outputs are bits 16-17 of actual_digital_output_bits
# the register variables' names, made once (the outputs are assembled every tick)
_INT_OUT = tuple(f"output_int_register_{i}" for i in range(48))
_DOUBLE_OUT = tuple(f"output_double_register_{i}" for i in range(48))
_INT_IN = tuple(f"input_int_register_{i}" for i in range(48))
_DOUBLE_IN = tuple(f"input_double_register_{i}" for i in range(48))
_BIT_OUT = tuple(f"output_bit_register_{i}" for i in range(64, 128))
_BIT_IN = tuple(f"input_bit_register_{i}" for i in range(64, 128))


@dataclass(frozen=True)
class Snapshot:
    """What the controller publishes after a tick: RTDE output values by name."""

    time_s: float
    values: Mapping[str, Value]


@dataclass(frozen=True)
class ProgramMessage:
    """A message of the controller about a program: ``kind`` textmsg, popup, error, info."""

    time_s: float
    kind: str
    text: str
    line: int = 0


@dataclass
class Watchdog:
    """``rtde_set_watchdog``: ``variable`` must be written at ``min_hz`` at least."""

    variable: str
    min_hz: float
    action: str
    armed_s: float


class MockController:
    """A UR controller's state machine around a :class:`RobotBackend`.

    ``cb3`` picks the CB3 personality (software 3.15, 125 Hz), else e-Series (5.11,
    500 Hz). ``start_running`` starts powered with brakes released, as after a
    deployment script; otherwise the robot starts powered off, as URSim does.
    """

    def __init__(self, backend: RobotBackend, *, cb3: bool = False, start_running: bool = False):
        self.backend = backend
        self.version = CB3_VERSION if cb3 else E_SERIES_VERSION
        self.period_s = 1.0 / self.version.max_frequency_hz
        self.lock = threading.RLock()
        self.registers = Registers.zeros()
        self.robot_mode = RobotMode.RUNNING if start_running else RobotMode.POWER_OFF
        self.safety_mode = SafetyMode.NORMAL
        self.runtime_state = RuntimeState.STOPPED
        self.program: RunningProgram | None = None
        self.loaded_script: str | None = None
        self.loaded_name: str | None = None
        self.unsupported: deque[str] = deque(maxlen=1000)
        self.events: deque[str] = deque(maxlen=1000)
        self.messages: deque[ProgramMessage] = deque(maxlen=1000)
        #: called with every program message (the script servers forward them)
        self.message_listeners: list[Callable[[ProgramMessage], None]] = []
        self.ticks = 0
        self.time_s = 0.0
        #: how many programs started, by name
        self.programs_started: Counter[str] = Counter()
        #: the standard (0-7) and configurable (8-15) digital outputs
        self.digital_outputs = [False] * 18
        self.speed_slider_fraction = 1.0
        self.popup_is_open = False
        self.watchdog: Watchdog | None = None
        #: standard analog outputs 0 and 1 as RTDE inputs set them [A or V]
        self.analog_outputs = [0.0, 0.0]
        #: ``external_force_torque`` as an RTDE client last wrote it [N, Nm]
        self.external_force_torque: tuple[float, ...] = (0.0,) * 6
        #: the cost of the last tick's program and motion step [s]
        self.last_tick_s = 0.0
        #: the output names some client streams (the RTDE server keeps it); None: all
        self.wanted_outputs: frozenset[str] | None = None
        #: interpreter cost of the recent steps: CPU time [s] (threads and motion, not the physics)
        self.step_costs_s: deque[float] = deque(maxlen=100_000)
        #: the wall time of the same steps [s] (preemption included)
        self.step_walls_s: deque[float] = deque(maxlen=100_000)
        self._kinematics: Kinematics | None = None
        self._out_kinematics: Kinematics | None = None
        self._motions = MotionController(backend, self.period_s)
        self._to_close: list[RunningProgram] = []

    @property
    def stop_programs(self) -> int:
        """How many programs named ``vscbf_stop`` (the client's out-of-band stop) started."""
        return self.programs_started["vscbf_stop"]

    # ------------------------------------------------------------------ RTDE side

    def write_inputs(self, values: Mapping[str, Value]) -> None:
        """Store an RTDE input package and stamp each variable with the current time."""
        regs = self.registers
        with self.lock:
            for name, value in values.items():
                regs.input_updated_s[name] = self.time_s
                if name.startswith("input_int_register_"):
                    regs.int_in[int(name.rsplit("_", 1)[1])] = int(value)  # type: ignore[arg-type]
                elif name.startswith("input_double_register_"):
                    regs.double_in[int(name.rsplit("_", 1)[1])] = float(value)  # type: ignore[arg-type]
                elif name.startswith("input_bit_register_"):
                    regs.bit_in[int(name.rsplit("_", 1)[1])] = bool(value)
                elif name == "input_bit_registers0_to_31" or name == "input_bit_registers32_to_63":
                    base = 0 if name.endswith("0_to_31") else 32
                    for i in range(32):
                        regs.bit_in[base + i] = bool(int(value) >> i & 1)  # type: ignore[arg-type]
                elif name == "speed_slider_fraction" and values.get("speed_slider_mask", 0):
                    self.speed_slider_fraction = min(max(float(value), 0.0), 1.0)  # type: ignore[arg-type]
            for prefix, first in (("standard", 0), ("configurable", 8)):
                if f"{prefix}_digital_output" in values:
                    bits = int(values[f"{prefix}_digital_output"])  # type: ignore[arg-type]
                    mask = int(values.get(f"{prefix}_digital_output_mask", 0))  # type: ignore[arg-type]
                    for i in range(8):
                        if mask >> i & 1:
                            self.digital_outputs[first + i] = bool(bits >> i & 1)
            analog_mask = int(values.get("standard_analog_output_mask", 0))  # type: ignore[arg-type]
            for i in (0, 1):
                name = f"standard_analog_output_{i}"
                if name in values and analog_mask >> i & 1:
                    self.analog_outputs[i] = float(values[name])  # type: ignore[arg-type]
            if "external_force_torque" in values:
                self.external_force_torque = tuple(float(v) for v in values["external_force_torque"])  # type: ignore[union-attr]
            if "tool_digital_output" in values:
                # the tool outputs an RTDE client sets directly: the bits its mask selects
                bits = int(values["tool_digital_output"])  # type: ignore[arg-type]
                mask = int(values.get("tool_digital_output_mask", 0))  # type: ignore[arg-type]
                for i in (0, 1):
                    if mask >> i & 1:
                        self.backend.set_tool_digital_output(i, bool(bits >> i & 1))

    # ------------------------------------------------------------------ ControllerIO (the built-ins)

    def set_standard_digital_out(self, index: int, value: bool) -> None:
        """Drive standard output 0-7 or configurable output 8-15 (16-17 are the tool's)."""
        if index >= 16:
            self.backend.set_tool_digital_output(index - 16, value)
        else:
            self.digital_outputs[index] = value

    def standard_digital_out(self, index: int) -> bool:
        """Read back an output set by :meth:`set_standard_digital_out`."""
        if index >= 16:
            return self.tool_digital_out(index - 16)
        return self.digital_outputs[index]

    def set_tool_digital_out(self, index: int, value: bool) -> None:
        """Drive tool output 0 or 1 (the gripper's)."""
        self.backend.set_tool_digital_output(index, value)

    def tool_digital_out(self, index: int) -> bool:
        """Read back a tool output."""
        outputs = getattr(self.backend, "tool_outputs", [False, False])
        return bool(outputs[index])

    def program_message(self, kind: str, text: str) -> None:
        """Record a ``textmsg``/``popup`` of the running program."""
        if kind == "popup":
            self.popup_is_open = True
        self._message(kind, text)

    def set_watchdog(self, variable: str, min_frequency_hz: float, action: str) -> None:
        """``rtde_set_watchdog``: arm (or with ``ignore``, disarm) the RTDE input watchdog."""
        if action == "ignore" or min_frequency_hz <= 0:
            self.watchdog = None
            return
        self.watchdog = Watchdog(variable, min_frequency_hz, action, self.time_s)

    def popup_open(self) -> bool:
        """Whether a popup waits for ``close popup``."""
        return self.popup_is_open

    def close_popup(self) -> None:
        """Dashboard ``close popup``."""
        with self.lock:
            self.popup_is_open = False

    # ------------------------------------------------------------------ programs

    def load_program(self, text: str, source: str) -> bool:
        """Take a program from a script interface: compile it, and start it if the arm may move.

        Returns whether it is running. A program that does not compile is reported and
        not run; the one running goes on.
        """
        with self.lock:
            if self._kinematics is None:
                self._kinematics = Kinematics()
        try:
            # compiled outside the lock: a long program must not hold up the motion loop
            program = RunningProgram(text, self, self._kinematics, self._motions, self._program_ended)
        except URScriptSyntaxError as error:
            compile_error = "not defined" in error.message or "defined twice" in error.message
            kind = "Compile error" if compile_error else "Syntax error"
            where = f" on line {error.line}" if error.line else ""
            with self.lock:
                self._message("error", f"{kind}{where}: {error.message} (program from {source}, not run)",
                              error.line)
                self.unsupported.append(f"program from {source} did not compile: {error}")
            return False
        with self.lock:
            self._stop_program("replaced by a new program")
            self.loaded_script = text
            self.loaded_name = program.name
            self._pending = program
            if not self._can_move():
                self._event(f"program {program.name} loaded, not started: {self._why_not_movable()}")
                return False
            self._start()
            return True

    _pending: RunningProgram | None = None

    def _start(self) -> None:
        program = self._pending
        if program is None or program.finished:
            if self.loaded_script is None:
                return
            assert self._kinematics is not None
            program = RunningProgram(self.loaded_script, self, self._kinematics, self._motions,
                                     self._program_ended)
        self._pending = None
        self.program = program
        self.watchdog = None
        self.runtime_state = RuntimeState.PLAYING
        self.programs_started[program.name] += 1
        self._event(f"program {program.name} started")

    def _program_ended(self, error: URScriptError | None) -> None:
        # called from inside the program's step (under the lock)
        program = self.program
        if program is None:
            return
        if error is not None:
            where = f" on line {error.line}" if error.line else ""
            self._message("error", f"Runtime error{where}: {error.message} (program {program.name} stopped)",
                          error.line)
            self._motions.stop(PROGRAM_STOP_DECEL_RAD_S2)
        else:
            self._event(f"program {program.name} finished")
        self._to_close.append(program)
        self.program = None
        self.watchdog = None
        self.runtime_state = RuntimeState.STOPPED

    def _stop_program(self, reason: str) -> None:
        program = self.program
        if program is None:
            return
        program.stop()
        self._to_close.append(program)
        self._motions.stop(PROGRAM_STOP_DECEL_RAD_S2)
        self._event(f"program {program.name} stopped: {reason}")
        self.program = None
        self.watchdog = None
        self.runtime_state = RuntimeState.STOPPED

    # ------------------------------------------------------------------ dashboard actions

    def power_on(self) -> None:
        """Power the arm: brakes stay engaged (IDLE)."""
        with self.lock:
            if self.robot_mode == RobotMode.POWER_OFF:
                self.robot_mode = RobotMode.IDLE
                self._event("powered on")

    def power_off(self) -> None:
        """Cut arm power: the program stops, the arm halts."""
        with self.lock:
            self._stop_program("power off")
            self.backend.halt()
            self.robot_mode = RobotMode.POWER_OFF
            self._event("powered off")

    def brake_release(self) -> None:
        """Release the brakes (powering on first, as the real controller does)."""
        with self.lock:
            self.power_on()
            if self.robot_mode == RobotMode.IDLE:
                self.robot_mode = RobotMode.RUNNING
                self._event("brakes released")

    def play(self) -> bool:
        """Start (or resume) the loaded program; False if there is none or cannot move."""
        with self.lock:
            if self.loaded_script is None or not self._can_move():
                return False
            if self.program is not None and self.runtime_state == RuntimeState.PAUSED:
                self.runtime_state = RuntimeState.PLAYING
                if self.watchdog is not None:
                    self.watchdog.armed_s = self.time_s
                self._event("program resumed")
                return True
            if self.program is not None:
                return True
            self._start()
            return True

    def pause(self) -> bool:
        """Pause the running program (the arm stops); False if none runs."""
        with self.lock:
            if self.program is None or self.runtime_state != RuntimeState.PLAYING:
                return False
            self.runtime_state = RuntimeState.PAUSED
            self._motions.stop(PROGRAM_STOP_DECEL_RAD_S2)
            self._event("program paused")
            return True

    def stop(self) -> bool:
        """Stop the program; False if none was running."""
        with self.lock:
            if self.program is None:
                return False
            self._stop_program("dashboard stop")
            return True

    def trigger_protective_stop(self, reason: str = "triggered for a test") -> None:
        """Protective stop: the arm halts, the program pauses, safety_mode reports it."""
        with self.lock:
            self.backend.halt()
            self.safety_mode = SafetyMode.PROTECTIVE_STOP
            if self.program is not None:
                self.runtime_state = RuntimeState.PAUSED
            self._event(f"protective stop: {reason}")

    def unlock_protective_stop(self) -> bool:
        """Clear a protective stop (the program stays paused until play)."""
        with self.lock:
            if self.safety_mode != SafetyMode.PROTECTIVE_STOP:
                return False
            self.safety_mode = SafetyMode.NORMAL
            self._event("protective stop unlocked")
            return True

    def restart_safety(self) -> None:
        """Dashboard ``restart safety``: safety back to normal, the arm powered off."""
        with self.lock:
            self._stop_program("safety restart")
            self.backend.halt()
            self.safety_mode = SafetyMode.NORMAL
            self.robot_mode = RobotMode.POWER_OFF
            self._event("safety restarted")

    def program_state(self) -> str:
        """Dashboard ``programState`` answer: ``STATE name``."""
        with self.lock:
            name = self.loaded_name or "<unnamed>"
            return f"{RuntimeState(self.runtime_state).name} {name}"

    # ------------------------------------------------------------------ the motion loop

    def tick(self) -> Snapshot:
        """Advance one period: run the program, step the backend, report."""
        with self.lock:
            started = time.perf_counter()
            dt = self.period_s
            for done in self._to_close:
                done.close()
            self._to_close.clear()
            program = self.program
            if program is not None and self.runtime_state == RuntimeState.PLAYING:
                if not self._can_move():
                    self._stop_program(self._why_not_movable())
                elif not self._watchdog_fired():
                    program.step()
                    self.step_costs_s.append(program.last_step_s)
                    self.step_walls_s.append(program.last_step_wall_s)
            elif program is None:
                self._motions.step()  # no program: the arm comes to rest
            self.last_tick_s = time.perf_counter() - started
            state = self.backend.step(dt)
            if state.limit_violation and self.safety_mode == SafetyMode.NORMAL:
                self.trigger_protective_stop(state.limit_violation)
            self.ticks += 1
            self.time_s = self.ticks * dt
            return Snapshot(self.time_s, self._outputs())

    def _watchdog_fired(self) -> bool:
        w = self.watchdog
        if w is None:
            return False
        last = max(self.registers.input_updated_s.get(w.variable, -1.0), w.armed_s)
        if self.time_s - last <= 1.0 / w.min_hz:
            return False
        reason = (
            f"RTDE watchdog: {w.variable} not updated for {(self.time_s - last) * 1e3:.0f} ms"
            f" (min {w.min_hz:g} Hz)"
        )
        self._message("error", reason)
        if w.action == "stop":
            self._stop_program(reason)
        else:
            self.pause()
        return True

    def _outputs(self) -> dict[str, Value]:
        state = self.backend.state()
        regs = self.registers
        running = self.robot_mode == RobotMode.RUNNING
        powered = self.robot_mode in (RobotMode.IDLE, RobotMode.RUNNING, RobotMode.POWER_ON)
        safety_bits = 1 << SafetyStatusBit.NORMAL_MODE
        if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
            safety_bits = (1 << SafetyStatusBit.PROTECTIVE_STOPPED) | (
                1 << SafetyStatusBit.STOPPED_DUE_TO_SAFETY
            )
        tool_bits = 0
        outputs = getattr(self.backend, "tool_outputs", [False, False])
        for i, on in enumerate(outputs):
            tool_bits |= int(bool(on)) << (_TOOL_OUTPUT_BIT0 + i)
        for i, on in enumerate(self.digital_outputs[:16]):
            tool_bits |= int(on) << i
        joint_mode = _JOINT_RUNNING if running else _JOINT_IDLE if powered else _JOINT_POWER_OFF
        values: dict[str, Value] = {
            "timestamp": self.time_s,
            "control_step": self.ticks,
            "actual_q": state.q_rad,
            "actual_qd": state.qd_rad_s,
            "target_q": state.target_q_rad,
            "target_qd": state.target_qd_rad_s,
            "actual_TCP_pose": state.tcp_pose,
            "robot_mode": int(self.robot_mode),
            "safety_mode": int(self.safety_mode),
            "safety_status": int(self.safety_mode),
            "safety_status_bits": safety_bits,
            "robot_status_bits": int(powered) | (int(self.program is not None) << 1),
            "runtime_state": int(self.runtime_state),
            "speed_scaling": self.speed_slider_fraction if running else 0.0,
            "target_speed_fraction": self.speed_slider_fraction,
            "joint_mode": (joint_mode,) * 6,
            "joint_temperatures": (25.0,) * 6,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0 if powered else 0.0,
            "actual_digital_output_bits": tool_bits,
            "actual_configurable_digital_output_bits": tool_bits >> 8 & 0xFF,
            # the controller's real-time thread: the cost of the last step and its period [ms]
            "actual_execution_time": self.last_tick_s * 1e3,
            "target_execution_time": self.period_s * 1e3,
            "standard_analog_output0": self.analog_outputs[0],
            "standard_analog_output1": self.analog_outputs[1],
            "output_bit_registers0_to_31": _bits(regs.bit_out[0:32]),
            "output_bit_registers32_to_63": _bits(regs.bit_out[32:64]),
            "input_bit_registers0_to_31": _bits(regs.bit_in[0:32]),
            "input_bit_registers32_to_63": _bits(regs.bit_in[32:64]),
            "speed_slider_fraction": self.speed_slider_fraction,
            "external_force_torque": self.external_force_torque,
        }
        # the kinematics cost a third of a tick: computed only when a client streams them
        wanted = self.wanted_outputs
        if wanted is None or "target_TCP_pose" in wanted:
            values["target_TCP_pose"] = tuple(self._output_kinematics().pose(state.target_q_rad))
        if wanted is None or "actual_TCP_speed" in wanted:
            twist = self._output_kinematics().jacobian_base(state.q_rad) @ np.asarray(state.qd_rad_s)
            values["actual_TCP_speed"] = tuple(twist.tolist())
        if wanted is None or "target_TCP_speed" in wanted:
            J = self._output_kinematics().jacobian_base(state.target_q_rad)
            values["target_TCP_speed"] = tuple((J @ np.asarray(state.target_qd_rad_s)).tolist())
        values.update(zip(_INT_OUT, regs.int_out, strict=True))
        values.update(zip(_DOUBLE_OUT, regs.double_out, strict=True))
        values.update(zip(_INT_IN, regs.int_in, strict=True))
        values.update(zip(_DOUBLE_IN, regs.double_in, strict=True))
        values.update(zip(_BIT_OUT, regs.bit_out[64:], strict=True))
        values.update(zip(_BIT_IN, regs.bit_in[64:], strict=True))
        return values

    def _output_kinematics(self) -> Kinematics:
        # an instance of its own, made when first needed: the program's is not shared
        if self._out_kinematics is None:
            self._out_kinematics = Kinematics()
        return self._out_kinematics

    # ------------------------------------------------------------------ helpers

    def _can_move(self) -> bool:
        return self.robot_mode == RobotMode.RUNNING and self.safety_mode in (
            SafetyMode.NORMAL,
            SafetyMode.REDUCED,
        )

    def _why_not_movable(self) -> str:
        return (
            f"robot_mode {RobotMode(self.robot_mode).name}, safety_mode {SafetyMode(self.safety_mode).name}"
        )

    def _message(self, kind: str, text: str, line: int = 0) -> None:
        message = ProgramMessage(self.time_s, kind, text, line)
        level = logging.WARNING if kind == "error" else logging.DEBUG if kind == "textmsg" else logging.INFO
        _log.log(level, "mock controller %s: %s", kind, text)
        self.messages.append(message)
        for listener in list(self.message_listeners):
            try:
                listener(message)
            except Exception:  # a listener must not break the controller
                _log.exception("program message listener failed")

    def _event(self, message: str) -> None:
        _log.info("mock controller: %s", message)
        self.events.append(message)

    def _unsupported(self, message: str) -> None:
        _log.warning("mock controller: %s", message)
        self.unsupported.append(message)


def _bits(flags: list[bool]) -> int:
    """Flags as the bits of an integer, flag 0 the lowest bit."""
    return sum(1 << i for i, on in enumerate(flags) if on)
