"""The service: one process, three concerns kept apart: camera driver, robot driver, control loop.

- The **camera driver** (:class:`CameraThread`) reads its source in a thread of its own
  and keeps only the newest frame (:class:`FrameSlot`), stamped with its arrival time;
  a frame that the loop never took counts as dropped.
- The **robot driver** (a :class:`~drivers.robot.RobotInterface`, the RTDE client in
  practice) streams the robot's state at 125 or 500 Hz in its own thread and feeds the
  control program's watchdog.
- The **control loop** (:meth:`Service.run`, the main thread) wakes on every new frame
  and at least every ``service.health_poll_s``. On a frame: perception, the task
  sequencer, the control core (estimators, nominal controller, safety filter), speedj.
  Between frames it checks the robot, the frames' age, commands and signals.

Fail closed: whenever the loop has no fresh, valid input (no frame for
``service.frame_timeout_s``, the target out of sight in a servo phase, invalid depth
over an obstacle, a stale or not-running robot, a core step that failed) it commands
a speed stop at once, and again while the fault lasts. Each fault and each recovery
is an event (logged, published, written to ``events.jsonl``) with its cause and the
times of detection and of the stop command.

Nothing on the control path blocks on I/O: telemetry queues (``vscbf_service.telemetry``),
logs go through a queue (``vscbf_service.runtime.logs``), the run record and the events are
written by :class:`~vscbf_service.record.run_record.BackgroundWriter`, thumbnails are drawn
and encoded by a thread of their own.

Faults and what the service does (the documented behaviour, tested in mock-robot mode):

========================  ==============================================================
frames stop               stop; resumes on the next fresh frame
markers leave the image   stop; resumes when the target is back, the task fails after
                          ``task.lost_timeout_s``
invalid depth (obstacle)  stop; resumes when the obstacle's depth is valid again
RTDE connection drops     stop through the secondary interface; exit status 3
protective stop           stop; the task fails; ``--once`` exits with status 4, else the
                          service stays up holding the arm until it is stopped
control program stopped   (its own watchdog) uploaded again, at most
                          ``service.program_restarts`` times; status 3 after
                          ``service.robot_recover_timeout_s``
SIGTERM / SIGINT          stop, STOPPING=1, run record closed; status 0 (``--once``: 128+signal
                          unless the task was done)
stop command (Zenoh)      stop; the task ends (``stopped``); status 0 (``--once``: 1)
bad configuration         refused before anything moves; status 2
========================  ==============================================================
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from drivers.camera.source import CameraSource
from drivers.robot import RobotInterface, RobotMode, RobotState, RuntimeState, SafetyMode
from vscbf_service.config import VscbfConfig
from vscbf_service.control.core import ControlCore, ControlStep
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.errors import RobotConnectionError, VscbfError
from vscbf_service.frame import Frame
from vscbf_service.perception import Outcome, Perception, PerceptionConfig, PerceptionResult
from vscbf_service.perception.end_effector import EndEffectorPixel, SelfMask
from vscbf_service.perception.marker_search import BackgroundMarkerSearch
from vscbf_service.perception.measurements import obstacle_measurements
from vscbf_service.record.run_dir import SUMMARY_FILE, write_run_metadata
from vscbf_service.record.run_record import RECORD_FILE, BackgroundWriter
from vscbf_service.runtime.camera_thread import CameraThread, FrameSlot
from vscbf_service.runtime.sdnotify import SystemdNotifier
from vscbf_service.task.sequencer import FINAL_PHASES, TaskSequencer, TaskStep
from vscbf_service.telemetry import Command, CycleContext, TelemetryPublisher
from vscbf_service.telemetry.thumbnail import ImageWorker

log = logging.getLogger("vscbf.service")

EVENTS_FILE = "events.jsonl"

#: exit statuses of :meth:`Service.run`
EXIT_OK = 0
EXIT_TASK_FAILED = 1
EXIT_CONFIG = 2
EXIT_ROBOT_LOST = 3
EXIT_PROTECTIVE_STOP = 4

#: faults that a good cycle clears
_CYCLE_FAULTS = frozenset({
    "target_lost", "invalid_depth", "measurement_refused", "filter_failed", "robot_command",
    "frames_stale", "camera_error",
})
_WATCHDOG_TOLERATED = frozenset({"target_lost", "invalid_depth", "protective_stop"})
_ROBOT_FAULTS = frozenset({"robot_stale", "robot_not_running", "protective_stop"})
_MOVABLE = frozenset({SafetyMode.NORMAL, SafetyMode.REDUCED})
_PROTECTIVE = frozenset({
    SafetyMode.PROTECTIVE_STOP, SafetyMode.ROBOT_EMERGENCY_STOP, SafetyMode.SYSTEM_EMERGENCY_STOP,
    SafetyMode.SAFEGUARD_STOP, SafetyMode.VIOLATION, SafetyMode.FAULT,
})


# --------------------------------------------------------------------------- the loop


@dataclass
class Fault:
    """An ongoing fault: its kind, cause, and when it was detected and the stop sent (monotonic [s])."""

    kind: str
    cause: str
    detected_s: float
    stop_sent_s: float = math.nan


@dataclass
class ServiceStats:
    """Counters and per-cycle latencies of a run."""

    cycles: int = 0
    stops: int = 0
    min_h: float = math.inf
    latencies_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    faults: dict[str, int] = field(default_factory=dict)


class Service:
    """The long-running control service (see the module docstring).

    ``camera`` must be open and started, ``robot`` connected. ``run_dir`` receives the
    run record, the events, the config and the summary. ``telemetry`` and ``notifier``
    are optional (None: not published, not notified). ``once``: return when the task
    is over. ``pace_hz``: pace an on-demand camera (the MuJoCo one) at this rate.
    """

    def __init__(
        self,
        cfg: VscbfConfig,
        camera: CameraSource,
        robot: RobotInterface,
        run_dir: Path,
        *,
        telemetry: TelemetryPublisher | None = None,
        notifier: SystemdNotifier | None = None,
        once: bool = False,
        pace_hz: float | None = None,
        obstacle_names: dict[int, str] | None = None,
        marker_ids: tuple[int, int, tuple[int, ...]] = (0, 1, (2, 3, 4, 5)),
        clock: Callable[[], float] = time.monotonic,
    ):
        self.cfg = cfg
        self.camera = camera
        self.robot = robot
        self.run_dir = Path(run_dir)
        self.telemetry = telemetry
        self.notifier = notifier if notifier is not None else SystemdNotifier(environ={})
        self.once = once
        self.clock = clock
        self.kin = UR3Kinematics(cfg.robot.flange_frame)
        self.core = ControlCore(cfg, self.kin)
        target_id, place_id, obstacle_ids = marker_ids
        perception_cfg = PerceptionConfig()
        self.marker_search = (BackgroundMarkerSearch(perception_cfg)
                              if cfg.service.marker_search == "background" else None)
        self.perception = Perception(target_id, place_id, obstacle_ids, perception_cfg,
                                     searcher=self.marker_search)
        self.obstacle_names = obstacle_names or {i: f"obstacle_{i}" for i in obstacle_ids}
        self.size_px = (cfg.camera.width_px, cfg.camera.height_px)
        self.task = TaskSequencer(cfg, self.kin, self.size_px)
        self.slot = FrameSlot()
        self.camera_thread = CameraThread(camera, self.slot, pace_hz=pace_hz, clock=clock)
        self.writer = BackgroundWriter(self.run_dir)
        self.images = ImageWorker(telemetry, cfg.camera.end_effector_px) if telemetry is not None else None
        cam = cfg.camera
        #: y_ξ: measured from the gripper's fiducial over the first frames (the arm held), or given
        self.end_effector = EndEffectorPixel(cam.end_effector_fiducial_id, cam.end_effector_frames,
                                             cam.end_effector_tolerance_px, cam.end_effector_px)
        self._calibration_frames: list[Frame] = []
        self._calibration_tries = 0
        self.stats = ServiceStats()
        self.fault: Fault | None = None
        self.paused = False
        self.exit_status: int | None = None
        self.end_reason = ""
        self._stop_signal: int | None = None
        self._stop_cause = ""
        self._t0 = clock()
        self._loop_started_s = self._t0
        self._task_time_s = 0.0
        self._last_cycle_s: float | None = None
        self._gripper: bool | None = None
        self._moving = False
        self._last_stop_s = -math.inf
        self._event_seq = 0
        self._restarts = 0
        self._last_restart_s = -math.inf
        self.dt = 1.0 / cfg.loop.rate_hz

    # ---------------------------------------------------------------- outside requests

    def request_stop(self, cause: str, signum: int | None = None) -> None:
        """Ask the loop to stop the arm and end (thread- and signal-safe)."""
        if signum is not None:
            self._stop_signal = signum
        self._stop_cause = self._stop_cause or cause
        self.slot.wake()

    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT request a stop (main thread only)."""
        def handler(signum: int, _frame: FrameType | None) -> None:
            self.request_stop(f"signal {signal.Signals(signum).name}", signum)

        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, handler)

    # ---------------------------------------------------------------- events

    def now_s(self) -> float:
        """Service time [s] since start."""
        return self.clock() - self._t0

    def event(self, kind: str, message: str, *, level: str = "info", **data: Any) -> None:
        """Log, publish and record one event."""
        t = self.now_s()
        fields = {"kind": kind, "cause": message, "task_state": self.task.phase, **data}
        log.log(logging.getLevelName(level.upper()), "%s: %s", kind, message, extra={"event": fields})
        record = {"t_s": t, "seq": self._event_seq, "kind": kind, "level": level, "message": message,
                  "task_state": self.task.phase, "data": data}
        self._event_seq += 1
        self.writer.write(EVENTS_FILE, record)
        if self.telemetry is not None:
            self.telemetry.publish_event(kind, message, level=level, t_s=t,
                                         data={"task_state": self.task.phase, **data})

    # ---------------------------------------------------------------- stopping

    def _stop_arm(self, cause: str) -> float:
        """Command a speed stop now; returns when it was sent (monotonic [s], NaN if it could not be)."""
        self._moving = False
        self._last_stop_s = self.clock()
        self.stats.stops += 1
        try:
            self.robot.speed_stop(self.cfg.service.stop_decel_rad_s2)
        except (RobotConnectionError, VscbfError) as error:
            log.warning("speed stop not sent (%s): %s", cause, error)
            return self._stop_out_of_band(cause)
        self.core.command_applied(np.zeros(6))
        return self.clock()

    def _stop_out_of_band(self, cause: str) -> float:
        self._moving = False
        stop = getattr(self.robot, "stop_out_of_band", None)
        if stop is None:
            return math.nan
        try:
            stop(self.cfg.service.stop_decel_rad_s2)
        except (RobotConnectionError, VscbfError, OSError) as error:
            log.error("out-of-band stop failed (%s): %s", cause, error)
            return math.nan
        return self.clock()

    def _enter_fault(self, kind: str, cause: str, detected_s: float) -> None:
        """Stop the arm for a fault (once per episode, repeated every 0.2 s while it lasts)."""
        if self.fault is not None and self.fault.kind == kind:
            if self.clock() - self._last_stop_s > 0.2:
                self._stop_arm(cause)
            return
        sent = self._stop_arm(cause)
        self.fault = Fault(kind, cause, detected_s, sent)
        self.stats.faults[kind] = self.stats.faults.get(kind, 0) + 1
        self.event("fault", cause, level="warning", fault=kind,
                   detected_s=detected_s - self._t0, stop_sent_s=sent - self._t0,
                   detection_to_stop_ms=(sent - detected_s) * 1e3)
        self._status()

    def _clear_fault(self) -> None:
        if self.fault is not None:
            self.event("recovered", f"{self.fault.kind} cleared", fault=self.fault.kind,
                       lasted_s=self.clock() - self.fault.detected_s)
            self.fault = None
            self._status()

    def _status(self) -> None:
        if self.telemetry is not None:
            self.telemetry.set_status(
                task_state=self.task.phase, paused=self.paused,
                fault=None if self.fault is None else {"kind": self.fault.kind, "cause": self.fault.cause},
                cycles=self.stats.cycles, frames_dropped=self.slot.dropped, min_h_m=self.stats.min_h,
            )
        self.notifier.status(
            f"{self.task.phase}{' (paused)' if self.paused else ''}"
            f"{'' if self.fault is None else ' fault: ' + self.fault.kind}"
        )

    # ---------------------------------------------------------------- the run

    def run(self) -> int:
        """Run until the task is over (``once``), a stop is requested or the robot is lost; the status."""
        write_run_metadata(self.run_dir, self.cfg, command="run", once=self.once, camera=self.camera.name)
        if self.telemetry is not None:
            from vscbf_service.record.run_dir import config_as_dict

            self.telemetry.set_config(config_as_dict(self.cfg))
        self.camera_thread.start_reading()
        self.event("started", f"service started: camera {self.camera.name}, run directory {self.run_dir}",
                   run_dir=str(self.run_dir))
        self.notifier.ready(f"running: {self.task.phase}")
        self._status()
        if self.marker_search is not None:
            self.marker_search.start()  # before _realtime: it must not inherit SCHED_FIFO
        self._realtime()
        switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(self.cfg.service.gil_switch_interval_s)
        try:
            status = self.exit_status = self._loop()
        except BaseException as error:  # a bug: stop the arm, keep the record, re-raise
            self._stop_arm(f"internal error: {error}")
            self.event("error", f"{type(error).__name__}: {error}", level="error")
            self.exit_status = EXIT_TASK_FAILED
            raise
        finally:
            sys.setswitchinterval(switch_interval_s)
            self._shutdown()
        return status

    def _realtime(self) -> None:
        """Real-time priority and CPUs for this (the loop's) thread, locked memory, as configured."""
        svc = self.cfg.service
        if svc.loop_cpus:
            try:  # pid 0: the calling thread only
                os.sched_setaffinity(0, set(svc.loop_cpus))
            except (OSError, ValueError) as error:
                self.event("realtime", f"CPU affinity {list(svc.loop_cpus)} refused: {error}",
                           level="warning")
            else:
                self.event("realtime", f"control loop pinned to CPUs {sorted(svc.loop_cpus)}")
        if svc.lock_memory:
            import ctypes
            import ctypes.util

            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(1 | 2) != 0:  # MCL_CURRENT | MCL_FUTURE
                err = ctypes.get_errno()
                self.event("realtime", f"mlockall failed: {os.strerror(err)} (LimitMEMLOCK?)",
                           level="warning")
        if svc.realtime_priority > 0:
            try:  # pid 0: the calling thread only; threads started earlier keep their policy
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(svc.realtime_priority))
            except (OSError, AttributeError) as error:
                self.event("realtime", f"SCHED_FIFO {svc.realtime_priority} refused: {error} (LimitRTPRIO?)",
                           level="warning")
            else:
                self.event("realtime", f"control loop at SCHED_FIFO priority {svc.realtime_priority}")

    def _loop(self) -> int:
        svc = self.cfg.service
        self._loop_started_s = self.clock()
        while True:
            got = self.slot.take(svc.health_poll_s)
            now = self.clock()
            if (status := self._check_requests()) is not None:
                return status
            if (status := self._check_robot(now)) is not None:
                return status
            if got is None:
                self._check_frames(now)
                if self.slot.ended and self.fault is None:
                    self._enter_fault("camera_ended", "the camera source ended (end of the recording)", now)
                    if self.once or self.task.finished:
                        self.task.fail("camera source ended", self._task_time_s)
                        self._drain_task_events()
                        return self._final_status()
                self._watchdog(now)
                continue
            frame, arrival_s, joints = got
            if self.fault is not None and self.fault.kind in ("frames_stale", "camera_error"):
                self._clear_fault()
            if self.fault is not None and self.fault.kind in _ROBOT_FAULTS:
                self._watchdog(now)
                continue  # no command while the robot cannot take one; the frame is dropped
            self._cycle(frame, arrival_s, joints)
            if self.marker_search is not None:  # its command is out: search it for new markers
                self.marker_search.offer(frame, self.perception.tracked)
            self._watchdog(self.clock())
            if self.task.finished and self.once:
                return self._final_status()

    def _final_status(self) -> int:
        if self.task.phase == "done" and self.stats.min_h >= 0.0:
            self.end_reason = "task done"
            return EXIT_OK
        self.end_reason = self.task.failure or ("min h < 0" if self.stats.min_h < 0 else self.task.phase)
        return EXIT_TASK_FAILED

    def _check_requests(self) -> int | None:
        if self.telemetry is not None:
            # one command a pass: a stop stays pending in the inbox ("stop always wins")
            cmd = self.telemetry.poll_command()
            if cmd is Command.STOP:
                self.request_stop("stop command")
            elif cmd is Command.PAUSE and not self.paused:
                self.paused = True
                self._stop_arm("paused")
                self.event("paused", "pause command")
                self._status()
            elif cmd is Command.RESUME and self.paused:
                self.paused = False
                self.event("resumed", "resume command")
                self._status()
        if not self._stop_cause:
            return None
        detected = self.clock()
        sent = self._stop_arm(self._stop_cause)
        self.event("stop", self._stop_cause, stop_sent_s=sent - self._t0,
                   detection_to_stop_ms=(sent - detected) * 1e3)
        if self._stop_signal is not None:
            self.end_reason = self._stop_cause
            if self.once and self.task.phase != "done":
                return 128 + self._stop_signal
            return EXIT_OK
        if not self.task.finished:
            self.task.stop("stopped by command", self._task_time_s)
            self._drain_task_events()
        self.end_reason = self._stop_cause
        return EXIT_TASK_FAILED if self.once and self.task.phase != "done" else EXIT_OK

    def _check_robot(self, now: float) -> int | None:
        error = getattr(self.robot, "connection_error", None)
        if error is not None:
            sent = self._stop_out_of_band(str(error))
            self.event("robot_lost", f"RTDE connection lost: {error}", level="error",
                       stop_sent_s=sent - self._t0, detection_to_stop_ms=(sent - now) * 1e3,
                       stop="secondary interface")
            self.end_reason = f"robot connection lost: {error}"
            if not self.task.finished:
                self.task.fail(self.end_reason, self._task_time_s)
                self._drain_task_events()
            return EXIT_ROBOT_LOST
        state = self.robot.latest_state()
        if state is None or now - state.received_monotonic_s > self.cfg.service.robot_state_timeout_s:
            age = math.inf if state is None else now - state.received_monotonic_s
            self._enter_fault("robot_stale", f"robot state {age * 1e3:.0f} ms old", now)
            return None
        if state.safety_mode in _PROTECTIVE:
            if self.fault is None or self.fault.kind != "protective_stop":
                self._enter_fault("protective_stop", f"robot in {SafetyMode(state.safety_mode).name}", now)
                self.task.fail(f"protective stop ({SafetyMode(state.safety_mode).name})", self._task_time_s)
                self._drain_task_events()
            if self.once:
                self.end_reason = "protective stop"
                return EXIT_PROTECTIVE_STOP
            return None
        if not state.is_running_normally():
            self._enter_fault("robot_not_running", state.why_not_running(), now)
            return self._restart_program(state, now)
        if self.fault is not None and self.fault.kind in ("robot_stale", "robot_not_running"):
            self._clear_fault()
        return None

    def _restart_program(self, state: RobotState, now: float) -> int | None:
        """Start the control program again when only it stopped; give up after a while (status 3).

        The program stops itself when its watchdog starves (the loop stalled); with the arm
        powered, released and safety-normal the service uploads it again, at most
        ``service.program_restarts`` times, once a second.
        """
        assert self.fault is not None
        svc = self.cfg.service
        restartable = (state.robot_mode == RobotMode.RUNNING and state.safety_mode in _MOVABLE
                       and (state.runtime_state != RuntimeState.PLAYING or not state.program_running))
        start = getattr(self.robot, "start_program", None)
        if restartable and start is not None and self._restarts < svc.program_restarts \
                and now - self._last_restart_s > 1.0:
            self._restarts += 1
            self._last_restart_s = now
            self.event("program_restart", f"control program not running ({state.why_not_running()}): "
                       f"starting it again ({self._restarts}/{svc.program_restarts})", level="warning")
            try:
                start()
            except VscbfError as error:
                log.warning("control program restart failed: %s", error)
            return None
        if now - self.fault.detected_s > svc.robot_recover_timeout_s:
            why = state.why_not_running()
            self.end_reason = f"robot not commandable for {svc.robot_recover_timeout_s:g} s: {why}"
            self.event("robot_lost", self.end_reason, level="error")
            if not self.task.finished:
                self.task.fail(self.end_reason, self._task_time_s)
                self._drain_task_events()
            return EXIT_ROBOT_LOST
        return None

    def _check_frames(self, now: float) -> None:
        last = self.slot.last_arrival_s
        age = now - (self._loop_started_s if math.isnan(last) else last)
        if age <= self.cfg.service.frame_timeout_s:
            return
        if self.fault is not None and self.fault.kind not in ("frames_stale", "camera_error"):
            return  # already stopped for another fault
        if self.slot.error:
            self._enter_fault("camera_error", f"camera: {self.slot.error}", now)
        elif self._moving or self.fault is None:
            cause = f"no frame {'yet, ' if math.isnan(last) else ''}for {age * 1e3:.0f} ms"
            self._enter_fault("frames_stale", cause, now)

    def _watchdog(self, now: float) -> None:
        """Feed systemd's watchdog while the loop is healthy.

        Healthy: no fault, or one that the loop handles by design while the rest works
        (the target out of view, invalid depth, a protective stop it holds through). A
        camera that delivers nothing, a stale robot link or a control program that will
        not run starve it, and systemd restarts the service after ``WatchdogSec``.
        """
        if self.fault is None or self.fault.kind in _WATCHDOG_TOLERATED:
            self.notifier.watchdog_if_due(now)

    # ---------------------------------------------------------------- one cycle

    def _cycle(self, frame: Frame, arrival_s: float, joints_rad: tuple[float, ...] | None = None) -> None:
        state = self.robot.latest_state()
        if state is None:  # pragma: no cover - _check_robot ran just before
            return
        # The joint angles the image was taken at: the camera's own (the MuJoCo camera
        # knows them), else the robot's state when the frame arrived; the newest state is
        # up to a frame period later and the arm has moved since.
        if joints_rad is not None:
            q = np.asarray(joints_rad, dtype=float)
        else:
            state_at = getattr(self.robot, "state_at", None)
            at = state_at(arrival_s) if state_at is not None else None
            q = np.asarray((at or state).q_rad, dtype=float)
        t0 = self.clock()
        dt = self.dt if self._last_cycle_s is None else min(max(t0 - self._last_cycle_s, 0.5 * self.dt),
                                                             2.0 * self.dt)
        self._last_cycle_s = t0
        result = self.perception(frame)
        if not self._end_effector(frame, result):
            return
        obstacles = obstacle_measurements(result, self.obstacle_names, self.size_px)
        bad_depth = [self.obstacle_names[o.marker_id] for o in result.obstacles
                     if o.outcome is Outcome.MISSING_DEPTH]
        if self.paused or self.task.finished:
            try:
                step = self.core.step(q, dt, None, obstacles, phase=self.task.phase)
            except VscbfError as error:
                step = self._idle_step(self.task.phase, str(error))
            why = "paused" if self.paused else ""
            self._after(frame, arrival_s, state, result, None, step, np.zeros(6), why, None, obstacles, t0)
            if self._moving:
                self._stop_arm("holding")
            return
        self._task_time_s += dt
        plan = self.task.step(self._task_time_s, q, result, frame)
        self._drain_task_events()
        if plan.reset_target:
            self.core.reset_target()
        if plan.gripper is not None and plan.gripper != self._gripper:
            try:
                self.robot.set_gripper(plan.gripper)
                self._gripper = plan.gripper
                self.event("gripper", "closed" if plan.gripper else "opened")
            except (RobotConnectionError, VscbfError) as error:
                self._enter_fault("robot_command", f"gripper command failed: {error}", self.clock())
                return
        reason, fault_kind = "", ""
        if bad_depth:
            reason, fault_kind = f"invalid depth over {', '.join(bad_depth)}", "invalid_depth"
        elif plan.needs_target and plan.target is None:
            outcome = self.task.features.point(result).outcome.value
            reason, fault_kind = f"{plan.phase}: target not measured ({outcome})", "target_lost"
        stopped_first = bool(reason)
        if stopped_first:  # the stop goes out now; the step below is only for the record
            self._enter_fault(fault_kind, reason, self.clock())
        # the joint speeds that moved the camera are the measured ones (speedj ramps at a
        # finite acceleration; a stop or a protective halt changes them), not the last command
        self.core.command_applied(np.asarray(state.qd_rad_s, dtype=float))
        try:
            if reason:  # h of what is visible, for the record; the command is a stop
                step = self.core.step(q, dt, None, obstacles, u_reference=np.zeros(6), phase=plan.phase)
            else:
                step = self.core.step(q, dt, plan.target, obstacles, y_d_px=plan.y_d_px,
                                      u_reference=plan.u_reference_rad_s, phase=plan.phase)
                if not step.ok:
                    reason, fault_kind = step.reason or "safety filter failed", "filter_failed"
        except VscbfError as error:
            step = self._idle_step(plan.phase, str(error))
            if not reason:
                reason, fault_kind = f"{type(error).__name__}: {error}", "measurement_refused"
        u = np.zeros(6)
        if reason:
            if not stopped_first:
                self._enter_fault(fault_kind, reason, self.clock())
        else:
            u = np.asarray(step.u, dtype=float)
            try:
                rt = self.cfg.rtde
                self.robot.speedj(u.tolist(), rt.speedj_acceleration_rad_s2, rt.speedj_time_s)
                self._moving = bool(np.any(u))
            except (RobotConnectionError, VscbfError) as error:
                self._enter_fault("robot_command", f"speedj refused: {error}", self.clock())
                u = np.zeros(6)
            else:
                if self.fault is not None and self.fault.kind in _CYCLE_FAULTS:
                    self._clear_fault()
        self._after(frame, arrival_s, state, result, plan, step, u, reason, plan.target, obstacles, t0)

    def _end_effector(self, frame: Frame, result: PerceptionResult) -> bool:
        """Measure y_ξ over the first frames (the arm held still), then check every sighting.

        False: the cycle ends here (still measuring, or a fault: the fiducial's sightings
        spread beyond the tolerance, it is not seen, or it moved: the camera slipped).
        """
        ee, cam = self.end_effector, self.cfg.camera
        tol = cam.end_effector_tolerance_px
        reading = ee.observe(result.detections)
        if reading.status == "given" and self.perception.self_mask is None and cam.self_mask_depth_m > 0:
            if len(self._calibration_frames) < cam.end_effector_frames:
                self._calibration_frames.append(frame)
                if self._moving:
                    self._stop_arm("measuring the gripper's silhouette")
                return False
            self._take_self_mask()
            return True
        if reading.status == "measured":
            self._calibration_frames.append(frame)
            assert reading.y_px is not None
            self.core.set_end_effector_px(reading.y_px)
            if self.images is not None:
                self.images.end_effector_px = tuple(float(v) for v in reading.y_px)
            self._take_self_mask()
            self.event("end_effector", f"y_xi measured: ({reading.y_px[0]:.2f}, {reading.y_px[1]:.2f}) px, "
                       f"spread {reading.spread_px:.2f} px over {reading.sightings} frames",
                       y_xi_px=reading.y_px, spread_px=reading.spread_px, frames=reading.sightings)
            return False  # the next frame starts the task
        if reading.status in ("measuring", "unseen", "spread") and not ee.measured:
            self._calibration_tries += 1
            if self._moving:
                self._stop_arm("measuring y_xi")
            if reading.status == "measuring":
                self._calibration_frames.append(frame)
            if reading.fault:
                self._end_effector_fault("end_effector_spread", reading.cause(tol))
            elif self._calibration_tries > 3 * cam.end_effector_frames:
                self._end_effector_fault(
                    "end_effector_unseen",
                    f"the gripper's fiducial (id {ee.fiducial_id}) was seen fully in {reading.sightings} of "
                    f"{self._calibration_tries} frames, {cam.end_effector_frames} needed to measure y_xi")
            return False
        if reading.status == "slipped":
            self._end_effector_fault("end_effector_slipped", reading.cause(tol))
            return False
        return True

    def _take_self_mask(self) -> None:
        depth = self.cfg.camera.self_mask_depth_m
        if depth > 0 and self._calibration_frames:
            self.perception.self_mask = SelfMask.from_frames(self._calibration_frames, depth)
        self._calibration_frames = []

    def _end_effector_fault(self, kind: str, cause: str) -> None:
        """y_ξ cannot be trusted: stop, an event with the cause, and the task fails."""
        self._enter_fault(kind, cause, self.clock())
        if not self.task.finished:
            self.task.fail(cause, self._task_time_s)
            self._drain_task_events()

    def _idle_step(self, phase: str, reason: str) -> ControlStep:
        """A zero command that reports no constraint (a cycle whose inputs were refused)."""
        zero = np.zeros(6)
        return ControlStep(
            u=zero, u_nom=zero, ok=False, reason=reason, mode=self.cfg.filter.mode, phase=phase, dy_px=None,
            constraints=(), solver_status="", solve_time_s=0.0, solver_iterations=0, scaled_by=1.0, slack=0.0,
            target=None, obstacles={},
        )

    def _after(self, frame: Frame, arrival_s: float, state: RobotState, result: PerceptionResult,
               plan: TaskStep | None, step: ControlStep | None, u: np.ndarray, reason: str, target: Any,
               obstacles: dict[str, Any], t0: float) -> None:
        done_s = self.clock()
        latency = done_s - arrival_s
        st = self.stats
        st.cycles += 1
        st.latencies_s.append(latency)
        st.compute_s.append(done_s - t0)
        h = step.h if step is not None else {}
        if h:
            st.min_h = min(st.min_h, min(h.values()))
        y = None if target is None else np.asarray(target.y_px, dtype=float)
        y_d = None if plan is None or plan.y_d_px is None else np.asarray(plan.y_d_px, dtype=float)
        dy = None if y is None or y_d is None else y - y_d
        self.writer.write(RECORD_FILE, {
            "t_s": self.now_s(),
            "phase": self.task.phase,
            "q_rad": state.q_rad,
            "y_px": y,
            "y_d_px": y_d,
            "dy_px": dy,
            "h_m": h,
            "fov_h_px": {c.name: c.h for c in step.fov} if step is not None else {},
            "u_nom_rad_s": step.u_nom if step is not None else np.zeros(6),
            "u_rad_s": u,
            "theta_rel_err": None,
            "clearance_m": None,
            "clearance_per_obstacle_m": {},
            "ok": not reason,
            "reason": reason,
            "solver_status": step.solver_status if step is not None else "",
            "slack": step.slack if step is not None else 0.0,
            "target_outcome": self.task.features.point(result).outcome.value,
            "latency_ms": latency * 1e3,
            "frame_number": frame.frame_number,
            "fault": None if self.fault is None else self.fault.kind,
        })
        if self.telemetry is not None and step is not None:
            self.telemetry.publish_state(step._replace(u=u), CycleContext(
                self.now_s(), self.task.phase, np.asarray(state.q_rad), y, y_d, latency))
            if self.images is not None and self.telemetry.image_due():
                self.images.offer(frame, result, y, y_d, obstacles, self.now_s())

    def _drain_task_events(self) -> None:
        for ev in self.task.drain_events():
            level = "error" if ev.kind == "failed" else "info"
            self.event(ev.kind, f"{ev.previous or '-'} -> {ev.phase}: {ev.cause}", level=level,
                       phase=ev.phase, previous=ev.previous, task_time_s=ev.t_s)
            self._status()
            if ev.phase in FINAL_PHASES and self._moving:
                self._stop_arm(ev.cause)

    # ---------------------------------------------------------------- the end

    def summary(self) -> dict[str, Any]:
        """The run's summary (also written to ``summary.json``)."""
        lat = np.array(self.stats.latencies_s) * 1e3
        comp = np.array(self.stats.compute_s) * 1e3
        return {
            "task_state": self.task.phase,
            "completed": self.task.phase == "done",
            "failure": self.task.failure,
            "end_reason": self.end_reason,
            "exit_status": self.exit_status,
            "min_h": self.stats.min_h,
            "cycles": self.stats.cycles,
            "stops": self.stats.stops,
            "faults": dict(self.stats.faults),
            "frames_received": self.slot.received,
            "frames_dropped": self.slot.dropped,
            "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else math.nan,
            "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else math.nan,
            "compute_p50_ms": float(np.percentile(comp, 50)) if comp.size else math.nan,
            "servo": {
                k: {"final_error_px": e, "time_to_goal_s": t} for k, (e, t) in self.task.servo_results.items()
            },
            "run_time_s": self.now_s(),
            "record_lines_dropped": self.writer.dropped,
            # whole-frame marker searches: in the loop (tracking failed, or inline ones) and
            # on the background worker (service.marker_search)
            "loop_whole_frame_searches": self.perception.whole_frame_searches,
            "background_searches": 0 if self.marker_search is None else self.marker_search.searches,
        }

    def abandon(self, reason: str) -> None:
        """Give up before :meth:`run` (start-up failed): stop the threads, keep the record."""
        self.end_reason = reason
        self.exit_status = EXIT_ROBOT_LOST
        self.event("start_failed", reason, level="error")
        self.camera_thread.stop()
        if self.marker_search is not None:
            self.marker_search.close()
        if self.images is not None:
            self.images.close()
        self.writer.close()

    def _shutdown(self) -> None:
        import json

        from vscbf_service.jsonable import jsonable

        self.notifier.stopping(f"stopping: {self.end_reason or self.task.phase}")
        if self._moving or self.fault is None:
            with contextlib.suppress(RobotConnectionError, VscbfError):
                self.robot.speed_stop(self.cfg.service.stop_decel_rad_s2)
        self.camera_thread.stop()
        if self.marker_search is not None:
            self.marker_search.close()
        if self.images is not None:
            self.images.close()
        if self.telemetry is not None:  # the final task state, for monitors (the loop has ended)
            state = self.robot.latest_state()
            q = np.asarray(state.q_rad, dtype=float) if state is not None else np.zeros(6)
            self.telemetry.publish_state(self._idle_step(self.task.phase, self.end_reason),
                                         CycleContext(self.now_s(), self.task.phase, q, None, None, 0.0))
        summary = self.summary()
        self.event("exit", f"service exits: {self.end_reason or self.task.phase}",
                   completed=summary["completed"], min_h=summary["min_h"])
        self.writer.close()
        (self.run_dir / SUMMARY_FILE).write_text(json.dumps(jsonable(summary), indent=2))
