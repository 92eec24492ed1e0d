"""The mock's interpreter for the project's own control program.

The mock runs no URScript. A received program is recognised with
:func:`drivers.rtde.control_script.parse_control_script` (an exact match of the
rendered text); :class:`ControlProgram` then does, once per controller period, what
that URScript loop does: read the input registers, apply a new command when the
sequence number changes, echo it, run the speedj until its time runs out, and let
the RTDE watchdog stop everything when the client stops writing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from drivers.rtde.control_script import PROGRAM_NAME, Command, ControlScriptParams
from sim.mock_robot.backend import RobotBackend

ZERO6: tuple[float, ...] = (0.0,) * 6


@dataclass
class Registers:
    """The controller's RTDE registers and when each input was last written.

    ``input_updated_s`` maps an input name to the controller time of its last update
    [s]; the watchdog reads it.
    """

    int_in: list[int]
    double_in: list[float]
    int_out: list[int]
    double_out: list[float]
    input_updated_s: dict[str, float]

    @classmethod
    def zeros(cls) -> Registers:
        """All registers zero, nothing written yet."""
        return cls([0] * 48, [0.0] * 48, [0] * 48, [0.0] * 48, {})


class ControlProgram:
    """One run of the control program, stepped by the controller.

    ``on_stop`` is called with a reason when the watchdog fires; the controller then
    stops the program (and the arm).
    """

    name = PROGRAM_NAME

    def __init__(
        self,
        params: ControlScriptParams,
        registers: Registers,
        backend: RobotBackend,
        now_s: float,
        on_stop: Callable[[str], None],
    ):
        self.params = params
        self._regs = registers
        self._backend = backend
        self._on_stop = on_stop
        r = params.registers
        self._last_seq = registers.int_in[r.seq]
        self._mode = Command.NONE
        self._qd = ZERO6
        self._accel = 1.0
        self._remaining_s = 0.0
        self._watchdog_from_s = now_s
        registers.int_out[r.seq_echo] = self._last_seq
        registers.int_out[r.ready] = 1

    def resume(self, now_s: float) -> None:
        """Continue after a pause: the watchdog counts from now, the arm stands."""
        self._watchdog_from_s = now_s
        self._mode = Command.SPEED_STOP

    def tick(self, now_s: float, dt_s: float) -> None:
        """Run one period of the program's loop at controller time ``now_s`` [s]."""
        p, r, regs = self.params, self.params.registers, self._regs
        last_write = max(regs.input_updated_s.get(r.watchdog_variable, -1.0), self._watchdog_from_s)
        if now_s - last_write > 1.0 / p.watchdog_min_hz:
            self._backend.set_velocity_target(ZERO6, self._accel)
            self._on_stop(
                f"RTDE watchdog: {r.watchdog_variable} not updated for"
                f" {(now_s - last_write) * 1e3:.0f} ms (min {p.watchdog_min_hz:g} Hz)"
            )
            return
        seq = regs.int_in[r.seq]
        if seq != self._last_seq:
            self._last_seq = seq
            self._apply(regs.int_in[r.command])
            self._backend.set_tool_digital_output(p.gripper_output, regs.int_in[r.gripper] == 1)
            regs.int_out[r.seq_echo] = seq
        if self._mode == Command.SPEEDJ and self._remaining_s > 0:
            self._backend.set_velocity_target(self._qd, self._accel)
            self._remaining_s -= dt_s
        else:
            if self._mode == Command.STOPJ:
                self._mode = Command.NONE
            self._backend.set_velocity_target(ZERO6, self._accel)

    def _apply(self, command: int) -> None:
        r, regs = self.params.registers, self._regs
        if command == Command.SPEEDJ:
            self._qd = tuple(regs.double_in[r.qd(j)] for j in range(6))
            self._accel = regs.double_in[r.accel]
            self._remaining_s = regs.double_in[r.time]
            self._mode = Command.SPEEDJ
        elif command == Command.STOPJ:
            self._accel = regs.double_in[r.accel]
            self._mode = Command.STOPJ
        elif command != Command.NONE:
            self._accel = regs.double_in[r.accel]
            self._mode = Command.SPEED_STOP
