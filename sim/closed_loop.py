"""The rendered closed loop, one control cycle at a time: render, perceive, step the core, command, advance.

Every control cycle (``cfg.loop.rate_hz``, 30 Hz): render the eye-in-hand RGB-D
camera, perceive the markers, run :meth:`ControlCore.step` with every visible
obstacle, send the command through :class:`~sim.sim_robot.SimRobot` (``speedj``), and
advance the physics by one period. The safety filter is active in every phase; the
scripted motions pass through it as reference velocities. A cycle whose measurement
the core refuses, or whose step fails, commands zero velocity (fail closed) and is
recorded with its reason. The campaign (``sim.campaign``) drives
:meth:`ClosedLoop.excite` and :meth:`ClosedLoop.servo` directly for its place servo.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from drivers.robot import CommandLimits, CommandRefusedError
from sim.clearance import Clearance, ClearanceMonitor
from sim.contacts import ContactCounter
from sim.render import RgbdRenderer
from sim.scene import SceneSpec, Simulation, build_model
from sim.sim_robot import SimRobot
from sim.truth import marker_point, true_camera
from vscbf_service.config import VscbfConfig
from vscbf_service.control import camera_model as cm
from vscbf_service.control.cbf import ObstacleMeasurement
from vscbf_service.control.core import ControlCore, ControlStep, PointMeasurement
from vscbf_service.control.excitation import excitation_command
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.errors import VscbfError
from vscbf_service.frame import Frame
from vscbf_service.perception import Perception, PerceptionResult, PointResult, detect_markers
from vscbf_service.perception.end_effector import EndEffectorPixel, EndEffectorReading, SelfMask
from vscbf_service.perception.measurements import (
    FEATURE_EXTENT,
    FeatureTracker,
    obstacle_measurements,
)
from vscbf_service.record.run_record import CycleRecord, RunRecorder
from vscbf_service.task.sequencer import TaskSequencer, TaskSettings

#: the task's parameters (the service's ``[task]`` section)
ExperimentSettings = TaskSettings


# --------------------------------------------------------------------------- the loop


@dataclass
class CycleOutcome:
    """What one cycle produced (for the task's logic)."""

    perception: PerceptionResult
    target: PointMeasurement | None
    step: ControlStep | None
    clearance: Clearance
    dy_px: np.ndarray | None


#: computes a command from (loop, perception result, target) in place of the core (baselines)
Controller = Callable[["ClosedLoop", PerceptionResult, PointMeasurement | None], np.ndarray]


@dataclass
class LoopStats:
    """Per-run counters and per-frame costs [s]."""

    cycles: int = 0
    failed_cycles: int = 0
    min_h: float = math.inf
    min_clearance_m: float = math.inf
    unprotected_cycles: int = 0
    #: wall-clock cost of each cycle's stages: rendering (with any frame filter),
    #: perception (markers, depth, and the measurements made of them), control (the core's
    #: step and the command), diagnostics (true clearance, the run record), physics; and
    #: of the whole cycle
    render_s: list[float] = field(default_factory=list)
    perception_s: list[float] = field(default_factory=list)
    control_s: list[float] = field(default_factory=list)
    diagnostics_s: list[float] = field(default_factory=list)
    physics_s: list[float] = field(default_factory=list)
    cycle_s: list[float] = field(default_factory=list)
    #: the same stages' process CPU time (all threads: OpenCV's, the GL driver's) [s]
    cpu_s: dict[str, list[float]] = field(default_factory=dict)
    reasons: dict[str, int] = field(default_factory=dict)

    def add_cpu(self, stage: str, seconds: float) -> None:
        """Record ``seconds`` of process CPU time for ``stage``."""
        self.cpu_s.setdefault(stage, []).append(seconds)


FrameFilter = Callable[[Frame], Frame]
MeasurementNoise = Callable[
    [PointMeasurement | None, dict[str, ObstacleMeasurement]],
    tuple[PointMeasurement | None, dict[str, ObstacleMeasurement]],
]


class ClosedLoop:
    """One rendered closed loop: scene, robot, camera, perception, control core, records.

    ``frame_filter`` may alter each rendered frame before perception (depth noise and
    holes); ``noise`` may alter the measurements before the core (pixel noise);
    ``camera`` is the true camera when the frames are remapped (default: the scene's);
    ``on_step`` is called after every physics step (after the contact counter).
    """

    def __init__(
        self,
        cfg: VscbfConfig,
        spec: SceneSpec,
        *,
        model: mujoco.MjModel | None = None,
        record_path: Path | None = None,
        settings: ExperimentSettings | None = None,
        frame_filter: FrameFilter | None = None,
        noise: MeasurementNoise | None = None,
        camera: cm.CameraTruth | None = None,
        on_step: Callable[[mujoco.MjData], None] | None = None,
    ):
        self.cfg = cfg
        self.spec = spec
        self.settings = settings or ExperimentSettings()
        self.model = model if model is not None else build_model(spec)
        self.sim = Simulation(spec, self.model)
        self.robot = SimRobot(self.sim, CommandLimits(speed_limits_rad_s=cfg.robot.speed_limits_rad_s))
        self.robot.connect()
        self.kin = UR3Kinematics(cfg.robot.flange_frame)
        self.core = ControlCore(cfg, self.kin)
        self.renderer = RgbdRenderer.for_scene(self.model, spec)
        self.perception = Perception(
            spec.object.marker.marker_id, spec.place.marker.marker_id, spec.obstacle_ids
        )
        self.obstacle_names = {o.marker.marker_id: o.name for o in spec.obstacles}
        self.clearance = ClearanceMonitor(self.model, spec)
        self.contacts = ContactCounter(self.model, spec)
        self.camera = camera if camera is not None else true_camera(spec)
        self.size_px = (spec.camera.width_px, spec.camera.height_px)
        self.dt = 1.0 / cfg.loop.rate_hz
        self.recorder = RunRecorder(record_path) if record_path is not None else None
        self.frame_filter = frame_filter
        self.noise = noise
        self.stats = LoopStats()
        self.on_step = on_step
        self._last_h_s: dict[str, float] = {}
        self._t0_s = self.sim.time_s
        self._frames = 0
        self.last_frame: Frame | None = None
        self.tracked = "object"
        #: the tracked point on the object's marker, through a corner of its black square
        self.features = FeatureTracker(self.size_px)
        self._corner_local_m: np.ndarray | None = None
        cam = cfg.camera
        #: y_ξ: measured from the gripper's fiducial (:meth:`calibrate_end_effector`) or given
        self.end_effector = EndEffectorPixel(
            cam.end_effector_fiducial_id, cam.end_effector_frames, cam.end_effector_tolerance_px,
            cam.end_effector_px,
        )
        self.end_effector_reading: EndEffectorReading | None = None
        #: cycles whose fiducial sighting was beyond the tolerance of y_ξ (the camera slipped)
        self.slipped_cycles = 0

    def calibrate_end_effector(self, max_frames: int | None = None) -> EndEffectorReading:
        """Hold the arm still and measure y_ξ over the first frames; give it to the core.

        Also takes the gripper's silhouette from the same frames (``camera.self_mask_depth_m``).
        Raises :class:`VscbfError` when the fiducial is not seen often enough or its
        sightings spread beyond the tolerance.
        """
        ee = self.end_effector
        cam = self.cfg.camera
        limit = max_frames if max_frames is not None else 3 * cam.end_effector_frames
        frames: list[Frame] = []
        reading = EndEffectorReading("unseen", None)
        for _ in range(limit):
            if ee.measured and len(frames) >= cam.end_effector_frames:
                break
            self.cycle("calibrate", u_reference=np.zeros(6))
            if self.last_frame is not None:
                frames.append(self.last_frame)
                if not ee.measured:  # at full resolution: the fiducial is small
                    reading = ee.observe(detect_markers(self.last_frame, scale=1.0))
                    if reading.status == "measured":
                        self.core.set_end_effector_px(reading.y_px)  # type: ignore[arg-type]
            if reading.status == "spread":
                raise VscbfError(reading.cause(cam.end_effector_tolerance_px))
        if not ee.measured or ee.y_px is None:
            raise VscbfError(
                f"the gripper's fiducial (id {ee.fiducial_id}) was seen fully in "
                f"{reading.sightings} of {limit} frames, {cam.end_effector_frames} needed"
            )
        self.core.set_end_effector_px(ee.y_px)
        if cam.self_mask_depth_m > 0 and frames:
            self.perception.self_mask = SelfMask.from_frames(frames, cam.self_mask_depth_m)
        return EndEffectorReading("measured", ee.y_px, reading.sightings, ee.spread_px)

    def track(self, which: str) -> None:
        """Track the object's (``"object"``) or the place's (``"place"``) marker from now on."""
        self.tracked = which
        self.features.track(which)
        self.core.reset_target()

    def feature(self, point: PointResult) -> PointMeasurement | None:
        """The tracked feature point (:class:`~vscbf_service.perception.measurements.FeatureTracker`)."""
        meas = self.features(point, self.last_frame)
        self._register_corner(point)
        return meas

    def _register_corner(self, point: PointResult) -> None:
        """Ground truth of the object's feature point, once the tracker has chosen its corner."""
        idx = self.features.corner_index
        if (self._corner_local_m is None and idx is not None and self.tracked == "object"
                and point.detection is not None):
            self._corner_local_m = self._corner_in_object(point.detection.corners[idx])

    def _corner_in_object(self, y_px: np.ndarray) -> np.ndarray:
        """The feature point in the object frame [m], through the corner projecting nearest ``y_px``.

        Ground truth (for θ's error only): the true camera projects the four corners.
        """
        half = self.spec.object.marker.size_m / 2
        top = self.spec.object.size_m[2] / 2 + 0.001
        R, p = self.sim.body_pose("object")
        flange = self.kin.state(self.sim.q)
        best, best_d = np.zeros(3), math.inf
        for sx in (-1.0, 1.0):
            for sy in (-1.0, 1.0):
                corner = np.array([sx * half, sy * half, top])
                y, _ = cm.project(self.camera, flange, p + R @ corner)
                d = float(np.linalg.norm(y - y_px))
                if d < best_d:
                    best, best_d = corner, d
        return np.array([FEATURE_EXTENT * best[0], FEATURE_EXTENT * best[1], top])

    def tracked_point_m(self) -> np.ndarray:
        """The true position [m] of the tracked feature point (base frame)."""
        if self.tracked == "object" and self._corner_local_m is not None:
            R, p = self.sim.body_pose("object")
            return np.asarray(p + R @ self._corner_local_m)
        return marker_point(self.sim, self.tracked)

    def close(self) -> None:
        """Stop the arm and free the renderer and the record file."""
        self.robot.close()
        self.renderer.close()
        if self.recorder is not None:
            self.recorder.close()

    @property
    def q(self) -> np.ndarray:
        """Measured joint angles [rad] (from the robot's state)."""
        return np.array(self.robot.state().q_rad)

    def theta_error(self) -> float:
        """‖θ̂ − θ‖/‖θ‖ of the target estimator against the true camera and marker point."""
        est = self.core.target
        if est is None:
            return math.nan
        theta = cm.theta_from_physical(self.camera, self.tracked_point_m())
        return float(np.linalg.norm(est.theta - theta) / np.linalg.norm(theta))

    def perceive(self) -> PerceptionResult:
        """Render and perceive the current state."""
        c0, t0 = time.process_time(), time.perf_counter()
        frame = self.renderer.render(self.sim.data)
        if self.frame_filter is not None:
            frame = self.frame_filter(frame)
        self.last_frame = frame
        c1, t1 = time.process_time(), time.perf_counter()
        result = self.perception(frame)
        st = self.stats
        st.render_s.append(t1 - t0)
        st.perception_s.append(time.perf_counter() - t1)
        st.add_cpu("render", c1 - c0)
        st.add_cpu("perception", time.process_time() - c1)
        return result

    def cycle(
        self,
        phase: str,
        *,
        y_d_px: np.ndarray | None = None,
        u_reference: np.ndarray | None = None,
        controller: Controller | None = None,
        plan_with: TaskSequencer | None = None,
    ) -> CycleOutcome:
        """One control cycle: perceive, control (core or ``controller``), command, advance 1/rate.

        With ``plan_with`` the task sequencer decides the cycle (its phase, desired pixel or
        reference velocity, gripper, tracked marker): the service's task, in the simulation.
        """
        st = self.stats
        t_cycle = time.perf_counter()
        result = self.perceive()
        c_meas, t_meas = time.process_time(), time.perf_counter()
        ee = self.end_effector_reading = (
            self.end_effector.observe(result.detections) if self.end_effector.measured
            else EndEffectorReading("measuring", None)  # measured by calibrate_end_effector
        )
        slipped = ee.cause(self.cfg.camera.end_effector_tolerance_px) if ee.status == "slipped" else ""
        if slipped:
            self.slipped_cycles += 1
        if plan_with is not None:
            plan = plan_with.step(self.sim.time_s, self.q, result, self.last_frame)
            if plan.reset_target:
                self.track(plan_with.features.which)
            if plan.gripper is not None and plan.gripper != self.robot.gripper_closed:
                self.robot.set_gripper(plan.gripper)
            phase, y_d_px, u_reference = plan.phase, plan.y_d_px, plan.u_reference_rad_s
            point = result.target if self.tracked == "object" else result.place
            target = plan.target
            self._register_corner(point)
        else:
            point = result.target if self.tracked == "object" else result.place
            target = self.feature(point)
        obstacles = obstacle_measurements(result, self.obstacle_names, self.size_px)
        if phase == "calibrate":  # the arm is held while y_ξ and the gripper's silhouette are measured
            obstacles = {}
        if self.noise is not None:
            target, obstacles = self.noise(target, obstacles)
        c0, t0 = time.process_time(), time.perf_counter()
        st.perception_s[-1] += t0 - t_meas  # the measurements are perception's output
        st.cpu_s["perception"][-1] += c0 - c_meas
        q = self.q
        step: ControlStep | None = None
        reason = ""
        dy = None if (target is None or y_d_px is None) else np.asarray(target.y_px) - y_d_px
        servo = y_d_px is not None and target is not None
        try:
            if controller is not None:
                u = controller(self, result, target)
                u_nom = u
                step = self.core.step(q, self.dt, target, obstacles, phase=phase)  # h only (filter off)
                step = step._replace(u=u, u_nom=u_nom)
            else:
                step = self.core.step(
                    q, self.dt, target, obstacles,
                    y_d_px=y_d_px if servo else None,
                    u_reference=u_reference if (servo or y_d_px is None) else None,
                    phase=phase,
                )
                u = step.u if step.ok else np.zeros(6)
                if not step.ok:
                    reason = step.reason or "filter failed"
        except VscbfError as error:  # refused measurement: fail closed
            u = np.zeros(6)
            reason = f"{type(error).__name__}: {error}"
        if slipped:  # the camera moved on its mount: y_ξ is no longer known, stop
            u = np.zeros(6)
            reason = f"end_effector_slipped: {slipped}"
        try:
            self.robot.speedj(u.tolist(), self.settings.accel_rad_s2, self.settings.command_time_s)
        except CommandRefusedError as error:
            self.robot.stopj(self.settings.accel_rad_s2)
            u = np.zeros(6)
            reason = reason or str(error)
        if not np.any(u) and step is not None:
            self.core.command_applied(np.zeros(6))
        c1, t1 = time.process_time(), time.perf_counter()
        clearance = self.clearance(self.sim.data)
        self._account(phase, q, target, y_d_px, dy, step, u, clearance, reason, point.outcome.value)
        c2, t2 = time.process_time(), time.perf_counter()
        # physics up to the next frame's time: 16 or 17 steps of 2 ms per 1/30 s frame
        self._frames += 1
        steps = max(1, round((self._t0_s + self._frames * self.dt - self.sim.time_s) / self.sim.dt))
        self._note_contacts(result, step, steps)
        c3, t3 = time.process_time(), time.perf_counter()
        st.control_s.append(t1 - t0)
        st.diagnostics_s.append(t2 - t1)
        st.physics_s.append(t3 - t2)
        st.cycle_s.append(t3 - t_cycle)
        for stage, dc in (("control", c1 - c0), ("diagnostics", c2 - c1), ("physics", c3 - c2)):
            st.add_cpu(stage, dc)
        return CycleOutcome(result, target, step, clearance, dy)

    def _note_contacts(self, result: PerceptionResult, step: ControlStep | None, steps: int) -> None:
        """Advance the physics ``steps`` steps; annotate the contact episodes that start meanwhile."""
        h = step.h if step is not None else {}
        now = self.sim.time_s
        for name in h:
            self._last_h_s[name] = now
        n_before = len(self.contacts.events)
        on_step = self.on_step
        if on_step is None:
            self.robot.advance(steps * self.sim.dt, self.contacts)
        else:
            counter = self.contacts

            def both(data: mujoco.MjData) -> None:
                counter(data)
                on_step(data)

            self.robot.advance(steps * self.sim.dt, both)
        outcomes = {self.obstacle_names[o.marker_id]: o.outcome.value for o in result.obstacles}
        for event in self.contacts.events[n_before:]:
            event.outcome = outcomes.get(event.obstacle, "")
            event.h = h.get(event.obstacle)
            seen = self._last_h_s.get(event.obstacle)
            event.last_h_age_s = None if seen is None else event.t_s - seen

    def _account(
        self, phase: str, q: np.ndarray, target: PointMeasurement | None, y_d_px: np.ndarray | None,
        dy: np.ndarray | None, step: ControlStep | None, u: np.ndarray, clearance: Clearance,
        reason: str, outcome: str,
    ) -> None:
        st = self.stats
        st.cycles += 1
        h = step.h if step is not None else {}
        if reason:
            st.failed_cycles += 1
            key = reason.split(":")[0]
            st.reasons[key] = st.reasons.get(key, 0) + 1
        if h:
            st.min_h = min(st.min_h, min(h.values()))
        st.min_clearance_m = min(st.min_clearance_m, clearance.min_m)
        if clearance.min_m <= 0.0 and all(v >= 0.0 for v in h.values()):
            st.unprotected_cycles += 1
        if self.recorder is None:
            return
        names = [o.name for o in self.spec.obstacles]
        self.recorder.write(CycleRecord(
            t_s=self.sim.time_s,
            phase=phase,
            q_rad=q.tolist(),
            y_px=None if target is None else [float(v) for v in target.y_px],
            y_d_px=None if y_d_px is None else [float(v) for v in y_d_px],
            dy_px=None if dy is None else [float(v) for v in dy],
            h_m=h,
            u_nom_rad_s=(step.u_nom if step is not None else np.zeros(6)).tolist(),
            u_rad_s=np.asarray(u).tolist(),
            theta_rel_err=self.theta_error(),
            clearance_m=clearance.min_m,
            clearance_per_obstacle_m=dict(zip(names, clearance.per_obstacle_m, strict=True)),
            ok=not reason,
            reason=reason,
            solver_status=step.solver_status if step is not None else "",
            slack=step.slack if step is not None else 0.0,
            target_outcome=outcome,
            fov_h_px={c.name: c.h for c in step.fov} if step is not None else {},
        ))

    # -- phases ------------------------------------------------------------------------

    def excite(self) -> None:
        """The excitation phase (fills the estimators' memories)."""
        q0 = self.q
        n = round(self.cfg.loop.excitation_s / self.dt)
        for k in range(n):
            u_ref = excitation_command(
                k * self.dt, self.q, q0, self.cfg.loop.excitation_amplitude_rad, self.cfg.loop.excitation_s
            )
            self.cycle("excite", u_reference=u_ref)

    def servo(self, phase: str, y_d_px: np.ndarray, controller: Controller | None = None) -> ServoResult:
        """Servo the tracked point to ``y_d_px`` until converged, lost or timed out."""
        s = self.settings
        held = lost = 0
        start = self.sim.time_s
        last_dy = math.inf
        hold_n = max(1, round(s.hold_s / self.dt))
        while self.sim.time_s - start < s.servo_timeout_s:
            out = self.cycle(phase, y_d_px=y_d_px, controller=controller)
            if out.dy_px is None:
                lost += 1
                held = 0
                if lost * self.dt > s.lost_timeout_s:
                    return ServoResult(False, math.inf, math.nan, "target lost")
                continue
            lost = 0
            last_dy = float(np.linalg.norm(out.dy_px))
            held = held + 1 if last_dy < s.goal_px else 0
            if held >= hold_n:
                return ServoResult(True, last_dy, self.sim.time_s - start - s.hold_s, "")
        return ServoResult(False, last_dy, math.nan, "timeout")


@dataclass(frozen=True)
class ServoResult:
    """A servo phase's result: converged, final ‖Δy‖ [px], time to goal [s], why not."""

    converged: bool
    final_error_px: float
    time_to_goal_s: float
    reason: str


def frame_costs(st: LoopStats, statistic: Callable[[np.ndarray], float] = np.median) -> dict[str, float]:
    """Per-frame cost of each stage [ms]: the ``statistic`` (median by default) over the cycles."""
    def ms(x: list[float]) -> float:
        return float(statistic(np.asarray(x)) * 1e3) if x else math.nan

    return {
        "render": ms(st.render_s), "perception": ms(st.perception_s),
        "control": ms(st.control_s), "physics": ms(st.physics_s),
    }
