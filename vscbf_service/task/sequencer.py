"""The task sequence: excitation, servo to y_d1, grasp, servo to y_d2, release, done.

:class:`TaskSequencer` is pure control logic (no I/O, no clock of its own): every cycle
the service hands it the task time, the joint angles and what perception found, and it
answers with what this cycle asks of the control core (:class:`TaskStep`: the phase,
the desired pixel or a reference velocity, a gripper action). Each transition is an
:class:`TaskEvent`, with its cause.

The phases (the experiment in ``sim.experiment`` runs the same ones):

1. ``excite``: joint motions about the start pose (``vscbf_service.control.excitation``) for
   ``loop.excitation_s``: informative samples for the estimators.
2. ``servo_grasp``: servo the object's feature point to y_d1 until ‖Δy‖ < ``goal_px``
   for ``hold_s``.
3. ``approach``: back-project the object marker's centre with its depth and the
   *nominal* camera, move above it and around it (tool axis down, fingers along the
   marker's edges); ``grasp``: close the gripper; ``lift``.
4. ``excite_place``: the target estimator restarts on the place marker, which is measured
   during small joint motions about the lifted pose (``task.place_excitation_s``; 0: none);
   ``servo_place``: servo it to y_d2.
5. ``lower`` onto the place marker; ``release``: open; ``retreat``: up; ``done``.

A servo phase whose target stays out of sight longer than ``lost_timeout_s``, or that
does not converge in ``servo_timeout_s``, and a move that does not arrive within
``move_timeout_s``, end the task in ``failed``; an operator's stop ends it in
``stopped``. Every scripted motion is a reference velocity that still passes through the
safety filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from vscbf_service.config import LoopConfig, TaskConfig, VscbfConfig
from vscbf_service.control.core import PointMeasurement
from vscbf_service.control.excitation import excitation_command
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.frame import Frame
from vscbf_service.perception import PerceptionResult
from vscbf_service.perception.measurements import FeatureTracker, point_measurement
from vscbf_service.task.motion import (
    back_project,
    cartesian_velocity,
    down_rotation,
    flange_yaw,
    marker_yaw_in_tool,
    rz,
)

#: the paper's desired pixels: grasp (on the object's marker) and place (on the place marker) [px]
Y_D1_PX = (461.0, 460.0)
Y_D2_PX = (359.0, 258.0)

#: the task's parameters are the ``[task]`` section
TaskSettings = TaskConfig

#: the phases in their order; ``failed`` or ``stopped`` can follow any of them
PHASES = (
    "excite", "servo_grasp", "approach", "grasp", "lift",
    "excite_place", "servo_place", "lower", "release", "retreat", "done",
)
FINAL_PHASES = frozenset({"done", "failed", "stopped"})
SERVO_PHASES = frozenset({"servo_grasp", "servo_place"})
_AFTER_MOVE = {"approach": "grasp", "lift": "excite_place", "lower": "release", "retreat": "done"}


class TaskEvent(NamedTuple):
    """A transition: ``kind`` (``phase``, ``failed``, ``stopped``, ``done``), the new phase, why, when [s]."""

    kind: str
    phase: str
    previous: str
    cause: str
    t_s: float


class TaskStep(NamedTuple):
    """What one cycle asks of the control core.

    ``target``: the tracked feature point's measurement (None when not measured);
    ``y_d_px``: the desired pixel in a servo phase (the nominal controller runs);
    ``u_reference_rad_s``: a reference velocity otherwise (the filter still applies);
    ``gripper``: True close / False open / None leave it; ``reset_target``: restart the
    target estimator (a new marker is tracked from this cycle on); ``needs_target``:
    without ``target`` this cycle has no valid input (the arm must stop).
    """

    phase: str
    target: PointMeasurement | None
    y_d_px: np.ndarray | None
    u_reference_rad_s: np.ndarray | None
    gripper: bool | None
    reset_target: bool
    needs_target: bool


@dataclass
class _Move:
    """A scripted motion through a list of flange goals (position [m], rotation)."""

    goals: list[tuple[np.ndarray, np.ndarray]]
    started_s: float


class TaskSequencer:
    """The grasp-and-place task as a state machine over cycles (see the module docstring)."""

    def __init__(self, cfg: VscbfConfig, kin: UR3Kinematics, size_px: tuple[int, int]):
        self.cfg = cfg
        self.settings: TaskConfig = cfg.task
        self.loop: LoopConfig = cfg.loop
        self.kin = kin
        self.features = FeatureTracker(size_px)
        self.phase = "excite"
        self.failure = ""
        self.events: list[TaskEvent] = []
        self._entered_s: float | None = None
        self._q_start: np.ndarray | None = None
        self._held = 0
        self._lost_since_s: float | None = None
        self._move: _Move | None = None
        self._reset_pending = False
        self._last_dy_px = math.inf
        self._q: np.ndarray | None = None
        #: the final ‖Δy‖ [px] and the time to goal [s] of each servo phase
        self.servo_results: dict[str, tuple[float, float]] = {}

    @property
    def finished(self) -> bool:
        """The task is over (done or failed)."""
        return self.phase in FINAL_PHASES

    def drain_events(self) -> list[TaskEvent]:
        """The transitions since the last call."""
        out, self.events = self.events, []
        return out

    def start_at(self, phase: str, t_s: float, cause: str = "started here") -> None:
        """Begin the task at ``phase`` (a benchmark, a resumed task); servo phases track their marker."""
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r} (phases: {', '.join(PHASES)})")
        self.features.track("place" if phase in ("excite_place", "servo_place", "lower", "release", "retreat")
                            else "object")
        self._go(phase, cause, t_s)

    def stop(self, cause: str, t_s: float) -> None:
        """End the task in ``stopped`` (an operator's stop: not a failure of the task)."""
        if self.finished:
            return
        self.failure = cause
        self._go("stopped", cause, t_s, kind="stopped")

    def fail(self, cause: str, t_s: float) -> None:
        """End the task in ``failed`` with ``cause`` (also for faults the service decides)."""
        if self.finished:
            return
        self.failure = cause
        self._go("failed", cause, t_s, kind="failed")

    def _go(self, phase: str, cause: str, t_s: float, kind: str = "phase") -> None:
        previous, self.phase = self.phase, phase
        self._entered_s = t_s
        self._q_start = None
        self._held = 0
        self._lost_since_s = None
        self._move = None
        if phase == "done":
            kind = "done"
        self.events.append(TaskEvent(kind, phase, previous, cause, t_s))

    # ---------------------------------------------------------------- the cycle

    def step(self, t_s: float, q: np.ndarray, result: PerceptionResult, frame: Frame | None) -> TaskStep:
        """The request of the cycle at task time ``t_s`` [s] with joint angles ``q`` [rad]."""
        self._q = np.array(q, dtype=float)
        if self._entered_s is None:
            self._entered_s = t_s
            self.events.append(TaskEvent("phase", self.phase, "", "task started", t_s))
        for _ in range(len(PHASES)):  # a transition may lead straight into the next phase
            phase = self.phase
            out = self._dispatch(t_s, q, result, frame)
            if out is not None:
                reset, self._reset_pending = self._reset_pending, False
                return out._replace(reset_target=reset)
            if self.phase == phase:  # pragma: no cover - every handler returns or moves on
                break
        return self._hold(None)

    def _dispatch(
        self, t_s: float, q: np.ndarray, result: PerceptionResult, frame: Frame | None
    ) -> TaskStep | None:
        p = self.phase
        if p in ("excite", "excite_place"):
            return self._excite(t_s, q, result, frame)
        if p in SERVO_PHASES:
            return self._servo(t_s, result, frame)
        if p in ("approach", "lift", "lower", "retreat"):
            return self._moving(t_s, q, result, frame)
        if p in ("grasp", "release"):
            return self._gripper(t_s, p == "grasp")
        return self._hold(None)

    def _hold(self, target: PointMeasurement | None, gripper: bool | None = None) -> TaskStep:
        return TaskStep(self.phase, target, None, np.zeros(6), gripper, False, False)

    def _excite(
        self, t_s: float, q: np.ndarray, result: PerceptionResult, frame: Frame | None
    ) -> TaskStep | None:
        assert self._entered_s is not None
        if self._q_start is None:
            self._q_start = np.array(q, dtype=float)
        first = self.phase == "excite"
        duration = self.loop.excitation_s if first else self.settings.place_excitation_s
        amplitude = (self.loop.excitation_amplitude_rad if first
                     else self.settings.place_excitation_amplitude_rad)
        elapsed = t_s - self._entered_s
        if elapsed >= duration:
            self._go("servo_grasp" if first else "servo_place", f"excitation of {duration:g} s done", t_s)
            return None
        u = excitation_command(elapsed, q, self._q_start, amplitude, duration)
        # the target is measured along: these are the samples the excitation is for
        target = self.features(self.features.point(result), frame)
        return TaskStep(self.phase, target, None, u, None, False, False)

    def _servo(self, t_s: float, result: PerceptionResult, frame: Frame | None) -> TaskStep | None:
        s = self.settings
        assert self._entered_s is not None
        y_d = np.array(s.y_d1_px if self.phase == "servo_grasp" else s.y_d2_px, dtype=float)
        target = self.features(self.features.point(result), frame)
        elapsed = t_s - self._entered_s
        if elapsed > s.servo_timeout_s:
            why = f"not converged in {s.servo_timeout_s:g} s (‖Δy‖ {self._last_dy_px:.2f} px)"
            self.fail(f"{self.phase}: {why}", t_s)
            return None
        if target is None:
            if self._lost_since_s is None:
                self._lost_since_s = t_s
            self._held = 0
            if t_s - self._lost_since_s > s.lost_timeout_s:
                self.fail(f"{self.phase}: target out of sight for more than {s.lost_timeout_s:g} s", t_s)
                return None
            return TaskStep(self.phase, None, y_d, None, None, False, True)
        self._lost_since_s = None
        self._last_dy_px = float(np.linalg.norm(target.y_px - y_d))
        self._held = self._held + 1 if self._last_dy_px < s.goal_px else 0
        if self._held * (1.0 / self.loop.rate_hz) >= s.hold_s:
            self.servo_results[self.phase] = (self._last_dy_px, elapsed - s.hold_s)
            if self.phase == "servo_grasp":
                self._start_approach(t_s, result)
            else:
                self._start_lower(t_s, result)
            return None
        return TaskStep(self.phase, target, y_d, None, None, False, True)

    def _start_approach(self, t_s: float, result: PerceptionResult) -> None:
        s = self.settings
        point = result.target
        meas = point_measurement(point)  # the marker's centre: the middle of the object's top
        if meas is None or self._q is None:
            self.fail("approach: object marker not measured", t_s)
            return
        q = self._q
        top = back_project(self.cfg, self.kin, q, meas)
        R_now, _ = self.kin.flange_pose(q)
        R_goal = down_rotation(flange_yaw(R_now)) @ rz(marker_yaw_in_tool(point))
        grip = top - R_goal @ np.array([0.0, 0.0, s.grasp_depth_in_tool_m])
        above = grip + np.array([0.0, 0.0, s.pregrasp_height_m])
        self._go("approach", f"‖Δy‖ < {s.goal_px:g} px for {s.hold_s:g} s at y_d1", t_s)
        self._move = _Move([(above, R_goal), (grip, R_goal)], t_s)

    def _start_lower(self, t_s: float, result: PerceptionResult) -> None:
        s = self.settings
        meas = point_measurement(result.place)
        if meas is None or self._q is None:
            self.fail("lower: place marker not measured", t_s)
            return
        q = self._q
        pad = back_project(self.cfg, self.kin, q, meas)
        R_now, _ = self.kin.flange_pose(q)
        R_goal = down_rotation(flange_yaw(R_now))
        goal = pad + np.array([0.0, 0.0, s.grasp_depth_in_tool_m + s.object_height_m + s.release_gap_m])
        self._go("lower", f"‖Δy‖ < {s.goal_px:g} px for {s.hold_s:g} s at y_d2", t_s)
        self._move = _Move([(goal + np.array([0.0, 0.0, 0.03]), R_goal), (goal, R_goal)], t_s)

    def _moving(
        self, t_s: float, q: np.ndarray, result: PerceptionResult, frame: Frame | None
    ) -> TaskStep | None:
        s = self.settings
        move = self._move
        if move is None:  # lift / retreat: straight up from where the flange is
            R, p = self.kin.flange_pose(q)
            rise = s.lift_m if self.phase == "lift" else s.retreat_m
            move = self._move = _Move([(p + np.array([0.0, 0.0, rise]), R)], t_s)
        if t_s - move.started_s > s.move_timeout_s:
            self.fail(f"{self.phase}: did not arrive within {s.move_timeout_s:g} s", t_s)
            return None
        p_goal, R_goal = move.goals[0]
        u, err = cartesian_velocity(self.kin, q, p_goal, R_goal, s)
        if err < s.move_tolerance_m:
            move.goals.pop(0)
            if not move.goals:
                nxt = _AFTER_MOVE[self.phase]
                self._go(nxt, f"{self.phase}: arrived within {s.move_tolerance_m * 1e3:g} mm", t_s)
                if nxt == "excite_place":
                    self.features.track("place")
                    self._reset_pending = True
                return None
            p_goal, R_goal = move.goals[0]
            u, _ = cartesian_velocity(self.kin, q, p_goal, R_goal, s)
        target = self.features(self.features.point(result), frame)  # the estimator keeps learning
        return TaskStep(self.phase, target, None, u, None, False, False)

    def _gripper(self, t_s: float, close: bool) -> TaskStep | None:
        assert self._entered_s is not None
        if t_s - self._entered_s >= self.settings.gripper_s:
            self._go("lift" if close else "retreat", f"gripper {'closed' if close else 'open'}", t_s)
            return None
        return TaskStep(self.phase, None, None, np.zeros(6), close, False, False)
