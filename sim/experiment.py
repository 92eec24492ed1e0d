"""The paper's task in the rendered simulation: grasp the object, carry it, place it.

Every control cycle (``cfg.loop.rate_hz``, 30 Hz): render the eye-in-hand RGB-D
camera, perceive the markers, run :meth:`ControlCore.step` with every visible
obstacle, send the command through :class:`~sim.sim_robot.SimRobot` (``speedj``), and
advance the physics by one period. The safety filter is active in every phase; the
scripted motions pass through it as reference velocities.

The task is the service's own: :class:`vscbf_service.task.sequencer.TaskSequencer` decides every
cycle of :func:`run_paper_task` (``ClosedLoop.cycle(..., plan_with=sequencer)``), phase by
phase:

1. ``excite``: joint motions around the start pose (``vscbf_service.control.excitation``)
   fill the estimators' sample memories.
2. ``servo_grasp``: servo the object's marker to y_d1 = [461, 460] (27a).
3. ``approach``: a scripted Cartesian approach. The marker's centre is back-projected
   with its measured depth and the *nominal* camera (the controller's own belief; no
   ground truth), and the flange is moved, tool axis vertical and the fingers aligned
   with the marker's edges, first above and then around the object.
4. ``grasp``: close the gripper; ``lift``: straight up.
5. ``excite_place``: the target estimator is reset and the place marker becomes the
   target, measured during small joint motions; ``servo_place``: servoed to
   y_d2 = [359, 258].
6. ``lower``: a scripted approach that puts the object's bottom just above the
   place marker (back-projected like in 3); ``release``: open; ``retreat``: up.

The campaign (``sim.campaign``) drives :meth:`ClosedLoop.excite` and
:meth:`ClosedLoop.servo` directly for its place servo.

A cycle whose measurement the core refuses, or whose step fails, commands zero
velocity (fail closed) and is recorded with its reason.
"""

from __future__ import annotations

import dataclasses
import math
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from drivers.robot import CommandLimits, CommandRefusedError
from sim.clearance import Clearance, ClearanceMonitor
from sim.render import RgbdRenderer
from sim.scene import ROBOT_CLEARANCE_BODIES, SceneSpec, Simulation, build_model, load_scene
from sim.sim_robot import SimRobot
from vscbf_service.config import VscbfConfig, config_dir, load_config
from vscbf_service.control import camera_model as cm
from vscbf_service.control.cbf import ObstacleMeasurement
from vscbf_service.control.core import ControlCore, ControlStep, PointMeasurement
from vscbf_service.control.excitation import excitation_command
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.errors import VscbfError
from vscbf_service.frame import Frame
from vscbf_service.perception import Perception, PerceptionResult, PointResult
from vscbf_service.perception.measurements import (
    FEATURE_EXTENT,
    FeatureTracker,
    obstacle_measurements,
    point_measurement,
)
from vscbf_service.record.run_record import RECORD_FILE, CycleRecord, RunRecorder
from vscbf_service.task.motion import (
    back_project,
    cartesian_velocity,
    down_rotation,
)
from vscbf_service.task.sequencer import Y_D1_PX, Y_D2_PX, TaskSequencer, TaskSettings

__all__ = [
    "Y_D1_PX", "Y_D2_PX", "ClosedLoop", "ExperimentSettings", "back_project", "cartesian_velocity",
    "down_rotation", "obstacle_measurements", "point_measurement", "run_paper_task",
]

#: the gain presets: the project's tuned defaults and the paper's experiment gains
PRESETS = {"tuned": "core.toml", "paper": "paper-gains.toml"}


def preset_config(name: str) -> VscbfConfig:
    """The configuration of a gain preset (``tuned`` or ``paper``)."""
    if name not in PRESETS:
        raise VscbfError(f"unknown gain preset {name!r} (known: {', '.join(sorted(PRESETS))})")
    return load_config(config_dir() / PRESETS[name])


def with_mode(cfg: VscbfConfig, mode: str) -> VscbfConfig:
    """``cfg`` with the safety filter's mode replaced (exact, paper, off)."""
    if mode not in ("exact", "paper", "off"):
        raise VscbfError(f"unknown filter mode {mode!r} (known: exact, paper, off)")
    return dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, mode=mode))  # type: ignore[arg-type]


#: the task's parameters (the service's ``[task]`` section)
ExperimentSettings = TaskSettings


# --------------------------------------------------------------------------- truth


def true_camera(spec: SceneSpec) -> cm.CameraTruth:
    """The scene's real camera as a :class:`CameraTruth` (principal point at the image centre)."""
    c = spec.camera
    return cm.CameraTruth(
        c.fy_px, c.fy_px, (c.width_px - 1) / 2.0, (c.height_px - 1) / 2.0,
        np.array(c.mount_xyz_m), np.array(c.mount_rpy_rad),
    )


def marker_point(sim: Simulation, which: str) -> np.ndarray:
    """Centre of the object's (``"object"``) or the place's (``"place"``) marker [m], base frame."""
    spec = sim.scene
    if which == "object":
        R, p = sim.body_pose("object")
        return p + R @ np.array([0.0, 0.0, spec.object.size_m[2] / 2 + 0.001])
    R, p = sim.body_pose("place")
    return p + R @ np.array([0.0, 0.0, 0.003])


# --------------------------------------------------------------------------- contacts


@dataclass
class ContactEvent:
    """The start of a collision episode, and what the controller knew of that obstacle then.

    ``outcome`` is perception's outcome for the obstacle's marker in the cycle before the
    contact (``lost``: not in the image; ``missing_depth``: seen without valid depth, as
    inside the sensor's minimum range), ``h`` its h_i in that cycle (None: no h was
    computed, the filter had nothing to act on), ``last_h_age_s`` how long before the
    contact it last had an h_i [s] (None: never in this run).
    """

    t_s: float
    obstacle: str
    outcome: str = ""
    h: float | None = None
    last_h_age_s: float | None = None


class ContactCounter:
    """Counts collisions: contact episodes between the robot's end (gripper, camera, flange) and obstacles.

    Called after every physics step. An episode starts when some robot–obstacle geom pair
    touches after at least ``gap_steps`` physics steps without any such contact (so the
    chatter of one impact counts once); ``events`` holds one :class:`ContactEvent` per episode.
    """

    def __init__(self, model: mujoco.MjModel, spec: SceneSpec, gap_steps: int = 50):
        def geoms(body: str) -> set[int]:
            b = model.body(body).id
            return {g for g in range(model.ngeom) if model.geom_bodyid[g] == b}

        robot = set().union(*(geoms(b) for b in ROBOT_CLEARANCE_BODIES))
        self._obstacle_of = {g: o.name for o in spec.obstacles for g in geoms(o.name)}
        obstacles = set(self._obstacle_of)
        # partners[g]: the geoms that make a robot–obstacle pair with geom g (either order);
        # plain sets and lists: a physics step has a handful of contacts, numpy's per-call
        # cost would exceed the lookups
        self._partners: list[set[int]] = [set() for _ in range(model.ngeom)]
        for r in robot:
            self._partners[r] |= obstacles
        for o in obstacles:
            self._partners[o] |= robot
        self.gap_steps = gap_steps
        self.episodes = 0
        self.steps_in_contact = 0
        self.events: list[ContactEvent] = []
        self._free_steps = gap_steps

    def __call__(self, data: mujoco.MjData) -> None:
        """Update from the contacts of the last physics step."""
        n = data.ncon
        touching: tuple[int, int] | None = None
        if n:
            partners = self._partners
            touching = next(((a, b) for a, b in data.contact.geom[:n].tolist() if b in partners[a]), None)
        if touching is not None:
            self.steps_in_contact += 1
            if self._free_steps >= self.gap_steps:
                self.episodes += 1
                a, b = touching
                name = self._obstacle_of.get(a) or self._obstacle_of[b]
                self.events.append(ContactEvent(float(data.time), name))
            self._free_steps = 0
        else:
            self._free_steps += 1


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


# --------------------------------------------------------------------------- the task


@dataclass
class TaskResult:
    """The outcome of the whole grasp-and-place task."""

    summary: dict[str, object]
    record_path: Path | None


def run_paper_task(
    cfg: VscbfConfig,
    spec: SceneSpec | None = None,
    *,
    out_dir: Path | None = None,
    settings: ExperimentSettings | None = None,
) -> TaskResult:
    """Run the grasp-and-place task; write ``record.jsonl`` into ``out_dir`` if given."""
    spec = spec if spec is not None else load_scene("paper")
    s = settings or ExperimentSettings()
    record = out_dir / RECORD_FILE if out_dir is not None else None
    loop = ClosedLoop(cfg, spec, record_path=record, settings=s)
    task = TaskSequencer(dataclasses.replace(cfg, task=s), loop.kin, loop.size_px)
    task.features = loop.features  # one tracker: the ground truth follows the task's corner
    wall0 = time.perf_counter()
    # every phase has its own time-out; this bounds the whole run on top of them
    limit_s = cfg.loop.excitation_s + s.place_excitation_s + 2 * s.servo_timeout_s + 6 * s.move_timeout_s + 10
    try:
        while not task.finished and loop.sim.time_s < limit_s:
            loop.cycle("", plan_with=task)
        for _ in range(max(1, round(0.3 / loop.dt))):  # settle with the arm held still
            loop.cycle("done", u_reference=np.zeros(6))
    finally:
        wall = time.perf_counter() - wall0
        loop.robot.stopj(s.accel_rad_s2)
        loop.close()
    failure = task.failure if task.phase != "done" else ""
    if not task.finished:
        failure = f"{task.phase}: not done within {limit_s:g} s"
    placed = task.phase == "done" and _is_placed(loop)
    nan = (math.nan, math.nan)
    grasp_err, grasp_t = task.servo_results.get("servo_grasp", nan)
    place_err, place_t = task.servo_results.get("servo_place", nan)
    grasp = ServoResult("servo_grasp" in task.servo_results, grasp_err, grasp_t, "")
    place = ServoResult("servo_place" in task.servo_results, place_err, place_t, "")
    st = loop.stats
    errors = [e for e in (grasp.final_error_px, place.final_error_px) if not math.isnan(e)]
    summary: dict[str, object] = {
        "mode": cfg.filter.mode,
        "min_h": st.min_h,
        "min_clearance_m": st.min_clearance_m,
        "final_pixel_error_px": max(errors) if len(errors) == 2 else math.inf,
        "final_pixel_error_grasp_px": grasp.final_error_px,
        "final_pixel_error_place_px": place.final_error_px,
        "converged": grasp.converged and place.converged,
        "placed": placed,
        "collisions": loop.contacts.episodes,
        "collision_steps": loop.contacts.steps_in_contact,
        "unprotected_contact_cycles": st.unprotected_cycles,
        "time_to_goal_grasp_s": grasp.time_to_goal_s,
        "time_to_goal_place_s": place.time_to_goal_s,
        "sim_time_s": loop.sim.time_s,
        "wall_time_s": wall,
        "realtime_factor": loop.sim.time_s / wall if wall > 0 else math.nan,
        "cycles": st.cycles,
        "failed_cycles": st.failed_cycles,
        "failure_reasons": st.reasons,
        "failure": failure,
        "per_frame_median_ms": _frame_costs(st),
        "finding": _finding(st, loop.contacts),
        **object_placement(loop),
    }
    return TaskResult(summary, record)


def _frame_costs(st: LoopStats, statistic: Callable[[np.ndarray], float] = np.median) -> dict[str, float]:
    """Per-frame cost of each stage [ms]: the ``statistic`` (median by default) over the cycles."""
    def ms(x: list[float]) -> float:
        return float(statistic(np.asarray(x)) * 1e3) if x else math.nan

    return {
        "render": ms(st.render_s), "perception": ms(st.perception_s),
        "control": ms(st.control_s), "physics": ms(st.physics_s),
    }


def _finding(st: LoopStats, contacts: ContactCounter) -> str:
    if st.unprotected_cycles or (contacts.episodes and st.min_h >= 0.0):
        return (
            "h >= 0 held in every cycle with a contact, yet the true clearance reached zero: "
            "geometry that the paper's h (a disc about y_xi and the depth margin d_s) does not protect"
        )
    return ""


def object_placement(loop: ClosedLoop) -> dict[str, float]:
    """Where the object is: distance to the place marker [m], centre height [m], tilt [deg]."""
    R, p = loop.sim.body_pose("object")
    _, pad = loop.sim.body_pose("place")
    return {
        "object_to_place_m": float(np.linalg.norm(p[:2] - pad[:2])),
        "object_height_m": float(p[2] - loop.spec.table.top_z_m),
        "object_tilt_deg": math.degrees(math.acos(min(1.0, max(-1.0, float(R[2, 2]))))),
    }


def _is_placed(loop: ClosedLoop) -> bool:
    """The object rests upright on the table (or pad) within the tolerance of the place marker."""
    where = object_placement(loop)
    upright = where["object_tilt_deg"] < 10.0
    resting = abs(where["object_height_m"] - loop.spec.object.size_m[2] / 2) < 0.01
    return bool(upright and resting and where["object_to_place_m"] < loop.settings.place_tolerance_m)


# --------------------------------------------------------------------------- benchmark


#: named start poses of the benchmark [rad]: the scene's start, and (paper scene) a view
#: of the object and all three obstacles
BENCH_START_POSES: dict[str, tuple[float, ...] | None] = {
    "start": None,
    "obstacles": (1.9707, -2.0881, 1.1636, -1.0961, -1.7516, 0.0238),
}


def bench_closed_loop(
    cfg: VscbfConfig | None = None, sim_seconds: float = 10.0, *, start: str | Sequence[float] = "start",
    scene: str = "paper",
) -> dict[str, object]:
    """Time the rendered closed loop (``vscbf bench sim``): 500 Hz physics, 30 Hz camera at 640x480.

    Runs the paper task's excitation and grasp servo (:class:`ClosedLoop`, as
    :func:`run_paper_task` runs them: render, perceive, control, command, step the
    physics) for ``sim_seconds`` of simulated time [s], from ``start`` (a name of
    :data:`BENCH_START_POSES` or six joint angles [rad]). Reports the realtime factor
    (simulated / wall time of the whole loop) and per stage the median, mean and 90th
    percentile of the per-frame wall-clock cost [ms] and the median process CPU time
    (``*_cpu_ms``: all threads, so rendering's GL threads count; less sensitive to other
    load on a shared machine). ``beyond_render_fraction`` is the share of a frame that
    is not rendering, (perception + control + physics) / (render + perception + control
    + physics) of the medians (``beyond_render_fraction_mean``: of the means).
    Diagnostics that only the simulation runs (true clearance, contact counting is in
    physics) are reported apart, ``diagnostics_median_ms``, and not in the fraction;
    ``cycle_median_ms`` is the whole cycle.
    """
    cfg = cfg if cfg is not None else preset_config("tuned")
    spec = load_scene(scene)
    if isinstance(start, str):
        if start not in BENCH_START_POSES:
            raise VscbfError(f"unknown start pose {start!r} (known: {', '.join(BENCH_START_POSES)})")
        q_start = BENCH_START_POSES[start]
    else:
        q_start = tuple(float(x) for x in start)
        if len(q_start) != 6:
            raise VscbfError(f"a start pose needs six joint angles, got {len(q_start)}")
    if q_start is not None:
        spec = dataclasses.replace(spec, robot=dataclasses.replace(spec.robot, start_q_rad=q_start))
    loop = ClosedLoop(cfg, spec)
    n = round(sim_seconds * cfg.loop.rate_hz)
    n_excite = min(n, round(cfg.loop.excitation_s * cfg.loop.rate_hz))
    q0 = loop.q
    y_d = np.array(loop.settings.y_d1_px)
    visible: list[int] = []
    target_frames = servo_frames = 0
    loop.renderer.render(loop.sim.data)  # GL warm-up, not timed
    t_sim0 = loop.sim.time_s
    wall0 = time.perf_counter()
    try:
        for k in range(n):
            if k < n_excite:
                u_ref = excitation_command(
                    k * loop.dt, loop.q, q0, cfg.loop.excitation_amplitude_rad, cfg.loop.excitation_s
                )
                out = loop.cycle("excite", u_reference=u_ref)
            else:
                out = loop.cycle("servo_grasp", y_d_px=y_d)
                servo_frames += 1
            visible.append(len(out.perception.visible_obstacles()))
            target_frames += out.target is not None
    finally:
        wall = time.perf_counter() - wall0
        loop.close()
    st = loop.stats
    med, mean = _frame_costs(st), _frame_costs(st, np.mean)
    p90 = _frame_costs(st, lambda x: float(np.percentile(x, 90)))

    def fraction(c: dict[str, float]) -> float:
        beyond = c["perception"] + c["control"] + c["physics"]
        return beyond / (c["render"] + beyond)

    simulated = loop.sim.time_s - t_sim0
    return {
        "sim_time_s": simulated,
        "wall_time_s": wall,
        "realtime_factor": simulated / wall,
        "frames": float(st.cycles),
        "physics_hz": 1.0 / loop.sim.dt,
        "camera_hz": float(cfg.loop.rate_hz),
        **{f"{k}_median_ms": v for k, v in med.items()},
        "beyond_render_fraction": fraction(med),
        "beyond_render_fraction_mean": fraction(mean),
        **{f"{k}_mean_ms": v for k, v in mean.items()},
        **{f"{k}_p90_ms": v for k, v in p90.items()},
        "diagnostics_median_ms": float(np.median(st.diagnostics_s) * 1e3) if st.diagnostics_s else math.nan,
        "cycle_median_ms": float(np.median(st.cycle_s) * 1e3) if st.cycle_s else math.nan,
        **{f"{k}_cpu_ms": float(np.median(v) * 1e3) for k, v in st.cpu_s.items()},
        "width_px": float(spec.camera.width_px),
        "height_px": float(spec.camera.height_px),
        "start": start if isinstance(start, str) else list(q_start or ()),
        "obstacles_visible_mean": float(np.mean(visible)) if visible else 0.0,
        "frames_with_target": target_frames,
        "servo_frames": servo_frames,
        "failed_cycles": st.failed_cycles,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
