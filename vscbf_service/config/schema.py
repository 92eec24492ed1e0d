"""Typed configuration, loaded from TOML and validated on load.

Every section is a frozen dataclass. The loader walks the dataclass fields: a key
that no field declares, a value of the wrong type or shape, a gain matrix that is
not symmetric positive definite, or a bound box that does not contain its nominal
value is refused with a :class:`~vscbf_service.errors.ConfigError` that names the
file and the dotted key.

Value kinds (chosen by the field's annotation):

- ``float``/``int``/``bool``/``str`` and ``Literal[...]`` choices;
- ``Vector`` (a fixed-length tuple of floats, the length in the field's metadata);
- ``Interval`` (``[lo, hi]`` with lo <= hi) and ``Intervals`` (a list of them);
- ``Gain`` (an n x n symmetric positive-definite matrix, written either as its
  diagonal ``[a, b]`` or in full ``[[a, 0], [0, b]]``);
- a nested section (another dataclass).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from vscbf_service.config.telemetry import TelemetryConfig
from vscbf_service.errors import ConfigError

Vector = tuple[float, ...]
Interval = tuple[float, float]
Intervals = tuple[Interval, ...]
Gain = tuple[tuple[float, ...], ...]
IntList = tuple[int, ...]
StrList = tuple[str, ...]

_UR3_SPEED_LIMITS_RAD_S: Vector = (math.pi, math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)


def _vec(n: int, default: Vector, doc: str = "") -> Any:
    return field(default=default, metadata={"length": n, "doc": doc})


def _intervals(n: int, default: Intervals) -> Any:
    return field(default=default, metadata={"length": n})


def _gain(n: int, diagonal: Vector) -> Any:
    full = tuple(tuple(diagonal[i] if i == j else 0.0 for j in range(n)) for i in range(n))
    return field(default=full, metadata={"size": n})


def gain_matrix(gain: Gain) -> np.ndarray:
    """A configured gain as a float array."""
    return np.array(gain, dtype=float)


class LoadContext:
    """Where a value came from, for error messages."""

    def __init__(self, file: str | Path | None):
        self.file = file

    def error(self, key: str, message: str) -> ConfigError:
        """A :class:`ConfigError` at ``key`` of this file."""
        return ConfigError(message, file=self.file, key=key)


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class RobotConfig:
    """The manipulator: model and speed limits."""

    model: Literal["ur3"] = "ur3"
    flange_frame: str = "tool0"
    #: hardware joint speed limits [rad/s] (UR3: 180 deg/s base to elbow, 360 deg/s wrists)
    speed_limits_rad_s: Vector = _vec(6, _UR3_SPEED_LIMITS_RAD_S)
    #: the lower operating limit that the controller and filter use [rad/s]
    operating_speed_limits_rad_s: Vector = _vec(6, (0.6, 0.6, 0.6, 1.2, 1.2, 1.2))

    def _validate(self, ctx: LoadContext, key: str) -> None:
        for i, (op, hw) in enumerate(
            zip(self.operating_speed_limits_rad_s, self.speed_limits_rad_s, strict=True)
        ):
            if hw <= 0:
                raise ctx.error(f"{key}.speed_limits_rad_s[{i}]", f"must be > 0, got {hw}")
            if not 0 < op <= hw:
                raise ctx.error(
                    f"{key}.operating_speed_limits_rad_s[{i}]",
                    f"must be in (0, {hw}] (the hardware limit), got {op}",
                )


@dataclass(frozen=True)
class CameraPhysicalConfig:
    """Physical camera parameters: pinhole intrinsics and the mounting on the flange.

    ``mount_xyz_m`` is the camera's optical centre in the flange frame [m];
    ``mount_rpy_rad`` its orientation, R = Rz(yaw) Ry(pitch) Rx(roll) [rad], with the
    optical axis along the camera's +z.
    """

    fx_px: float = 615.0
    fy_px: float = 615.0
    cx_px: float = 320.0
    cy_px: float = 240.0
    mount_xyz_m: Vector = _vec(3, (0.0, -0.07, 0.02))
    mount_rpy_rad: Vector = _vec(3, (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class CameraBoundsConfig:
    """Assumption 1: the known box that the true physical parameters lie in."""

    fx_px: Interval = (492.0, 738.0)
    fy_px: Interval = (492.0, 738.0)
    cx_px: Interval = (290.0, 350.0)
    cy_px: Interval = (210.0, 270.0)
    mount_xyz_m: Intervals = _intervals(3, ((-0.02, 0.02), (-0.09, -0.05), (0.0, 0.04)))
    mount_rpy_rad: Intervals = _intervals(
        3, ((-0.0873, 0.0873), (-0.0873, 0.0873), (-0.0873, 0.0873))
    )


@dataclass(frozen=True)
class CameraConfig:
    """The eye-in-hand camera as the controller knows it: a nominal guess and a box."""

    width_px: int = 640
    height_px: int = 480
    #: y_ξ, the constant pixel of the end effector in the image [px]
    end_effector_px: Vector = _vec(2, (320.0, 330.0))
    #: the gripper's fiducial (AprilTag 36h11 id) whose centre is y_ξ, measured from the
    #: image over the first ``end_effector_frames`` frames of a run; -1: none, y_ξ is
    #: ``end_effector_px`` (a camera that cannot see a fiducial)
    end_effector_fiducial_id: int = -1
    end_effector_frames: int = 10
    #: y_ξ's spread over those frames, and its later sightings, must stay within this [px]:
    #: more is a fault (the camera slipped on its mount)
    end_effector_tolerance_px: float = 3.0
    #: the gripper's silhouette: pixels nearer than this [m] in those first frames are the
    #: gripper's and take no part in obstacle segmentation; 0: no silhouette
    self_mask_depth_m: float = 0.15
    nominal: CameraPhysicalConfig = field(default_factory=CameraPhysicalConfig)
    bounds: CameraBoundsConfig = field(default_factory=CameraBoundsConfig)

    def _validate(self, ctx: LoadContext, key: str) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ctx.error(f"{key}.width_px", "image size must be positive")
        n, b = self.nominal, self.bounds
        for name in ("fx_px", "fy_px", "cx_px", "cy_px"):
            lo, hi = getattr(b, name)
            value = getattr(n, name)
            if not lo <= value <= hi:
                raise ctx.error(
                    f"{key}.bounds.{name}",
                    f"[{lo}, {hi}] does not contain the nominal value {key}.nominal.{name} = {value}",
                )
        for lo_hi_name in ("fx_px", "fy_px"):
            if getattr(b, lo_hi_name)[0] <= 0:
                raise ctx.error(f"{key}.bounds.{lo_hi_name}", "focal lengths must be > 0")
        for name in ("mount_xyz_m", "mount_rpy_rad"):
            for i, ((lo, hi), value) in enumerate(
                zip(getattr(b, name), getattr(n, name), strict=True)
            ):
                if not lo <= value <= hi:
                    raise ctx.error(
                        f"{key}.bounds.{name}[{i}]",
                        f"[{lo}, {hi}] does not contain the nominal value "
                        f"{key}.nominal.{name}[{i}] = {value}",
                    )
        if self.end_effector_frames < 1:
            raise ctx.error(f"{key}.end_effector_frames", f"must be >= 1, got {self.end_effector_frames}")
        if self.end_effector_tolerance_px <= 0:
            raise ctx.error(f"{key}.end_effector_tolerance_px", "must be > 0")
        if self.self_mask_depth_m < 0:
            raise ctx.error(f"{key}.self_mask_depth_m", f"must be >= 0, got {self.self_mask_depth_m}")
        u, v = self.end_effector_px
        if not (0 <= u < self.width_px and 0 <= v < self.height_px):
            raise ctx.error(f"{key}.end_effector_px", f"({u}, {v}) is outside the image")


@dataclass(frozen=True)
class WorkspaceConfig:
    """Where tracked points (target, obstacles) can be, in the robot base frame [m]."""

    point_box_m: Intervals = _intervals(3, ((-0.45, 0.45), (-0.55, 0.1), (-0.05, 0.5)))
    #: refine each obstacle's point box at its first sighting: the point lies on the pixel's
    #: ray at the measured depth, for every camera in the box (interval arithmetic)
    refine_at_first_sighting: bool = True
    #: measurement tolerances that refinement allows for [px], [m] and [relative]
    sighting_pixel_tolerance_px: float = 2.0
    sighting_depth_tolerance_m: float = 0.005
    sighting_depth_tolerance_rel: float = 0.02

    def _validate(self, ctx: LoadContext, key: str) -> None:
        for name in ("sighting_pixel_tolerance_px", "sighting_depth_tolerance_m",
                     "sighting_depth_tolerance_rel"):
            if getattr(self, name) < 0:
                raise ctx.error(f"{key}.{name}", f"must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class EstimatorConfig:
    """The adaptive estimator (27b), (34) with MATH.md's corrections."""

    #: number of informative samples kept (the paper's k >= 20)
    memory_size: int = 24
    #: K (3x3), weight of the sample errors e_j ∈ R³
    K: Gain = _gain(3, (1.0, 1.0, 4.0e5))
    #: Γ = gamma * diag(1 / s_k²) with s_k the box width of θ_k ("box"), or gamma * I ("none")
    gamma: float = 0.0002
    scaling: Literal["box", "none"] = "box"
    #: a pose must bring at least this much new information (leverage) to enter the memory
    min_leverage: float = 0.05

    def _validate(self, ctx: LoadContext, key: str) -> None:
        if self.memory_size < 20:
            raise ctx.error(f"{key}.memory_size", f"must be >= 20 (39 parameters), got {self.memory_size}")
        if self.gamma <= 0:
            raise ctx.error(f"{key}.gamma", f"must be > 0, got {self.gamma}")
        if self.min_leverage < 0:
            raise ctx.error(f"{key}.min_leverage", f"must be >= 0, got {self.min_leverage}")


@dataclass(frozen=True)
class ControllerConfig:
    """The nominal controller (27a), û = −Âᵀ B Δy."""

    B: Gain = _gain(2, (5e-6, 5e-6))


@dataclass(frozen=True)
class FilterConfig:
    """The safety filter (44) with the VS-CBF (46)."""

    mode: Literal["exact", "paper", "off"] = "exact"
    #: λ of (41) [m/px²]
    lambda_m_per_px2: float = 1e-5
    #: d_s of (41) [m]
    d_s_m: float = 0.08
    #: α(h) = gamma * h [1/s]
    gamma_per_s: float = 3.0
    #: weight of the slack that keeps the QP solvable when an h_i < 0
    slack_weight: float = 1e4
    #: obstacle rows kept in the QP (more visible obstacles are refused)
    max_obstacles: int = 4
    #: field of view (MATH.md §8, `exact` mode): the target's pixel stays this far from the
    #: image border [px]; 0: no rows
    fov_margin_px: float = 10.0
    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    #: OSQP iteration cap; an iterate that reaches it is checked and scaled like any other
    max_iter: int = 500

    def _validate(self, ctx: LoadContext, key: str) -> None:
        for name in ("lambda_m_per_px2", "d_s_m", "gamma_per_s", "slack_weight", "eps_abs", "eps_rel"):
            if getattr(self, name) <= 0:
                raise ctx.error(f"{key}.{name}", f"must be > 0, got {getattr(self, name)}")
        if not 1 <= self.max_obstacles <= 16:
            raise ctx.error(f"{key}.max_obstacles", f"must be in [1, 16], got {self.max_obstacles}")
        if self.fov_margin_px < 0:
            raise ctx.error(f"{key}.fov_margin_px", f"must be >= 0, got {self.fov_margin_px}")
        if self.max_iter < 10:
            raise ctx.error(f"{key}.max_iter", f"must be >= 10, got {self.max_iter}")


@dataclass(frozen=True)
class LoopConfig:
    """The control loop's timing."""

    rate_hz: float = 30.0
    #: duration of the excitation phase that fills the estimators' memories [s]
    excitation_s: float = 4.0
    #: joint amplitude of the excitation motions [rad]
    excitation_amplitude_rad: float = 0.1

    def _validate(self, ctx: LoadContext, key: str) -> None:
        if self.rate_hz <= 0:
            raise ctx.error(f"{key}.rate_hz", f"must be > 0, got {self.rate_hz}")
        if self.excitation_s < 0:
            raise ctx.error(f"{key}.excitation_s", f"must be >= 0, got {self.excitation_s}")


#: the largest speedj acceleration a command may ask for [rad/s²] (drivers.robot.DEFAULT_MAX_ACCEL_RAD_S2)
_MAX_SPEEDJ_ACCEL_RAD_S2 = 15.0
#: the longest a speedj may run [s] (drivers.robot.DEFAULT_MAX_COMMAND_TIME_S)
_MAX_SPEEDJ_TIME_S = 0.5
#: the most often the control program's watchdog may demand an input [Hz]; the client
#: feeds it at least every 20 ms
_MAX_WATCHDOG_HZ = 40.0


@dataclass(frozen=True)
class RtdeConfig:
    """The UR controller over RTDE (``drivers.rtde.RTDEClient.from_config``).

    ``register_base`` puts the control program's registers (base .. base + 7) in the
    fieldbus range (0) or the external-client range (24, the default); see
    ``drivers.rtde.control_script``.
    """

    host: str = "127.0.0.1"
    rtde_port: int = 30004
    #: the secondary interface that the control program is sent to
    secondary_port: int = 30002
    dashboard_port: int = 29999
    #: RTDE output rate [Hz]; 0 takes the controller's (500 e-Series, 125 CB3)
    frequency_hz: float = 0.0
    register_base: int = 24
    #: the stream counts as stalled after two periods plus this margin [s]
    stall_margin_s: float = 0.1
    #: the acceleration a of every speedj(qd, a, t) [rad/s²]
    speedj_acceleration_rad_s2: float = 1.4
    #: the time t of every speedj: without a newer command the arm decelerates after t [s]
    speedj_time_s: float = 0.1
    #: the least rate at which the client must write, or the program stops the arm [Hz]
    watchdog_hz: float = 10.0

    def _validate(self, ctx: LoadContext, key: str) -> None:
        if not self.host:
            raise ctx.error(f"{key}.host", "must be a host name or address, got ''")
        for name in ("rtde_port", "secondary_port", "dashboard_port"):
            port = getattr(self, name)
            if not 1 <= port <= 65535:
                raise ctx.error(f"{key}.{name}", f"must be a TCP port in [1, 65535], got {port}")
        if not (self.frequency_hz == 0 or 0 < self.frequency_hz <= 500):
            raise ctx.error(
                f"{key}.frequency_hz",
                f"must be 0 (the controller's rate) or in (0, 500] Hz, got {self.frequency_hz}",
            )
        base = self.register_base
        if base not in (0, 24) or base + 7 > 47:
            raise ctx.error(
                f"{key}.register_base",
                f"must be 0 (fieldbus range 0–23) or 24 (external-client range 24–47), so that"
                f" registers base..base+7 fit in one range; got {base}",
            )
        if self.stall_margin_s < 0:
            raise ctx.error(f"{key}.stall_margin_s", f"must be >= 0, got {self.stall_margin_s}")
        if not 0 < self.speedj_acceleration_rad_s2 <= _MAX_SPEEDJ_ACCEL_RAD_S2:
            raise ctx.error(
                f"{key}.speedj_acceleration_rad_s2",
                f"must be in (0, {_MAX_SPEEDJ_ACCEL_RAD_S2}], got {self.speedj_acceleration_rad_s2}",
            )
        if not 0 < self.speedj_time_s <= _MAX_SPEEDJ_TIME_S:
            raise ctx.error(
                f"{key}.speedj_time_s", f"must be in (0, {_MAX_SPEEDJ_TIME_S}], got {self.speedj_time_s}"
            )
        if not 0 < self.watchdog_hz <= _MAX_WATCHDOG_HZ:
            raise ctx.error(
                f"{key}.watchdog_hz", f"must be in (0, {_MAX_WATCHDOG_HZ}], got {self.watchdog_hz}"
            )


@dataclass(frozen=True)
class TaskConfig:
    """The ``[task]`` section: the grasp-and-place task (``vscbf_service.task.sequencer``).

    Pixels [px], lengths [m], times [s], speeds [m/s] and [rad/s].
    """

    #: the desired pixels of the grasp and the place servo (the paper's (27a))
    y_d1_px: Vector = _vec(2, (461.0, 460.0))
    y_d2_px: Vector = _vec(2, (359.0, 258.0))
    #: a servo phase has converged when ‖Δy‖ < goal_px for hold_s
    goal_px: float = 0.7
    hold_s: float = 0.5
    servo_timeout_s: float = 40.0
    #: the longest a target may stay out of sight in a servo phase before the run aborts
    lost_timeout_s: float = 3.0
    #: speedj's acceleration of the leading axis [rad/s²] and its expiry time [s]
    accel_rad_s2: float = 8.0
    command_time_s: float = 0.1
    #: where the object's top face sits in the tool frame when grasped: the pads (tool z
    #: 0.04..0.10) hold its top 4 cm, so it does not turn in the fingers when the servo tilts
    grasp_depth_in_tool_m: float = 0.06
    pregrasp_height_m: float = 0.06
    lift_m: float = 0.20
    #: before the place servo: small joint motions about the lifted pose with the place
    #: marker measured, so that its new estimator starts from informative samples [s], [rad]
    #: (0 s: none, the paper's sequence)
    place_excitation_s: float = 1.5
    place_excitation_amplitude_rad: float = 0.04
    #: the object's height [m] (the lower move puts its bottom just above the place marker)
    object_height_m: float = 0.05
    #: gap between the object's bottom and the place pad when released
    release_gap_m: float = 0.008
    retreat_m: float = 0.06
    #: scripted motions: speed caps and the proportional gain [1/s]
    max_speed_m_s: float = 0.06
    max_rate_rad_s: float = 0.5
    move_gain_per_s: float = 2.0
    move_tolerance_m: float = 0.002
    move_timeout_s: float = 8.0
    gripper_s: float = 0.8
    #: a placed object lies within this of the place marker's centre (horizontally)
    place_tolerance_m: float = 0.025

    def _validate(self, ctx: LoadContext, key: str) -> None:
        for name in ("goal_px", "accel_rad_s2", "command_time_s", "max_speed_m_s", "max_rate_rad_s",
                     "move_gain_per_s", "move_tolerance_m", "move_timeout_s", "servo_timeout_s"):
            if getattr(self, name) <= 0:
                raise ctx.error(f"{key}.{name}", f"must be > 0, got {getattr(self, name)}")
        for name in ("hold_s", "lost_timeout_s", "gripper_s", "lift_m", "retreat_m", "pregrasp_height_m"):
            if getattr(self, name) < 0:
                raise ctx.error(f"{key}.{name}", f"must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class ServiceConfig:
    """The ``[service]`` section: which camera and robot the service runs with, and its timing.

    ``camera``: ``sim`` (MuJoCo, rendered at the robot's reported joint angles),
    ``realsense`` (a live D435i) or ``replay`` (a recording, ``recording``). Paths are
    relative to the configuration file.
    """

    camera: Literal["sim", "realsense", "replay"] = "sim"
    #: the MuJoCo scene of the sim camera and of a mock robot that the service starts
    scene: str = "paper"
    #: the recording that ``replay`` plays (.bag, rosbag2 directory or .db3)
    recording: str = ""
    #: replay at the recording's pace (else as fast as the loop takes frames)
    replay_realtime: bool = True
    #: the D435i's serial number ('' takes the first one found)
    realsense_serial: str = ""
    #: start ``vscbf mock-robot`` when nothing listens on rtde.host:rtde_port (127.0.0.1 only)
    start_mock_robot: bool = False
    mock_robot_backend: Literal["mujoco", "kinematic"] = "mujoco"
    #: how long to wait for a mock robot that the service started [s]
    mock_robot_start_timeout_s: float = 20.0
    #: where run directories go (each run: <run_dir>/<UTC time>-<robot>)
    run_dir: str = "runs"
    #: without a new valid frame for this long, the arm is stopped [s]
    frame_timeout_s: float = 0.075
    #: the robot's state counts as stale after this long [s]
    robot_state_timeout_s: float = 0.05
    #: how often the loop checks the robot, commands and signals between frames [s]
    health_poll_s: float = 0.004
    #: how often the service uploads the control program again after it stopped itself
    program_restarts: int = 3
    #: a robot that cannot be commanded for this long ends the service (status 3) [s]
    robot_recover_timeout_s: float = 10.0
    #: deceleration of every stop the service commands [rad/s²]
    stop_decel_rad_s2: float = 4.0
    #: the interpreter's thread switch interval [s] (``sys.setswitchinterval``; Python's
    #: default 0.005). A thread back from OpenCV, MuJoCo or a socket waits up to this long for
    #: the GIL while another thread computes: shorter keeps the loop's stages from queueing
    #: behind the camera and RTDE threads
    gil_switch_interval_s: float = 0.0005
    #: where the periodic whole-frame marker searches run: on a worker thread once the
    #: frame's command is sent (``background``: the frame's latency is its tracking alone),
    #: or in the frame's perception (``inline``, as the simulated experiments run it)
    marker_search: Literal["background", "inline"] = "background"
    #: SCHED_FIFO priority of the control loop's thread (1..99; 0: the normal scheduler),
    #: set after every other thread has started so that none inherits it
    realtime_priority: int = 0
    #: lock the process's memory (mlockall) so that page faults cannot stall the loop
    lock_memory: bool = False
    #: the CPUs the control loop's thread may run on (e.g. an isolated core, [3]); empty:
    #: any. Only that thread is pinned: the camera, RTDE and telemetry threads stay free
    loop_cpus: IntList = ()
    #: stderr log lines: one JSON object per line (journald) or plain text
    log_format: Literal["json", "text"] = "json"
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    #: the markers (AprilTag 36h11 ids): the object, the place, the obstacles, and the
    #: obstacles' names (in the same order; default obstacle_<id>). The sim camera takes
    #: all of them from its scene.
    object_marker_id: int = 0
    place_marker_id: int = 1
    obstacle_marker_ids: IntList = (2, 3, 4, 5)
    obstacle_names: StrList = ()

    def _validate(self, ctx: LoadContext, key: str) -> None:
        for name in ("frame_timeout_s", "robot_state_timeout_s", "health_poll_s", "stop_decel_rad_s2",
                     "mock_robot_start_timeout_s"):
            if getattr(self, name) <= 0:
                raise ctx.error(f"{key}.{name}", f"must be > 0, got {getattr(self, name)}")
        if not 1e-5 <= self.gil_switch_interval_s <= 0.1:
            raise ctx.error(f"{key}.gil_switch_interval_s",
                            f"must be in [1e-5, 0.1] s, got {self.gil_switch_interval_s}")
        if len(set(self.loop_cpus)) != len(self.loop_cpus) or any(c < 0 for c in self.loop_cpus):
            raise ctx.error(f"{key}.loop_cpus",
                            f"must be distinct CPU numbers >= 0, got {list(self.loop_cpus)}")
        if not 0 <= self.realtime_priority <= 99:
            raise ctx.error(f"{key}.realtime_priority", f"must be in 0..99, got {self.realtime_priority}")
        if self.health_poll_s > 0.05:
            raise ctx.error(f"{key}.health_poll_s", f"must be <= 0.05 s, got {self.health_poll_s}")
        if self.camera == "replay" and not self.recording:
            raise ctx.error(f"{key}.recording", "camera = 'replay' needs a recording path")
        ids = (self.object_marker_id, self.place_marker_id, *self.obstacle_marker_ids)
        if len(set(ids)) != len(ids) or min(ids) < 0:
            raise ctx.error(f"{key}.obstacle_marker_ids", f"marker ids must be distinct and >= 0, got {ids}")
        if self.obstacle_names and len(self.obstacle_names) != len(self.obstacle_marker_ids):
            raise ctx.error(
                f"{key}.obstacle_names",
                f"{len(self.obstacle_names)} names for {len(self.obstacle_marker_ids)} obstacle markers",
            )


@dataclass(frozen=True)
class VscbfConfig:
    """The root of a vscbf configuration file."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    rtde: RtdeConfig = field(default_factory=RtdeConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)
