"""The controller's registers, and one run of a URScript program on the mock.

:class:`RunningProgram` is a program compiled by :mod:`sim.mock_robot.interpreter`
with its built-ins bound to the controller; :meth:`RunningProgram.step` runs one
controller step of it (its threads, then the motion of the step). Nothing here
recognises a program by its text: the project's own control program
(``drivers.rtde.control_script``) and ur_rtde's run through the same interpreter.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from sim.mock_robot.builtins import Builtins, ControllerIO
from sim.mock_robot.interpreter import Interpreter, compile_program
from sim.mock_robot.motion import Kinematics, MotionController
from sim.mock_robot.urscript import URScriptError


@dataclass
class Registers:
    """The controller's RTDE registers and when each input was last written.

    ``input_updated_s`` maps an input name to the controller time of its last update
    [s]; the watchdog reads it. Bit registers: 0-63 are the fieldbus/controller range
    (``input_bit_registers0_to_31`` / ``32_to_63``), 64-127 the external clients'.
    """

    int_in: list[int]
    double_in: list[float]
    int_out: list[int]
    double_out: list[float]
    input_updated_s: dict[str, float]
    bit_in: list[bool]
    bit_out: list[bool]

    @classmethod
    def zeros(cls) -> Registers:
        """All registers zero, nothing written yet."""
        return cls([0] * 48, [0.0] * 48, [0] * 48, [0.0] * 48, {}, [False] * 128, [False] * 128)


class RunningProgram:
    """A compiled program bound to a controller; raise URScriptSyntaxError if it does not compile.

    ``on_finish(error)`` is called when the program ends by itself (its main thread
    finished, ``halt``, or a runtime error).
    """

    def __init__(self, text: str, io: ControllerIO, kinematics: Kinematics, motions: MotionController,
                 on_finish: Callable[[URScriptError | None], None]):
        self.builtins = Builtins(io, kinematics, motions)
        self.motions = motions
        self.interpreter: Interpreter = compile_program(text, self.builtins, on_finish)
        self.name = self.interpreter.name
        #: the cost of the last step [s] (threads and motion, not the physics)
        self.last_step_s = 0.0

    def step(self) -> None:
        """One controller step: the threads, then the motion they command."""
        t0 = time.perf_counter()
        self.interpreter.step()
        if not self.interpreter.finished:
            self.motions.step()
        self.last_step_s = time.perf_counter() - t0

    @property
    def finished(self) -> bool:
        """The program ended (by itself or stopped)."""
        return self.interpreter.finished

    def stop(self, error: URScriptError | None = None) -> None:
        """End it now (no callback)."""
        self.interpreter.stop(error)

    def close(self) -> None:
        """Unwind its threads (from the thread that steps it)."""
        self.interpreter.close()
