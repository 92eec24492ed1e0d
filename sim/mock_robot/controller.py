"""The mock UR controller: modes, safety, the running program and the RTDE registers.

Everything that the servers (RTDE, secondary, dashboard) do to the robot goes through
:class:`MockController`, under one lock; :meth:`MockController.tick` advances the
controller by one motion period and returns the snapshot that RTDE streams.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

from drivers.robot import RobotMode, RuntimeState, SafetyMode, SafetyStatusBit
from drivers.rtde.control_script import parse_control_script
from drivers.rtde.protocol import ControllerVersion, Value
from sim.mock_robot.backend import RobotBackend
from sim.mock_robot.program import ControlProgram, Registers

_log = logging.getLogger(__name__)

E_SERIES_VERSION = ControllerVersion(5, 11, 0, 108249)
CB3_VERSION = ControllerVersion(3, 15, 7, 106331)
#: deceleration of a program stop (watchdog, dashboard stop, power off) [rad/s²]
PROGRAM_STOP_DECEL_RAD_S2 = 10.0
_JOINT_RUNNING, _JOINT_IDLE, _JOINT_POWER_OFF = 253, 255, 239
_TOOL_OUTPUT_BIT0 = 16  # tool outputs are bits 16-17 of actual_digital_output_bits


@dataclass(frozen=True)
class Snapshot:
    """What the controller publishes after a tick: RTDE output values by name."""

    time_s: float
    values: Mapping[str, Value]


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
        self.program: ControlProgram | None = None
        self.loaded_script: str | None = None
        self.unsupported: deque[str] = deque(maxlen=1000)
        self.events: deque[str] = deque(maxlen=1000)
        self.ticks = 0
        self.time_s = 0.0
        #: how many out-of-band stop programs (``def vscbf_stop(): stopj(a) end``) arrived
        self.stop_programs = 0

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
                # other inputs (standard outputs, speed slider) are accepted and not modelled
            if "tool_digital_output" in values:
                # the tool outputs an RTDE client sets directly: the bits its mask selects
                bits = int(values["tool_digital_output"])  # type: ignore[arg-type]
                mask = int(values.get("tool_digital_output_mask", 0))  # type: ignore[arg-type]
                for i in (0, 1):
                    if mask >> i & 1:
                        self.backend.set_tool_digital_output(i, bool(bits >> i & 1))

    # ------------------------------------------------------------------ programs

    def load_program(self, text: str, source: str) -> bool:
        """Take a program from the secondary interface; start it if it is ours.

        Returns whether it is running. Anything that is not the project's control
        program is logged as unsupported and not run (never silently taken as done).
        """
        params = parse_control_script(text)
        with self.lock:
            if params is None and _is_stop_program(text):
                self._stop_program(f"stop program from {source}")
                self.backend.set_velocity_target((0.0,) * 6, PROGRAM_STOP_DECEL_RAD_S2)
                self._event(f"stop program from {source}: joints stopped")
                self.stop_programs += 1
                return False
            if params is None:
                first = text.strip().splitlines()[0] if text.strip() else "(empty)"
                self._unsupported(f"program from {source} not supported, not run: {first[:80]!r}")
                return False
            self._stop_program("replaced by a new program")
            self.loaded_script = text
            if not self._can_move():
                self._event(f"program loaded, not started: {self._why_not_movable()}")
                return False
            self._start()
            return True

    def _start(self) -> None:
        parsed = parse_control_script(self.loaded_script or "")
        if parsed is None:  # only recognised programs are ever loaded
            return
        self.program = ControlProgram(parsed, self.registers, self.backend, self.time_s, self._watchdog_stop)
        self.runtime_state = RuntimeState.PLAYING
        self._event(f"program {self.program.name} started")

    def _watchdog_stop(self, reason: str) -> None:
        self._stop_program(reason)

    def _stop_program(self, reason: str) -> None:
        if self.program is None:
            return
        self.backend.set_velocity_target((0.0,) * 6, PROGRAM_STOP_DECEL_RAD_S2)
        self._event(f"program {self.program.name} stopped: {reason}")
        self.program = None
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
                self.program.resume(self.time_s)
                self.runtime_state = RuntimeState.PLAYING
                self._event("program resumed")
                return True
            if self.program is not None:
                return True
            self._start()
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

    def program_state(self) -> str:
        """Dashboard ``programState`` answer: ``STATE name``."""
        with self.lock:
            name = "vscbf_control" if self.loaded_script is not None else "<unnamed>"
            return f"{RuntimeState(self.runtime_state).name} {name}"

    # ------------------------------------------------------------------ the motion loop

    def tick(self) -> Snapshot:
        """Advance one period: run the program, step the backend, report."""
        with self.lock:
            dt = self.period_s
            if self.program is not None and self.runtime_state == RuntimeState.PLAYING:
                if self._can_move():
                    self.program.tick(self.time_s, dt)
                else:
                    self._stop_program(self._why_not_movable())
            state = self.backend.step(dt)
            if state.limit_violation and self.safety_mode == SafetyMode.NORMAL:
                self.trigger_protective_stop(state.limit_violation)
            self.ticks += 1
            self.time_s = self.ticks * dt
            return Snapshot(self.time_s, self._outputs())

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
        joint_mode = _JOINT_RUNNING if running else _JOINT_IDLE if powered else _JOINT_POWER_OFF
        values: dict[str, Value] = {
            "timestamp": self.time_s,
            "actual_q": state.q_rad,
            "actual_qd": state.qd_rad_s,
            "target_q": state.target_q_rad,
            "target_qd": state.target_qd_rad_s,
            "actual_TCP_pose": state.tcp_pose,
            "target_TCP_pose": state.tcp_pose,
            "robot_mode": int(self.robot_mode),
            "safety_mode": int(self.safety_mode),
            "safety_status": int(self.safety_mode),
            "safety_status_bits": safety_bits,
            "robot_status_bits": int(powered) | (int(self.program is not None) << 1),
            "runtime_state": int(self.runtime_state),
            "speed_scaling": 1.0 if running else 0.0,
            "target_speed_fraction": 1.0,
            "joint_mode": (joint_mode,) * 6,
            "joint_temperatures": (25.0,) * 6,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0 if powered else 0.0,
            "actual_digital_output_bits": tool_bits,
            "actual_execution_time": 0.1,
        }
        for i in range(48):
            values[f"output_int_register_{i}"] = regs.int_out[i]
            values[f"output_double_register_{i}"] = regs.double_out[i]
            values[f"input_int_register_{i}"] = regs.int_in[i]
            values[f"input_double_register_{i}"] = regs.double_in[i]
        return values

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

    def _event(self, message: str) -> None:
        _log.info("mock controller: %s", message)
        self.events.append(message)

    def _unsupported(self, message: str) -> None:
        _log.warning("mock controller: %s", message)
        self.unsupported.append(message)


def _is_stop_program(text: str) -> bool:
    """A program that only stops the joints: ``def <name>():`` then ``stopj(a)`` and ``end``."""
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return (
        len(lines) == 3 and lines[0].startswith("def ") and lines[0].endswith("():")
        and lines[1].startswith("stopj(") and lines[1].endswith(")") and lines[2] == "end"
    )
