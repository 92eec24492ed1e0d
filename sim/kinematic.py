"""Kinematic closed loop through the *true* projection (no rendering).

The robot is a perfect velocity source (joint velocities integrated exactly over
each period); the camera is a :class:`~vscbf_service.control.camera_model.CameraTruth` that
the controller does not know. This is the proof of the control core on its own:
everything the controller sees comes from ``camera_model.project`` with the truth.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from vscbf_service.config import CameraBoundsConfig, VscbfConfig
from vscbf_service.control import camera_model as cm
from vscbf_service.control.cbf import ObstacleMeasurement
from vscbf_service.control.core import ControlCore, ControlStep, PointMeasurement
from vscbf_service.control.excitation import excitation_command
from vscbf_service.control.kinematics import UR3Kinematics

#: the UR3 looking straight down at the table, camera about 0.29 m above it
Q_START = np.array([0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])

def sample_camera(bounds: CameraBoundsConfig, rng: np.random.Generator) -> cm.CameraTruth:
    """A camera drawn uniformly from the physical box of Assumption 1."""

    def u(lo_hi: tuple[float, float]) -> float:
        return float(rng.uniform(*lo_hi))

    return cm.CameraTruth(
        u(bounds.fx_px), u(bounds.fy_px), u(bounds.cx_px), u(bounds.cy_px),
        np.array([u(i) for i in bounds.mount_xyz_m]),
        np.array([u(i) for i in bounds.mount_rpy_rad]),
    )


@dataclass(frozen=True)
class PointObstacle:
    """An obstacle reduced to a point ᵇx [m] with a constant pixel radius r_O [px]."""

    name: str
    point_m: np.ndarray
    radius_px: float


@dataclass(frozen=True)
class KinematicScenario:
    """Start pose, target, desired pixel, obstacles and the true camera."""

    camera: cm.CameraTruth
    q0: np.ndarray
    target_m: np.ndarray
    y_d_px: np.ndarray
    obstacles: tuple[PointObstacle, ...] = ()


@dataclass
class KinematicRun:
    """Per-cycle record of one closed-loop run."""

    mode: str
    names: tuple[str, ...]
    t_s: list[float] = field(default_factory=list)
    phase: list[str] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
    y_px: list[np.ndarray] = field(default_factory=list)
    dy_norm_px: list[float] = field(default_factory=list)
    h: list[np.ndarray] = field(default_factory=list)
    u_nom: list[np.ndarray] = field(default_factory=list)
    u: list[np.ndarray] = field(default_factory=list)
    theta_rel_err: list[float] = field(default_factory=list)
    slack: list[float] = field(default_factory=list)
    ok: list[bool] = field(default_factory=list)
    cycle_s: list[float] = field(default_factory=list)
    time_to_goal_s: float = math.inf
    final_theta_rel_err: float = math.nan

    def min_h(self) -> float:
        """Smallest h_i over all cycles and visible obstacles [m] (inf if none seen)."""
        vals = np.array([np.nanmin(h) for h in self.h if h.size and np.any(np.isfinite(h))])
        return float(vals.min()) if vals.size else math.inf

    def summary(self) -> dict[str, object]:
        """A JSON-ready summary."""
        return {
            "mode": self.mode,
            "cycles": len(self.t_s),
            "sim_time_s": self.t_s[-1] if self.t_s else 0.0,
            "final_pixel_error_px": self.dy_norm_px[-1] if self.dy_norm_px else math.nan,
            "time_to_goal_s": self.time_to_goal_s,
            "min_h": self.min_h(),
            "theta_rel_err_final": self.final_theta_rel_err,
            "theta_rel_err_after_excitation": self.theta_error_at_phase_end("excite"),
            "slack_cycles": int(sum(s > 1e-9 for s in self.slack)),
            "failed_cycles": int(sum(not ok for ok in self.ok)),
            "cycle_p50_us": float(np.median(self.cycle_s) * 1e6) if self.cycle_s else math.nan,
        }

    def theta_error_at_phase_end(self, phase: str) -> float:
        """θ̂'s relative error at the last cycle of ``phase``."""
        idx = [i for i, p in enumerate(self.phase) if p == phase]
        return self.theta_rel_err[idx[-1]] if idx else math.nan


def measure(
    scenario: KinematicScenario, kin: UR3Kinematics, q: np.ndarray, size_px: tuple[int, int]
) -> tuple[PointMeasurement | None, dict[str, ObstacleMeasurement], np.ndarray, np.ndarray]:
    """What the camera sees at q: target, visible obstacles, and their true pixels/depths."""
    flange = kin.state(q)
    w, h = size_px

    def visible(y: np.ndarray, z: float) -> bool:
        return bool(z > 0.01 and 0.0 <= y[0] <= w - 1 and 0.0 <= y[1] <= h - 1)

    y, z = cm.project(scenario.camera, flange, scenario.target_m)
    target = PointMeasurement(y, z) if visible(y, z) else None
    obstacles = {}
    for ob in scenario.obstacles:
        yo, zo = cm.project(scenario.camera, flange, ob.point_m)
        if visible(yo, zo):
            obstacles[ob.name] = ObstacleMeasurement(yo, ob.radius_px, zo, zo)
    return target, obstacles, y, np.array([z])


def run_kinematic(
    cfg: VscbfConfig,
    scenario: KinematicScenario,
    *,
    mode: str | None = None,
    max_time_s: float = 30.0,
    goal_px: float = 0.5,
    stop_at_goal: bool = True,
    kinematics: UR3Kinematics | None = None,
) -> KinematicRun:
    """Close the loop at ``cfg.loop.rate_hz``: excitation, then servo to y_d."""
    if mode is not None:
        cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, mode=mode))  # type: ignore[arg-type]
    kin = kinematics if kinematics is not None else UR3Kinematics(cfg.robot.flange_frame)
    core = ControlCore(cfg, kin)
    size = core.image_size_px
    dt = 1.0 / cfg.loop.rate_hz
    names = tuple(o.name for o in scenario.obstacles)
    run = KinematicRun(cfg.filter.mode, names)
    q = scenario.q0.astype(float).copy()
    theta_true = cm.theta_from_physical(scenario.camera, scenario.target_m)
    n_cycles = round(max_time_s / dt)
    settled = 0
    for k in range(n_cycles):
        t = k * dt
        target, obstacles, y_true, _ = measure(scenario, kin, q, size)
        excite = t < cfg.loop.excitation_s
        phase = "excite" if excite else ("servo" if target is not None else "lost")
        t0 = time.perf_counter()
        step: ControlStep = core.step(
            q, dt, target, obstacles,
            y_d_px=scenario.y_d_px if phase == "servo" else None,
            u_reference=(
                excitation_command(t, q, scenario.q0, cfg.loop.excitation_amplitude_rad,
                                   cfg.loop.excitation_s)
                if excite else None
            ),
            phase=phase,
        )
        run.cycle_s.append(time.perf_counter() - t0)
        dy = float(np.linalg.norm(y_true - scenario.y_d_px))
        h_by_name = step.h
        run.t_s.append(t)
        run.phase.append(phase)
        run.q.append(q.copy())
        run.y_px.append(y_true.copy())
        run.dy_norm_px.append(dy)
        run.h.append(np.array([h_by_name.get(n, np.nan) for n in names]))
        run.u_nom.append(step.u_nom.copy())
        run.u.append(step.u.copy())
        err = (
            float(np.linalg.norm(core.target.theta - theta_true) / np.linalg.norm(theta_true))
            if core.target is not None else math.nan
        )
        run.theta_rel_err.append(err)
        run.slack.append(step.slack)
        run.ok.append(step.ok)
        if not excite and dy < goal_px:
            settled += 1
            if math.isinf(run.time_to_goal_s):
                run.time_to_goal_s = t - cfg.loop.excitation_s
            if stop_at_goal and settled >= int(cfg.loop.rate_hz):  # held for a second
                break
        else:
            settled = 0
        q = q + step.u * dt  # exact for a velocity held over the period
    run.final_theta_rel_err = run.theta_rel_err[-1] if run.theta_rel_err else math.nan
    return run


def place_obstacles_on_path(
    cfg: VscbfConfig,
    scenario: KinematicScenario,
    fractions: Sequence[float] = (0.3, 0.6),
    depth_m: float = 0.12,
    radius_px: float = 40.0,
    kinematics: UR3Kinematics | None = None,
) -> KinematicScenario:
    """Put point obstacles across the unfiltered path.

    Runs the loop without a filter and no obstacles, then places obstacle i on the
    ray through the end effector's pixel y_ξ, ``depth_m`` in front of the camera, at
    the moment the servo phase is ``fractions[i]`` of the way to the goal. An
    unfiltered run then drives each h_i to λ(−r_O²) + depth − d_s < 0. The depth is
    inside d_s (0.15 m) but beyond the blind range, 0.12 m: with the camera tilted
    towards the gripper (issue 13) a point 5 cm from the lens on y_ξ's ray was out of view
    until the camera was nearly there, so `exact` never saw it.
    """
    kin = kinematics if kinematics is not None else UR3Kinematics(cfg.robot.flange_frame)
    free = dataclasses.replace(scenario, obstacles=())
    nominal = run_kinematic(cfg, free, mode="off", kinematics=kin)
    servo = [i for i, p in enumerate(nominal.phase) if p == "servo"]
    if not servo:
        raise ValueError("the nominal run has no servo phase")
    end = servo[-1] if math.isinf(nominal.time_to_goal_s) else servo[0] + int(
        nominal.time_to_goal_s * cfg.loop.rate_hz
    )
    cam = scenario.camera
    y_xi = np.array(cfg.camera.end_effector_px)
    obstacles = []
    for i, f in enumerate(fractions):
        k = servo[0] + int(f * (end - servo[0]))
        flange = kin.state(nominal.q[k])
        ray = np.linalg.solve(cam.K, np.array([y_xi[0], y_xi[1], 1.0])) * depth_m
        R_c, t_c = cam.extrinsic
        point = flange.R @ (R_c.T @ (ray - t_c)) + flange.xi
        obstacles.append(PointObstacle(f"obstacle_{i + 1}", point, radius_px))
    return dataclasses.replace(scenario, obstacles=tuple(obstacles))


def corner_camera(bounds: CameraBoundsConfig, corner: int) -> cm.CameraTruth:
    """The camera at corner ``corner`` (0..1023) of the physical box.

    Bit i picks lo (0) or hi (1) for fx, fy, cx, cy, mount x, y, z, roll, pitch, yaw.
    """
    bits = [(corner >> i) & 1 for i in range(10)]
    ivs = [bounds.fx_px, bounds.fy_px, bounds.cx_px, bounds.cy_px, *bounds.mount_xyz_m, *bounds.mount_rpy_rad]
    v = [iv[b] for iv, b in zip(ivs, bits, strict=True)]
    return cm.CameraTruth(v[0], v[1], v[2], v[3], np.array(v[4:7]), np.array(v[7:10]))


def scenario_for_camera(
    cfg: VscbfConfig, camera: cm.CameraTruth, *, with_obstacles: bool = True,
    kinematics: UR3Kinematics | None = None,
) -> KinematicScenario:
    """The kinematic proof's task for a given true camera: servo the target to y_d1.

    The target lies where every camera in the box sees it from the start pose; with
    obstacles, two are placed across the unfiltered path (:func:`place_obstacles_on_path`).
    """
    kin = kinematics if kinematics is not None else UR3Kinematics(cfg.robot.flange_frame)
    # seen at the nominal camera's centre from Q_START; every camera of the box sees it >= 80 px
    # inside the image (re-derived for the tilted mounting, issue 13)
    target = np.array([-0.168, -0.112, 0.0])
    scenario = KinematicScenario(camera, Q_START.copy(), target, np.array([461.0, 460.0]))
    return place_obstacles_on_path(cfg, scenario, kinematics=kin) if with_obstacles else scenario


def default_scenario(
    cfg: VscbfConfig, seed: int | None = 0, *, with_obstacles: bool = True
) -> KinematicScenario:
    """The kinematic proof's scenario with a camera drawn from the box (seeded).

    ``seed=None`` uses the nominal camera as the truth.
    """
    if seed is None:
        camera = cm.CameraTruth.from_config(cfg.camera.nominal)
    else:
        camera = sample_camera(cfg.camera.bounds, np.random.default_rng(seed))
    return scenario_for_camera(cfg, camera, with_obstacles=with_obstacles)


def proof_cameras(n_seeds: int = 24, n_corners: int = 32) -> list[tuple[str, int]]:
    """The cameras of the kinematic proof: seeded draws and corners of the box.

    Corners 0, 1023, 341 and 682 (all lo, all hi, alternating) come first, then
    corners drawn without repetition from a fixed generator.
    """
    fixed = [0, 1023, 341, 682]
    rest = [int(c) for c in np.random.default_rng(7).choice(1024, 64, replace=False) if c not in fixed]
    corners = (fixed + rest)[:n_corners]
    return [("seed", s) for s in range(n_seeds)] + [("corner", c) for c in corners]


def proof_sweep(
    cfg: VscbfConfig, cameras: Sequence[tuple[str, int]], kinematics: UR3Kinematics | None = None
) -> dict[str, object]:
    """Run the kinematic proof (exact, paper, off) for each camera; aggregate the figures."""
    kin = kinematics if kinematics is not None else UR3Kinematics(cfg.robot.flange_frame)
    rows = []
    for kind, k in cameras:
        cam = (sample_camera(cfg.camera.bounds, np.random.default_rng(k)) if kind == "seed"
               else corner_camera(cfg.camera.bounds, k))
        scenario = scenario_for_camera(cfg, cam, kinematics=kin)
        runs = {m: run_kinematic(cfg, scenario, mode=m, kinematics=kin) for m in ("exact", "paper", "off")}
        rows.append({
            "camera": f"{kind}{k}",
            **{f"{m}_{key}": runs[m].summary()[key] for m in runs
               for key in ("final_pixel_error_px", "time_to_goal_s", "min_h", "theta_rel_err_final")},
        })

    def arr(key: str) -> np.ndarray:
        return np.array([r[key] for r in rows], dtype=float)

    exact_t, paper_t = arr("exact_time_to_goal_s"), arr("paper_time_to_goal_s")
    return {
        "cameras": len(rows),
        "exact_converged": int(np.sum(arr("exact_final_pixel_error_px") < 0.5)),
        "exact_theta_below_1pct": int(np.sum(arr("exact_theta_rel_err_final") < 0.01)),
        "exact_theta_rel_err_max": float(arr("exact_theta_rel_err_final").max()),
        "exact_min_h": float(arr("exact_min_h").min()),
        "exact_h_negative": int(np.sum(arr("exact_min_h") < 0)),
        "off_h_negative": int(np.sum(arr("off_min_h") < 0)),
        "paper_reached_goal": int(np.sum(np.isfinite(paper_t))),
        "exact_no_later_than_paper": int(np.sum(exact_t <= paper_t)),
        "exact_time_to_goal_median_s": float(np.median(exact_t)),
        "off_time_to_goal_median_s": float(np.median(arr("off_time_to_goal_s"))),
        "paper_time_to_goal_median_s": float(np.median(paper_t)),
        "rows": rows,
    }
