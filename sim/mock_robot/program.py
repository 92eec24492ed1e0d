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

from sim.mock_robot.builtins import Builtins, ControllerIO
from sim.mock_robot.interpreter import Interpreter, compile_program
from sim.mock_robot.motion import Kinematics, MotionController
from sim.mock_robot.registers import Registers
from sim.mock_robot.urscript import URScriptError

__all__ = ["Registers", "RunningProgram"]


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
        #: the cost of the last step (threads and motion, not the physics): the CPU time of
        #: the stepping thread [s], which preemption by other processes does not inflate,
        #: and the wall time it took [s]
        self.last_step_s = 0.0
        self.last_step_wall_s = 0.0

    def step(self) -> None:
        """One controller step: the threads, then the motion they command."""
        t0, c0 = time.perf_counter(), time.thread_time()
        self.interpreter.step()
        if not self.interpreter.finished:
            self.motions.step()
        self.last_step_s = time.thread_time() - c0
        self.last_step_wall_s = time.perf_counter() - t0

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
