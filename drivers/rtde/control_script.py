"""The URScript control program and its register contract, in one place.

The client writes commands into RTDE input registers; the program, running on the
controller, reads them every control period and moves the arm. All indices are
``base + offset``; the default base 24 puts everything in the external-client range
(24–47) so that it does not collide with fieldbus use of 0–23.

Inputs (client → controller):

====================================  ===========================================
``input_int_register_{b+0}``          command: 0 none (gripper only), 1 speedj, 2 speed stop,
                                      3 stopj; any other code is a speed stop
``input_int_register_{b+1}``          command sequence number (a new value = a new command;
                                      also the RTDE watchdog's variable)
``input_int_register_{b+2}``          gripper: 0 open, 1 closed (tool digital output)
``input_double_register_{b+0..b+5}``  speedj joint speeds qd [rad/s]
``input_double_register_{b+6}``       acceleration (speedj) or deceleration (stops) [rad/s²]
``input_double_register_{b+7}``       speedj time t [s]: without a newer command, the
                                      program decelerates to rest after t
====================================  ===========================================

Outputs (controller → client):

====================================  ===========================================
``output_int_register_{b+0}``         1 once the program runs; a stopped program leaves it
                                      as it was, so read it with ``runtime_state``
``output_int_register_{b+1}``         the sequence number of the last command applied
====================================  ===========================================

The watchdog (``rtde_set_watchdog(..., "stop")``) stops the program, and with it the
arm, when the sequence register is not written for ``1 / watchdog_min_hz`` [s]; the
client re-sends its last input package every period to keep it fed, so a silent
client means a stopped arm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

PROGRAM_NAME = "vscbf_control"
SCRIPT_VERSION = 1


class Command(IntEnum):
    """The command codes in ``input_int_register_{b+0}``."""

    NONE = 0
    SPEEDJ = 1
    SPEED_STOP = 2
    STOPJ = 3


@dataclass(frozen=True)
class RegisterMap:
    """Register indices of the contract; ``base`` is 24 (upper range) by default."""

    base: int = 24

    def __post_init__(self) -> None:
        if not 0 <= self.base <= 48 - 8:
            raise ValueError(f"register base must be in 0..40 (8 double registers), got {self.base}")

    # inputs
    @property
    def command(self) -> int:
        """``input_int_register`` index of the command code."""
        return self.base

    @property
    def seq(self) -> int:
        """``input_int_register`` index of the sequence number."""
        return self.base + 1

    @property
    def gripper(self) -> int:
        """``input_int_register`` index of the gripper state."""
        return self.base + 2

    def qd(self, joint: int) -> int:
        """``input_double_register`` index of joint speed ``joint``."""
        return self.base + joint

    @property
    def accel(self) -> int:
        """``input_double_register`` index of the acceleration."""
        return self.base + 6

    @property
    def time(self) -> int:
        """``input_double_register`` index of the speedj time."""
        return self.base + 7

    # outputs
    @property
    def ready(self) -> int:
        """``output_int_register`` index of the running flag."""
        return self.base

    @property
    def seq_echo(self) -> int:
        """``output_int_register`` index of the applied sequence number."""
        return self.base + 1

    # names
    def input_names(self) -> tuple[str, ...]:
        """Return the RTDE input recipe, in the order the client packs it."""
        ints = [f"input_int_register_{i}" for i in (self.command, self.seq, self.gripper)]
        doubles = [f"input_double_register_{self.qd(j)}" for j in range(6)]
        doubles += [f"input_double_register_{self.accel}", f"input_double_register_{self.time}"]
        return (*ints, *doubles)

    def output_names(self) -> tuple[str, ...]:
        """Return the output registers the client reads."""
        return (f"output_int_register_{self.ready}", f"output_int_register_{self.seq_echo}")

    @property
    def watchdog_variable(self) -> str:
        """The input variable that the RTDE watchdog monitors."""
        return f"input_int_register_{self.seq}"


@dataclass(frozen=True)
class ControlScriptParams:
    """What the program text depends on.

    ``period_s`` is the controller's motion period [s] (0.002 e-Series, 0.008 CB3),
    ``watchdog_min_hz`` the least rate [Hz] at which the client must write its inputs,
    ``gripper_output`` the tool digital output that drives the gripper.
    """

    registers: RegisterMap = field(default_factory=RegisterMap)
    period_s: float = 0.002
    watchdog_min_hz: float = 10.0
    gripper_output: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.period_s <= 0.1:
            raise ValueError(f"period_s must be in (0, 0.1], got {self.period_s}")
        if not 0 < self.watchdog_min_hz <= 1000:
            raise ValueError(f"watchdog_min_hz must be in (0, 1000], got {self.watchdog_min_hz}")
        if self.gripper_output not in (0, 1):
            raise ValueError(f"gripper_output must be 0 or 1, got {self.gripper_output}")


def render_control_script(params: ControlScriptParams) -> str:
    """Return the URScript program text (a ``def ... end`` program, run when received)."""
    r = params.registers
    period = f"{params.period_s:.6g}"
    qd = ", ".join(f"read_input_float_register({r.qd(j)})" for j in range(6))
    header = (
        f"# vscbf control program v{SCRIPT_VERSION}: base={r.base} period={period} "
        f"watchdog_hz={params.watchdog_min_hz:.6g} gripper_output={params.gripper_output}"
    )
    return f"""def {PROGRAM_NAME}():
  {header}
  textmsg("vscbf: control program started")
  rtde_set_watchdog("{r.watchdog_variable}", {params.watchdog_min_hz:.6g}, "stop")
  zero = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  qd = zero
  accel = 1.0
  remaining = 0.0
  mode = 0
  last_seq = read_input_integer_register({r.seq})
  write_output_integer_register({r.seq_echo}, last_seq)
  write_output_integer_register({r.ready}, 1)
  while True:
    seq = read_input_integer_register({r.seq})
    if seq != last_seq:
      last_seq = seq
      cmd = read_input_integer_register({r.command})
      if cmd == {Command.SPEEDJ:d}:
        qd = [{qd}]
        accel = read_input_float_register({r.accel})
        remaining = read_input_float_register({r.time})
        mode = {Command.SPEEDJ:d}
      elif cmd == {Command.STOPJ:d}:
        accel = read_input_float_register({r.accel})
        mode = {Command.STOPJ:d}
      elif cmd != {Command.NONE:d}:
        accel = read_input_float_register({r.accel})
        mode = {Command.SPEED_STOP:d}
      end
      set_tool_digital_out({params.gripper_output}, read_input_integer_register({r.gripper}) == 1)
      write_output_integer_register({r.seq_echo}, seq)
    end
    if mode == {Command.SPEEDJ:d} and remaining > 0:
      speedj(qd, accel, {period})
      remaining = remaining - {period}
    elif mode == {Command.STOPJ:d}:
      stopj(accel)
      mode = {Command.NONE:d}
    else:
      speedj(zero, accel, {period})
    end
  end
end
"""
