"""Randomized campaign: the place servo (carrying height to y_d2) over many trials, per arm.

A trial draws (seeded by ``(seed, index)``):

- a true camera anywhere in the box of Assumption 1: intrinsics (fx, fy, cx, cy) and
  mounting (±2 cm, ±5°). MuJoCo renders a square-pixel camera with its principal point
  at the centre, so the scene renders a slightly wider view (:func:`render_focal_px`)
  and every frame is remapped to the drawn intrinsics (:class:`FrameDistorter`);
- the place marker's position and the start pose: tool axis down, the flange 0.28–0.34 m
  up, the marker in view at a random pixel at least 200 px from y_d2;
- the obstacles: with probability ``blocker_probability`` a *blocker*, a post standing
  where the unfiltered arm's fingertips pass (predicted by the kinematic loop through
  the true projection, :func:`sim.kinematic.run_kinematic` with the filter off), its
  top 1–3 cm above their path: the unfiltered gripper would hit it; and one or two
  bystanders away from the path;
- pixel noise on every measured pixel and D435i-like depth noise and holes.

Each trial then runs the excitation and the servo of the place marker to y_d2 for
every arm: ``exact``, ``paper``, ``off`` (the VS-CBF filter modes) and ``ibvs``, the
calibrated classical IBVS baseline (:func:`ibvs_command`: the known camera, the
pseudo-inverse of the point interaction matrix, no safety filter; what ViSP's
``vpServo`` with ``EYEINHAND_L_cVe_eJe`` and Corke's ``IBVS`` class implement).
(The grasp servo to y_d1 from the scene's start pose moves the gripper up and tilts the
camera: no obstacle standing on the table can be in its way, hence the place servo.)

The campaign renders at a reduced resolution (``scale``, default 0.75: 480x360) with the
intrinsics, the image bounds, y_ξ, y_d2 and the gains scaled to match
(:func:`scaled_config`), so that h and the commands are those of the full resolution.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sim.kinematic import KinematicScenario, run_kinematic, sample_camera
from sim.scene import MarkerSpec, ObstacleSpec, SceneSpec, load_scene
from vscbf_service.config import VscbfConfig
from vscbf_service.control import camera_model as cm
from vscbf_service.control.cbf import ObstacleMeasurement
from vscbf_service.control.controller import limit_speed
from vscbf_service.control.core import PointMeasurement
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.frame import Frame, Intrinsics
from vscbf_service.jsonable import jsonable

ARMS = ("exact", "paper", "off", "ibvs")
#: the extra run of every trial that decides whether an obstacle blocks the way: the ``off``
#: arm with the obstacles' collisions disabled, its true clearance measured every physics step
SWEEP = "sweep"
#: where the (unused) object stands in the campaign's scenes [m], out of every view
OBJECT_PARKED_XY_M = (0.5, 0.2)
#: fingertip centre in the tool0 frame [m] (the finger pads end 0.10 m along tool z)
FINGERTIP_IN_TOOL_M = np.array([0.0, 0.0, 0.10])
#: points of the robot's end in the tool0 frame [m]: the finger pads' corners (x ±0.045..0.053,
#: y ±0.012, z 0.04..0.10), the palm's (x ±0.055, y ±0.016, z 0..0.04), the camera housing's
_END_POINTS_IN_TOOL_M = np.array(
    [[sx * x, sy * y, z] for sx in (-1, 1) for sy in (-1, 1)
     for x, y, z in ((0.053, 0.012, 0.10), (0.045, 0.012, 0.10), (0.053, 0.012, 0.04),
                     (0.055, 0.016, 0.04), (0.055, 0.016, 0.0))]
    + [[0.0, 0.0, 0.10], [0.0, 0.0, 0.04]]
    + [[sx * 0.045, -0.074 + sy * 0.0125, 0.024 - 0.0135 + sz * 0.0125]
       for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
)


@dataclass(frozen=True)
class CampaignSettings:
    """What the campaign draws and how it runs (lengths [m], angles [rad], pixels at full resolution)."""

    scale: float = 0.75
    servo_timeout_s: float = 8.0
    #: converged when ‖Δy‖ < goal_px (full-resolution pixels) for hold_s [s]
    goal_px: float = 1.0
    hold_s: float = 0.5
    #: the start: the place marker this far from y_d2 in the image [px], the flange this high [m]
    start_offset_px: float = 200.0
    start_height_m: tuple[float, float] = (0.28, 0.34)
    object_jitter_m: float = 0.03
    blocker_probability: float = 0.8
    #: blocker (a post): radius [m], and how far its top rises above the predicted fingertip path [m]
    blocker_radius_m: tuple[float, float] = (0.021, 0.03)
    blocker_penetration_m: tuple[float, float] = (0.01, 0.03)
    pixel_noise_px: float = 0.3
    #: D435i-like depth noise σ(z) = a + b z² [m] and holes (share of pixels, blobs per frame)
    depth_noise_a_m: float = 0.0008
    depth_noise_b_per_m: float = 0.002
    hole_fraction: float = 0.01
    hole_blobs: int = 3
    #: the excitation's joint amplitude [rad] (smaller than the paper task's: it must not
    #: sweep the region where the blocker stands)
    excitation_amplitude_rad: float = 0.02
    #: the IBVS baseline's gain λ [1/s]
    ibvs_gain_per_s: float = 0.8


# --------------------------------------------------------------------------- configuration scaling


def scaled_config(cfg: VscbfConfig, s: float) -> VscbfConfig:
    """``cfg`` for images scaled by ``s``: pixels, intrinsics and bounds scale; gains compensate.

    Pixels scale by s, so λ → λ/s² keeps h, B → B/s² keeps u = −Âᵀ B Δy (Â scales by
    s), and the pixel rows of K → K/s² keep the estimator's sample error weights.
    """
    if s == 1.0:
        return cfg
    cam = cfg.camera
    n, b = cam.nominal, cam.bounds

    def iv(x: tuple[float, float]) -> tuple[float, float]:
        return (x[0] * s, x[1] * s)

    nominal = dataclasses.replace(
        n, fx_px=n.fx_px * s, fy_px=n.fy_px * s, cx_px=n.cx_px * s, cy_px=n.cy_px * s
    )
    bounds = dataclasses.replace(
        b, fx_px=iv(b.fx_px), fy_px=iv(b.fy_px), cx_px=iv(b.cx_px), cy_px=iv(b.cy_px)
    )
    camera = dataclasses.replace(
        cam, width_px=round(cam.width_px * s), height_px=round(cam.height_px * s),
        end_effector_px=tuple(v * s for v in cam.end_effector_px), nominal=nominal, bounds=bounds,
    )
    K = np.array(cfg.estimator.K)
    K[:2, :] /= s
    K[:, :2] /= s
    B = np.array(cfg.controller.B) / s**2
    return dataclasses.replace(
        cfg,
        camera=camera,
        estimator=dataclasses.replace(cfg.estimator, K=tuple(tuple(r) for r in K.tolist())),
        controller=dataclasses.replace(cfg.controller, B=tuple(tuple(r) for r in B.tolist())),
        filter=dataclasses.replace(cfg.filter, lambda_m_per_px2=cfg.filter.lambda_m_per_px2 / s**2),
    )


# --------------------------------------------------------------------------- trials


@dataclass(frozen=True)
class Trial:
    """One randomized trial (the true camera at the campaign's resolution)."""

    index: int
    seed: int
    camera: cm.CameraTruth
    q0: tuple[float, ...]
    place_xy_m: tuple[float, float]
    obstacles: tuple[ObstacleSpec, ...]
    blocking: bool


def _trial_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, index])


def _scaled_camera(camera: cm.CameraTruth, s: float) -> cm.CameraTruth:
    return cm.CameraTruth(
        camera.fx_px * s, camera.fy_px * s, camera.cx_px * s, camera.cy_px * s,
        camera.mount_xyz_m, camera.mount_rpy_rad,
    )


def solve_ik(kin: UR3Kinematics, q0: np.ndarray, p_m: np.ndarray, R: np.ndarray) -> np.ndarray | None:
    """Joint angles [rad] that put the flange at (p, R), from ``q0`` (damped least squares), or None."""
    from sim.sim_robot import rotation_vector

    q = np.asarray(q0, dtype=float).copy()
    for _ in range(200):
        st = kin.state(q)
        err = np.concatenate([st.R.T @ (p_m - st.xi), st.R.T @ rotation_vector(R @ st.R.T)])
        if np.linalg.norm(err) < 1e-6:
            return q
        J = st.J_local
        q = q + J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), err)
    return None


def campaign_config(cfg: VscbfConfig, settings: CampaignSettings) -> VscbfConfig:
    """``cfg`` with the campaign's excitation amplitude (full resolution)."""
    loop = dataclasses.replace(cfg.loop, excitation_amplitude_rad=settings.excitation_amplitude_rad)
    return dataclasses.replace(cfg, loop=loop)


def make_trial(cfg: VscbfConfig, base: SceneSpec, index: int, seed: int, settings: CampaignSettings) -> Trial:
    """Draw trial ``index`` of campaign ``seed`` (``cfg`` at full resolution).

    The task: carrying height, the place marker in view off-centre; servo it to y_d2.
    """
    from vscbf_service.task.motion import down_rotation
    from vscbf_service.task.sequencer import Y_D2_PX

    cfg = campaign_config(cfg, settings)
    rng = _trial_rng(seed, index)
    kin = UR3Kinematics(cfg.robot.flange_frame)
    camera = sample_camera(cfg.camera.bounds, rng)
    size = (cfg.camera.width_px, cfg.camera.height_px)
    start_yaw = math.atan2(-0.41, -0.91)  # the scene's start pose: tool x along (−0.91, −0.41)
    nominal = cm.CameraTruth.from_config(cfg.camera.nominal)
    K_inv = np.linalg.inv(nominal.K)
    y_d2 = np.array(Y_D2_PX)
    for _ in range(500):
        xy = np.array(base.place.xy_m) + rng.uniform(-1, 1, 2) * settings.object_jitter_m
        marker = np.array([*xy, 0.003])
        # where the marker starts in the (nominal) image, at least start_offset_px from y_d2
        y0 = rng.uniform([90.0, 70.0], [size[0] - 90.0, size[1] - 70.0])
        if np.linalg.norm(y0 - y_d2) < settings.start_offset_px:
            continue
        R = down_rotation(start_yaw + rng.uniform(-0.4, 0.4))
        depth = rng.uniform(*settings.start_height_m) - 0.02
        p_cam = marker - R @ (depth * (K_inv @ np.array([y0[0], y0[1], 1.0])))
        p = p_cam - R @ nominal.mount_xyz_m
        q0 = solve_ik(kin, np.array(base.robot.start_q_rad), p, R)
        if q0 is None or np.any(np.abs(q0 - np.array(base.robot.start_q_rad)) > 2.0):
            continue
        y, z = cm.project(camera, kin.state(q0), marker)
        if z > 0.1 and 70 <= y[0] <= size[0] - 70 and 60 <= y[1] <= size[1] - 60:
            break
    else:  # pragma: no cover
        raise RuntimeError(f"trial {index}: no start pose that sees the place marker")
    target = np.array([*xy, 0.003])
    path = _predicted_path(cfg, camera, q0, target, kin, np.array(Y_D2_PX))
    blocking = bool(rng.uniform() < settings.blocker_probability)
    obstacles: list[ObstacleSpec] = []
    keep_clear = [xy]
    if blocking:
        blocker = _blocker(path, keep_clear, base, rng, settings)
        if blocker is not None:
            obstacles.append(blocker)
        blocking = blocker is not None
    for _ in range(int(rng.integers(1, 3))):
        bystander = _bystander(path, keep_clear, base, obstacles, rng, len(obstacles))
        if bystander is not None:
            obstacles.append(bystander)
    return Trial(index, seed, camera, tuple(float(v) for v in q0), (float(xy[0]), float(xy[1])),
                 tuple(obstacles), blocking)


@dataclass(frozen=True)
class _Path:
    fingertips_m: np.ndarray  # (N, 3) during the servo phase
    cameras_m: np.ndarray  # (N, 3) during the whole run
    early_tips_m: np.ndarray  # (M, 3) points of the robot's end during the excitation and at the start


def _predicted_path(
    cfg: VscbfConfig, camera: cm.CameraTruth, q0: np.ndarray, target: np.ndarray, kin: UR3Kinematics,
    y_d_px: np.ndarray,
) -> _Path:
    scenario = KinematicScenario(camera, q0, target, y_d_px)
    run = run_kinematic(cfg, scenario, mode="off", max_time_s=cfg.loop.excitation_s + 10.0, kinematics=kin)
    tips, cams, early = [], [], []
    for q, phase in zip(run.q, run.phase, strict=True):
        R, p = kin.flange_pose(q)
        cams.append(R @ camera.mount_xyz_m + p)
        if phase == "servo":
            tips.append(R @ FINGERTIP_IN_TOOL_M + p)
        else:
            early.extend(_END_POINTS_IN_TOOL_M @ R.T + p)
    return _Path(np.array(tips).reshape(-1, 3), np.array(cams).reshape(-1, 3), np.array(early).reshape(-1, 3))


def _blocker(
    path: _Path, keep_clear: Sequence[np.ndarray], base: SceneSpec, rng: np.random.Generator,
    s: CampaignSettings,
) -> ObstacleSpec | None:
    """A post on the unfiltered fingertips' path (by arc length), its top above it, or None.

    The post keeps 1 cm from where the fingertips go during the excitation (so no arm
    touches it before the servo) and from the place pad.
    """
    tips = path.fingertips_m
    if len(tips) < 10:
        return None
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tips[:, :2], axis=0), axis=1))])
    if arc[-1] < 0.03:
        return None
    for _ in range(30):
        k = int(np.searchsorted(arc, rng.uniform(0.5, 0.95) * arc[-1]))
        tip = tips[min(k, len(tips) - 1)]
        radius = float(rng.uniform(*s.blocker_radius_m))
        if any(np.linalg.norm(tip[:2] - c) < radius + 0.045 for c in keep_clear):
            continue
        height = float(tip[2] - base.table.top_z_m + rng.uniform(*s.blocker_penetration_m))
        if not 0.03 < height < 0.45:
            continue
        near = np.linalg.norm(path.early_tips_m[:, :2] - tip[:2], axis=1) < radius + 0.005
        if np.any(near & (path.early_tips_m[:, 2] < base.table.top_z_m + height + 0.005)):
            continue
        return ObstacleSpec(
            "blocker", "cylinder", MarkerSpec(2, 0.8 * radius * math.sqrt(2) * 0.8),
            (float(tip[0]), float(tip[1])), (radius, height),
        )
    return None


def _bystander(
    path: _Path, keep_clear: Sequence[np.ndarray], base: SceneSpec, existing: Sequence[ObstacleSpec],
    rng: np.random.Generator, slot: int,
) -> ObstacleSpec | None:
    cams = path.cameras_m
    centre = cams[:, :2].mean(axis=0)
    points = np.vstack([path.fingertips_m[:, :2], cams[:, :2]]) if len(path.fingertips_m) else cams[:, :2]
    for _ in range(30):
        xy = centre + rng.uniform(-0.2, 0.2, 2)
        if np.min(np.linalg.norm(points - xy, axis=1)) < 0.1 or any(
            np.linalg.norm(xy - c) < 0.1 for c in keep_clear
        ):
            continue
        if any(np.linalg.norm(xy - np.array(o.xy_m)) < 0.1 for o in existing):
            continue
        side = float(rng.uniform(0.05, 0.08))
        height = float(rng.uniform(0.04, 0.12))
        return ObstacleSpec(
            f"bystander_{slot}", "box", MarkerSpec(2, min(0.04, side * 0.7)),
            (float(xy[0]), float(xy[1])), (side, side, height), float(rng.uniform(-0.5, 0.5)),
        )
    return None


def _triple(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def trial_scene(
    base: SceneSpec, trial: Trial, s: float, render_f_px: float, settings: CampaignSettings | None = None
) -> SceneSpec:
    """The trial's scene at scale ``s``: rendered camera, start pose, object and obstacles."""
    cs = settings or CampaignSettings()
    del cs
    place = dataclasses.replace(base.place, xy_m=trial.place_xy_m)
    obj = dataclasses.replace(base.object, xy_m=OBJECT_PARKED_XY_M)
    ids = iter((2, 3, 4))
    obstacles = tuple(dataclasses.replace(o, marker=dataclasses.replace(o.marker, marker_id=next(ids)))
                      for o in trial.obstacles)
    cam = dataclasses.replace(
        base.camera, width_px=round(base.camera.width_px * s), height_px=round(base.camera.height_px * s),
        fy_px=render_f_px, mount_xyz_m=_triple(trial.camera.mount_xyz_m),
        mount_rpy_rad=_triple(trial.camera.mount_rpy_rad),
    )
    return dataclasses.replace(
        base, camera=cam, robot=dataclasses.replace(base.robot, start_q_rad=trial.q0),
        place=place, object=obj, obstacles=obstacles,
    )


# --------------------------------------------------------------------------- sensor model


def render_focal_px(camera: cm.CameraTruth, size_px: tuple[int, int]) -> float:
    """The rendered (square-pixel, centred) camera's focal length [px] whose view covers the true one's."""
    w, h = size_px
    c_u, c_v = (w - 1) / 2.0, (h - 1) / 2.0
    fu = camera.fx_px * c_u / max(camera.cx_px, w - 1 - camera.cx_px)
    fv = camera.fy_px * c_v / max(camera.cy_px, h - 1 - camera.cy_px)
    return 0.99 * min(fu, fv)


class FrameDistorter:
    """Remaps rendered frames to the true intrinsics and adds D435i-like depth noise and holes.

    The renderer's camera (square pixels, focal ``f_r``, principal point at the centre)
    and the true one share the optical centre and axis, so a frame maps by a pixel
    affinity; z-depth is unchanged.
    """

    def __init__(self, camera: cm.CameraTruth, width: int, height: int, f_r: float,
                 settings: CampaignSettings, rng: np.random.Generator):
        u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
        c_u, c_v = (width - 1) / 2.0, (height - 1) / 2.0
        self.map_u = (c_u + (u - camera.cx_px) * f_r / camera.fx_px).astype(np.float32)
        self.map_v = (c_v + (v - camera.cy_px) * f_r / camera.fy_px).astype(np.float32)
        self.intrinsics = Intrinsics(width, height, camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px)
        self.s = settings
        self.rng = rng

    def __call__(self, frame: Frame) -> Frame:
        """The frame as the true camera would have delivered it."""
        color = cv2.remap(np.asarray(frame.color), self.map_u, self.map_v, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        depth: np.ndarray = cv2.remap(np.asarray(frame.depth_m), self.map_u, self.map_v, cv2.INTER_NEAREST,
                                      borderMode=cv2.BORDER_REPLICATE)
        s, rng = self.s, self.rng
        sigma = s.depth_noise_a_m + s.depth_noise_b_per_m * depth * depth
        depth = (depth + sigma * rng.standard_normal(depth.shape).astype(np.float32)).astype(np.float32)
        h, w = depth.shape
        depth[rng.uniform(size=depth.shape) < s.hole_fraction] = np.nan
        for _ in range(s.hole_blobs):
            cu, cv = int(rng.integers(0, w)), int(rng.integers(0, h))
            r = int(rng.integers(2, max(3, w // 40)))
            depth[max(cv - r, 0) : cv + r, max(cu - r, 0) : cu + r] = np.nan
        with np.errstate(invalid="ignore"):
            depth[~(depth > 0)] = np.nan
        return Frame(color, depth, self.intrinsics, self.intrinsics, frame.depth_scale_m,
                     frame.device_timestamp_s, frame.host_timestamp_s, frame.frame_number)


def pixel_noise(
    sigma_px: float, size_px: tuple[int, int], rng: np.random.Generator
) -> Callable[[PointMeasurement | None, dict[str, ObstacleMeasurement]],
              tuple[PointMeasurement | None, dict[str, ObstacleMeasurement]]]:
    """Gaussian noise σ [px] on the target's and the obstacles' pixels (kept inside the image)."""
    hi = np.array([size_px[0] - 1.0, size_px[1] - 1.0])

    def noisy(y: np.ndarray) -> np.ndarray:
        return np.asarray(np.clip(y + sigma_px * rng.standard_normal(2), 0.0, hi))

    def apply(target: PointMeasurement | None, obstacles: dict[str, ObstacleMeasurement]) -> tuple[
        PointMeasurement | None, dict[str, ObstacleMeasurement]
    ]:
        t = None if target is None else PointMeasurement(noisy(np.asarray(target.y_px)), target.depth_m)
        obs = {
            k: dataclasses.replace(m, center_px=noisy(np.asarray(m.center_px))) for k, m in obstacles.items()
        }
        return t, obs

    return apply


# --------------------------------------------------------------------------- IBVS baseline


def ibvs_command(
    camera: cm.CameraTruth, kin: UR3Kinematics, q: np.ndarray, target: PointMeasurement | None,
    y_d_px: np.ndarray, gain_per_s: float, limits_rad_s: np.ndarray,
) -> np.ndarray:
    """Classical calibrated IBVS: u = −λ (L J_c)⁺ (s − s*), no safety filter [rad/s].

    s = ((u − c_x)/f_x, (v − c_y)/f_y) with the *true* intrinsics, L the point's 2x6
    interaction matrix at the measured depth Z (Chaumette & Hutchinson 2006), J_c the
    camera's 6x6 twist Jacobian from the flange Jacobian and the true mounting.
    """
    if target is None:
        return np.zeros(kin.nq)
    x = (target.y_px[0] - camera.cx_px) / camera.fx_px
    y = (target.y_px[1] - camera.cy_px) / camera.fy_px
    xd = (y_d_px[0] - camera.cx_px) / camera.fx_px
    yd = (y_d_px[1] - camera.cy_px) / camera.fy_px
    Z = target.depth_m
    L = np.array([
        [-1 / Z, 0.0, x / Z, x * y, -(1 + x * x), y],
        [0.0, -1 / Z, y / Z, 1 + y * y, -x * y, -x],
    ])
    R_c, _ = camera.extrinsic  # camera-from-flange rotation
    p_fc = camera.mount_xyz_m
    sk = cm.sk(p_fc)
    # camera twist (camera frame) from the flange twist (flange frame): v_c = R_c (v_f − p × ω_f)
    Ad = np.block([[R_c, -R_c @ sk], [np.zeros((3, 3)), R_c]])
    J_c = Ad @ kin.state(q).J_local
    e = np.array([x - xd, y - yd])
    u = -gain_per_s * np.linalg.pinv(L @ J_c, rcond=1e-4) @ e
    return limit_speed(u, limits_rad_s)[0]


# --------------------------------------------------------------------------- running


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")


@dataclass(frozen=True)
class TrialJob:
    """One run: a trial, an arm, the settings, the configuration (full resolution), where to record.

    The configuration travels with the job (loaded once by the caller), so that a worker
    never re-reads a file that may change while a campaign runs.
    """

    trial: Trial
    arm: str
    settings: CampaignSettings
    config: VscbfConfig
    record_dir: Path | None = None


class _SweptClearance:
    """The least true clearance to each obstacle over every physics step [m]."""

    def __init__(self, monitor: Any, n_obstacles: int):
        self.monitor = monitor
        self.min_m = [math.inf] * n_obstacles

    def __call__(self, data: Any) -> None:
        per = self.monitor(data).per_obstacle_m
        self.min_m = [min(a, b) for a, b in zip(self.min_m, per, strict=True)]


def run_trial_arm(job: TrialJob) -> dict[str, Any]:
    """Run one trial for one arm (or the :data:`SWEEP`); returns its JSON-ready result.

    The sweep runs the ``off`` arm with the obstacles' collisions disabled (nothing
    deflects it; the camera still sees them, and ``off`` ignores them) and measures the
    true clearance of the robot's end to each obstacle after every physics step: an
    obstacle *blocks the way* when the unfiltered arm's swept gripper, camera and flange
    reach it (clearance ≤ 0). Ground-truth geometry, not any arm's contacts.
    """
    from sim.closed_loop import ClosedLoop, ExperimentSettings
    from sim.experiment import with_mode
    from vscbf_service.record.run_record import RECORD_FILE

    trial, arm, s = job.trial, job.arm, job.settings
    full = campaign_config(job.config, s)
    cfg = scaled_config(with_mode(full, "off" if arm in ("ibvs", SWEEP) else arm), s.scale)
    camera = _scaled_camera(trial.camera, s.scale)
    size = (cfg.camera.width_px, cfg.camera.height_px)
    f_r = render_focal_px(camera, size)
    spec = trial_scene(load_scene("paper"), trial, s.scale, f_r, s)
    rng = _trial_rng(trial.seed, 10_000 + trial.index)  # the same noise for every arm
    distort = FrameDistorter(camera, size[0], size[1], f_r, s, rng)
    settings = ExperimentSettings(
        goal_px=s.goal_px * s.scale, hold_s=s.hold_s, servo_timeout_s=s.servo_timeout_s,
    )
    y_d = np.array(settings.y_d2_px) * s.scale
    record = (
        None if job.record_dir is None else job.record_dir / f"trial{trial.index:03d}-{arm}" / RECORD_FILE
    )
    loop = ClosedLoop(cfg, spec, settings=settings, frame_filter=distort, record_path=record,
                      noise=pixel_noise(s.pixel_noise_px * s.scale, size, rng), camera=camera)
    swept: _SweptClearance | None = None
    if arm == SWEEP:
        # after the monitors took their geoms: no contact with an obstacle from now on
        model = loop.model
        bodies = {model.body(o.name).id for o in spec.obstacles}
        for g in range(model.ngeom):
            if model.geom_bodyid[g] in bodies:
                model.geom_contype[g] = model.geom_conaffinity[g] = 0
        swept = _SweptClearance(loop.clearance, len(spec.obstacles))
        loop.on_step = swept
    controller = None
    if arm == "ibvs":
        limits = np.array(cfg.robot.operating_speed_limits_rad_s)

        def controller(lp: Any, _result: Any, target: PointMeasurement | None) -> np.ndarray:
            return ibvs_command(camera, lp.kin, lp.q, target, y_d, s.ibvs_gain_per_s, limits)

    wall0 = time.perf_counter()
    try:
        loop.track("place")
        loop.excite()
        servo = loop.servo("servo_place", y_d, controller=controller)
    finally:
        loop.close()
    st = loop.stats
    events = loop.contacts.events
    extra: dict[str, Any] = {}
    if swept is not None:
        extra = {
            "swept_clearance_m": dict(zip((o.name for o in spec.obstacles), swept.min_m, strict=True)),
            "blocked_by": [o.name for o, c in zip(spec.obstacles, swept.min_m, strict=True) if c <= 0.0],
        }
    return {
        "trial": trial.index, "arm": arm, "blocking": trial.blocking,
        "blocker_placed": trial.blocking,
        **extra,
        "contacts": [dataclasses.asdict(e) for e in events],
        # collisions with an obstacle that had an h_i in the cycle before: inside the
        # paper's assumptions (in the image, beyond the blind range); without: outside them
        "collisions_with_h": sum(e.h is not None for e in events),
        "collisions_without_h": sum(e.h is None for e in events),
        "converged": servo.converged,
        "final_pixel_error_px": servo.final_error_px / s.scale,
        "time_to_goal_s": servo.time_to_goal_s,
        "collisions": loop.contacts.episodes,
        "min_h": st.min_h, "min_clearance_m": st.min_clearance_m,
        "unprotected_contact_cycles": st.unprotected_cycles,
        "failed_cycles": st.failed_cycles, "failure": servo.reason,
        "sim_time_s": loop.sim.time_s, "wall_time_s": time.perf_counter() - wall0,
    }


def _progress(done: int, total: int, t0: float) -> None:
    width = 30
    frac = done / total if total else 1.0
    elapsed = time.perf_counter() - t0
    eta = elapsed / done * (total - done) if done else math.nan
    bar = "#" * round(width * frac) + "." * (width - round(width * frac))
    sys.stderr.write(f"\r[{bar}] {done}/{total} runs, {elapsed:.0f} s elapsed, eta {eta:.0f} s ")
    sys.stderr.flush()
    if done == total:
        sys.stderr.write("\n")


def run_campaign(
    trials: int, seed: int, *, out_dir: Path | None = None, jobs: int | None = None,
    settings: CampaignSettings | None = None, preset: str = "tuned", arms: Sequence[str] = ARMS,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``trials`` trials of every arm (in parallel over ``jobs`` processes); returns the table."""
    from sim.experiment import preset_config

    s = settings or CampaignSettings()
    cfg = preset_config(preset)
    base = load_scene("paper")
    trial_list = [make_trial(cfg, base, i, seed, s) for i in range(trials)]
    work = [TrialJob(t, arm, s, cfg) for t in trial_list for arm in (*arms, SWEEP)]
    jobs = jobs or min(2, os.cpu_count() or 1)
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    if progress:
        _progress(0, len(work), t0)
    if jobs <= 1:
        for job in work:
            results.append(run_trial_arm(job))
            if progress:
                _progress(len(results), len(work), t0)
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(jobs, initializer=_worker_init) as pool:
            for result in pool.imap_unordered(run_trial_arm, work):
                results.append(result)
                if progress:
                    _progress(len(results), len(work), t0)
    order = [*arms, SWEEP]
    results.sort(key=lambda r: (r["trial"], order.index(r["arm"])))
    results = mark_blocked(results)
    table = summarize(results, arms, s, trials, seed)
    table["wall_time_s"] = time.perf_counter() - t0
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "trials.json").write_text(json.dumps(jsonable(results), indent=1))
        (out_dir / "table.json").write_text(json.dumps(jsonable(table), indent=2))
        (out_dir / "table.md").write_text(markdown_table(table))
    return table


def mark_blocked(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Set every run's ``blocking`` from its trial's :data:`SWEEP` (``blocked_by`` not empty).

    Trials without a sweep keep ``blocking`` = a blocker was placed (``blocker_placed``).
    """
    blocked = {r["trial"]: bool(r["blocked_by"]) for r in results if r["arm"] == SWEEP}
    out = []
    for r in results:
        r = dict(r)
        if r["trial"] in blocked:
            r["blocking"] = blocked[r["trial"]]
        out.append(r)
    return out


def summarize(
    results: Sequence[dict[str, Any]], arms: Sequence[str], s: CampaignSettings, trials: int, seed: int
) -> dict[str, Any]:
    """Per arm: success, collision, h < 0 and unprotected-contact rates, clearance, time to goal.

    Blocked trials are those whose :data:`SWEEP` reached an obstacle (:func:`mark_blocked`);
    collisions are split by whether the obstacle had an h_i in the cycle before the contact.
    """
    per_arm = {}
    for arm in arms:
        rs = [r for r in results if r["arm"] == arm]
        n = len(rs)
        blocking = [r for r in rs if r["blocking"]]
        free = [r for r in rs if not r["blocking"]]
        success = [r for r in rs if r["converged"] and r["collisions"] == 0]
        times = [r["time_to_goal_s"] for r in success if math.isfinite(r["time_to_goal_s"])]
        clear = [r["min_clearance_m"] for r in rs]
        per_arm[arm] = {
            "trials": n,
            "success_rate": len(success) / n if n else math.nan,
            "collision_rate": sum(r["collisions"] > 0 for r in rs) / n if n else math.nan,
            "collision_rate_blocking": (
                sum(r["collisions"] > 0 for r in blocking) / len(blocking) if blocking else math.nan
            ),
            "collision_rate_free": sum(r["collisions"] > 0 for r in free) / len(free) if free else math.nan,
            "trials_min_h_below_0": sum(r["min_h"] < 0 for r in rs),
            "trials_contact_with_h_nonnegative": sum(
                r["collisions"] > 0 and r["min_h"] >= 0 for r in rs
            ),
            "blocked_trials_collided": sum(r["collisions"] > 0 for r in blocking),
            "free_trials_collided": sum(r["collisions"] > 0 for r in free),
            "collisions_with_h": sum(r.get("collisions_with_h", 0) for r in rs),
            "collisions_without_h": sum(r.get("collisions_without_h", 0) for r in rs),
            "trials_collision_with_h": sum(r.get("collisions_with_h", 0) > 0 for r in rs),
            "trials_collision_only_without_h": sum(
                r["collisions"] > 0 and r.get("collisions_with_h", 0) == 0 for r in rs
            ),
            "min_clearance_m": min(clear) if clear else math.nan,
            "median_min_clearance_m": float(np.median(clear)) if clear else math.nan,
            "median_time_to_goal_s": float(np.median(times)) if times else math.nan,
        }
    return {
        "trials": trials, "seed": seed,
        "blocking_trials": sum(r["blocking"] for r in results if r["arm"] == arms[0]),
        "blocker_placed_trials": sum(
            r.get("blocker_placed", r["blocking"]) for r in results if r["arm"] == arms[0]
        ),
        "resolution_px": [round(640 * s.scale), round(480 * s.scale)],
        "note": (
            f"rendered at {round(640 * s.scale)}x{round(480 * s.scale)} with the intrinsics, y_xi, y_d2, "
            "lambda, B and K scaled to match the 640x480 task"
        ),
        "arms": per_arm,
    }


def _pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:.0%}"


def _num(x: float, digits: int) -> str:
    return "–" if math.isnan(x) else f"{x:.{digits}f}"


def markdown_table(table: dict[str, Any]) -> str:
    """The campaign table as Markdown."""
    lines = [
        f"Campaign: {table['trials']} trials (seed {table['seed']}); a blocker was placed on the "
        f"predicted unfiltered path in {table['blocker_placed_trials']}, and an obstacle blocks the way "
        f"(the unfiltered arm's swept gripper, camera and flange reach it) in {table['blocking_trials']}; "
        f"{table['note']}.",
        "",
        "| arm | success | collisions | blocked trials collided | free trials collided | trials min h < 0 | "
        "collisions with h (in view) / without h | min clearance [m] | median min clearance [m] | "
        "median time to goal [s] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    nb = table["blocking_trials"]
    nf = table["trials"] - nb
    for arm, a in table["arms"].items():
        lines.append(
            f"| {arm} | {_pct(a['success_rate'])} | {_pct(a['collision_rate'])} | "
            f"{a['blocked_trials_collided']} of {nb} | {a['free_trials_collided']} of {nf} | "
            f"{a['trials_min_h_below_0']} | {a['collisions_with_h']} / {a['collisions_without_h']} | "
            f"{_num(a['min_clearance_m'], 4)} | {_num(a['median_min_clearance_m'], 4)} | "
            f"{_num(a['median_time_to_goal_s'], 2)} |"
        )
    return "\n".join(lines) + "\n"
