"""A trial drawn from ``(seed, index)``: the true camera, the start, the blocker on the unfiltered path."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim.campaign.settings import (
    _END_POINTS_IN_TOOL_M,
    FINGERTIP_IN_TOOL_M,
    OBJECT_PARKED_XY_M,
    CampaignSettings,
)
from sim.kinematic import KinematicScenario, run_kinematic, sample_camera
from sim.scene import MarkerSpec, ObstacleSpec, SceneSpec
from sim.scene.ur3 import TCP_IN_FLANGE_M
from vscbf_service.config import VscbfConfig
from vscbf_service.control import camera_model as cm
from vscbf_service.control.kinematics import UR3Kinematics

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


#: the mounting's requirement (issue 13): the tool centre point projects this far inside the image
TCP_MARGIN_PX = 40.0


def _camera_seeing_the_gripper(cfg: VscbfConfig, rng: np.random.Generator) -> cm.CameraTruth:
    """A camera from Assumption 1's box, mounted so that the tool centre point is in view.

    The box (±2 cm, ±5° at 10 cm from the tool centre point) also holds mountings whose
    image misses the gripper; they are not the set-up (the camera is adjusted until it sees
    the gripper, as the paper's is) and are drawn again.
    """
    w, h = cfg.camera.width_px, cfg.camera.height_px
    for _ in range(1000):
        camera = sample_camera(cfg.camera.bounds, rng)
        R_c, t_c = camera.extrinsic
        p = R_c @ TCP_IN_FLANGE_M + t_c
        u, v = (camera.K @ p)[:2] / p[2]
        if p[2] > 0 and min(u, v, w - u, h - v) >= TCP_MARGIN_PX:
            return camera
    raise RuntimeError("no camera of the box sees the tool centre point")  # pragma: no cover


def make_trial(cfg: VscbfConfig, base: SceneSpec, index: int, seed: int, settings: CampaignSettings) -> Trial:
    """Draw trial ``index`` of campaign ``seed`` (``cfg`` at full resolution).

    The task: carrying height, the place marker in view off-centre; servo it to y_d2.
    """
    from vscbf_service.task.motion import down_rotation
    from vscbf_service.task.sequencer import Y_D2_PX

    cfg = campaign_config(cfg, settings)
    rng = _trial_rng(seed, index)
    kin = UR3Kinematics(cfg.robot.flange_frame)
    camera = _camera_seeing_the_gripper(cfg, rng)
    size = (cfg.camera.width_px, cfg.camera.height_px)
    R_start = kin.state(np.array(base.robot.start_q_rad)).R
    start_yaw = math.atan2(R_start[1, 0], R_start[0, 0])  # the scene's start pose: its tool x axis
    nominal = cm.CameraTruth.from_config(cfg.camera.nominal)
    K_inv = np.linalg.inv(nominal.K)
    R_fc = cm.rpy_matrix(nominal.mount_rpy_rad)
    y_d2 = np.array(Y_D2_PX)
    for _ in range(500):
        xy = np.array(base.place.xy_m) + rng.uniform(-1, 1, 2) * settings.object_jitter_m
        marker = np.array([*xy, 0.003])
        # where the marker starts in the (nominal) image, at least start_offset_px from y_d2
        # above the gripper: the fingers fill the image's lower corners and the fiducial
        # its lower middle (from v ≈ 0.62 H down, camera tilted towards the gripper)
        y0 = rng.uniform([0.2 * size[0], 70.0], [0.8 * size[0], 0.6 * size[1]])
        if np.linalg.norm(y0 - y_d2) < settings.start_offset_px:
            continue
        R = down_rotation(start_yaw + rng.uniform(-0.4, 0.4))
        # the nominal camera's ray through y0 (base frame); the flange at the drawn height
        ray = R @ R_fc @ (K_inv @ np.array([y0[0], y0[1], 1.0]))
        if ray[2] > -0.2:
            continue
        p_flange_z = rng.uniform(*settings.start_height_m)
        depth = (p_flange_z + (R @ nominal.mount_xyz_m)[2] - marker[2]) / -ray[2]
        p_cam = marker - depth * ray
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
