"""One control cycle: kinematics, estimators, nominal controller, safety filter.

:class:`ControlCore` is pure (arrays in, arrays out): no sockets, files or threads.
The service loop, the demos and the benchmarks all drive it through
:meth:`ControlCore.step`, which returns a :class:`ControlStep`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

from vscbf_service.config import VscbfConfig, gain_matrix
from vscbf_service.control import camera_model as cm
from vscbf_service.control.cbf import ObstacleMeasurement
from vscbf_service.control.controller import limit_speed, servo_term
from vscbf_service.control.estimator import (
    AdaptiveEstimator,
    EstimatorStatus,
    check_measurement,
    gamma_diagonal,
)
from vscbf_service.control.fov import FovTarget
from vscbf_service.control.intervals import IntervalArray
from vscbf_service.control.kinematics import FlangeState, UR3Kinematics
from vscbf_service.control.safety_filter import ConstraintReport, FilterResult, ObstacleRow, SafetyFilter
from vscbf_service.errors import MeasurementError


class PointMeasurement(NamedTuple):
    """A tracked point as perception sees it: pixel y [px] and metric depth ᶜz [m]."""

    y_px: np.ndarray
    depth_m: float


class ControlStep(NamedTuple):
    """Everything one cycle computed, for the robot driver and for telemetry.

    ``u`` is the joint-velocity command to send [rad/s]; zero whenever ``ok`` is
    false (``reason`` says why). ``constraints`` holds each visible obstacle's h_i,
    its constraint margin, whether it is active, and its slack.
    """

    u: np.ndarray
    u_nom: np.ndarray
    ok: bool
    reason: str
    mode: str
    phase: str
    dy_px: np.ndarray | None
    constraints: tuple[ConstraintReport, ...]
    solver_status: str
    solve_time_s: float
    solver_iterations: int
    scaled_by: float
    slack: float
    target: EstimatorStatus | None
    obstacles: Mapping[str, EstimatorStatus]
    #: the field-of-view rows of a servo cycle in ``exact`` mode (h [px]; MATH.md §8)
    fov: tuple[ConstraintReport, ...] = ()

    @property
    def h(self) -> dict[str, float]:
        """h_i per obstacle name [m]."""
        return {c.name: c.h for c in self.constraints}


class ControlCore:
    """The VS-CBF controller of the paper, with MATH.md's corrections."""

    def __init__(self, cfg: VscbfConfig, kinematics: UR3Kinematics | None = None):
        self.cfg = cfg
        self.kin = kinematics if kinematics is not None else UR3Kinematics(cfg.robot.flange_frame)
        cam = cfg.camera
        self.image_size_px = (cam.width_px, cam.height_px)
        self.y_xi = np.array(cam.end_effector_px)
        self.nominal_camera = cm.CameraTruth.from_config(cam.nominal)
        self.box: IntervalArray = cm.theta_box(cam.bounds, cfg.workspace.point_box_m)
        self.point_box = np.array(cfg.workspace.point_box_m)
        self.limits = np.array(cfg.robot.operating_speed_limits_rad_s)
        self.B = gain_matrix(cfg.controller.B)
        self.K = gain_matrix(cfg.estimator.K)
        self.gamma = gamma_diagonal(cfg.estimator.gamma, self.box, cfg.estimator.scaling)
        self.filter = SafetyFilter(
            cfg.filter, self.box, self.limits, self.y_xi, self.kin.nq, self.image_size_px
        )
        self.target: AdaptiveEstimator | None = None
        self._target_fov_box: IntervalArray = self.box
        self.obstacles: dict[str, AdaptiveEstimator] = {}
        self._qdot_applied = np.zeros(self.kin.nq)

    # -- estimators ---------------------------------------------------------------------

    def initial_theta(
        self, flange: FlangeState, meas: PointMeasurement, box: IntervalArray | None = None
    ) -> np.ndarray:
        """θ̂(0): the nominal camera and the point back-projected from its first sighting.

        The point ᵇx̂ = T_e T_fc (ᶜz K̂⁻¹ [y; 1]) is clipped into the workspace box, so
        θ̂(0) lies in the θ box.
        """
        cam = self.nominal_camera
        ray = np.linalg.solve(cam.K, np.array([meas.y_px[0], meas.y_px[1], 1.0])) * meas.depth_m
        R_c, t_c = cam.extrinsic
        p_flange = R_c.T @ (ray - t_c)
        point = flange.R @ p_flange + flange.xi
        point = np.clip(point, self.point_box[:, 0], self.point_box[:, 1])
        box = self.box if box is None else box
        return np.clip(cm.theta_from_physical(cam, point), box.lo, box.hi)

    def sighting_box(self, flange: FlangeState, meas: PointMeasurement) -> IntervalArray:
        """The θ box of a point first seen now: its point box refined by the sighting.

        The point lies on the measured pixel's ray at the measured depth for every camera
        in the box (:func:`camera_model.sighting_point_box`); intersected with the
        workspace box when they overlap. The box stays valid while the point is fixed in
        the base frame, as obstacles are.
        """
        ws = self.cfg.workspace
        seen = cm.sighting_point_box(
            self.cfg.camera.bounds, flange, meas.y_px, meas.depth_m,
            pixel_tol_px=ws.sighting_pixel_tolerance_px, depth_tol_m=ws.sighting_depth_tolerance_m,
            depth_tol_rel=ws.sighting_depth_tolerance_rel,
        )
        point_box = cm.intersect_boxes(seen, ws.point_box_m) or seen
        return cm.theta_box(self.cfg.camera.bounds, point_box)

    def _estimator(
        self, name: str, flange: FlangeState, meas: PointMeasurement, box: IntervalArray | None = None
    ) -> AdaptiveEstimator:
        box = self.box if box is None else box
        return AdaptiveEstimator(
            self.initial_theta(flange, meas, box), box, self.K, self.gamma,
            self.cfg.estimator.memory_size, self.cfg.estimator.min_leverage,
            self.image_size_px, name=name,
        )

    def set_end_effector_px(self, y_xi_px: np.ndarray) -> None:
        """Use ``y_xi_px`` as y_ξ from now on (measured from the image, MATH.md §10) [px]."""
        y = np.asarray(y_xi_px, dtype=float)
        w, h = self.image_size_px
        if y.shape != (2,) or not np.all(np.isfinite(y)) or not (0 <= y[0] < w and 0 <= y[1] < h):
            raise MeasurementError(f"must be a finite pixel inside the {w}x{h} image, got {y}", what="y_xi")
        self.y_xi = y.copy()
        self.filter.y_xi = y.copy()

    def reset_target(self) -> None:
        """Forget the target estimator (a new feature point is tracked next)."""
        self.target = None

    # -- one cycle ----------------------------------------------------------------------

    def step(
        self,
        q: np.ndarray,
        dt_s: float,
        target: PointMeasurement | None,
        obstacles: Mapping[str, ObstacleMeasurement],
        y_d_px: np.ndarray | None = None,
        u_reference: np.ndarray | None = None,
        phase: str = "servo",
    ) -> ControlStep:
        """Run one cycle at joint angles ``q`` [rad], ``dt_s`` after the previous one.

        With ``y_d_px`` the nominal command is (27a); with ``u_reference`` instead it is
        that velocity (excitation motions); with neither it is zero. Bad measurements
        raise :class:`MeasurementError` before any estimator changes.
        """
        # Validate everything first: a refused cycle changes no state.
        if target is not None:
            check_measurement(target.y_px, target.depth_m, self.image_size_px, "target")
        checked = {name: m.checked(name) for name, m in obstacles.items()}
        w, h = self.image_size_px
        for name, m in checked.items():
            u, v = m.center_px[0], m.center_px[1]  # finite, checked above
            if not (0.0 <= u <= w - 1 and 0.0 <= v <= h - 1):
                raise MeasurementError(f"pixel ({u:.1f}, {v:.1f}) is outside the {w}x{h} image", what=name)
        if y_d_px is not None:
            y_d = np.asarray(y_d_px, dtype=float)
            if y_d.shape != (2,) or not np.all(np.isfinite(y_d)):
                raise MeasurementError(f"desired pixel must be a finite (2,) array, got {y_d}", what="y_d")
            if target is None:
                raise MeasurementError("servoing needs a target measurement", what="target")
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise MeasurementError(f"time step must be finite and > 0 s, got {dt_s}", what="dt")

        flange = self.kin.state(q)
        P = cm.motion_regressor(flange)
        r = cm.regressor_row(flange)
        qdot_prev = self._qdot_applied

        # Estimators: the target's with the servo term of (27b), the obstacles' (34).
        target_status = None
        dy = None
        if target is not None:
            y = np.asarray(target.y_px, dtype=float)
            if self.target is None:
                self.target = self._estimator("target", flange, target)
                # the field-of-view rows' θ box: refined at the first sighting like an
                # obstacle's (sound while the target stays fixed in the base frame, as it
                # does while it is servoed)
                self._target_fov_box = (self.sighting_box(flange, target)
                                        if self.cfg.workspace.refine_at_first_sighting else self.box)
            g = None
            if y_d_px is not None:
                dy = y - np.asarray(y_d_px, dtype=float)
                g = servo_term(P, qdot_prev, y, self.B, dy, target.depth_m)
            target_status = self.target.update_checked(r, y, float(target.depth_m), dt_s, g)
        obstacle_status: dict[str, EstimatorStatus] = {}
        rows = []
        for name, m in checked.items():
            pm = PointMeasurement(np.asarray(m.center_px, dtype=float), m.point_depth_m)
            est = self.obstacles.get(name)
            if est is None:
                box = self.sighting_box(flange, pm) if self.cfg.workspace.refine_at_first_sighting else None
                est = self.obstacles[name] = self._estimator(name, flange, pm, box)
            obstacle_status[name] = est.update_checked(r, pm.y_px, pm.depth_m, dt_s)
            rows.append(ObstacleRow(name, m, est.theta, est.box))

        # Nominal command.
        if dy is not None and self.target is not None:
            N = cm.motion_rows(self.target.theta, P)
            A_hat = cm.interaction_matrix(N, np.asarray(target.y_px, dtype=float))  # type: ignore[union-attr]
            u_nom, _ = limit_speed(-A_hat.T @ (self.B @ dy), self.limits)
        elif u_reference is not None:
            u_nom, _ = limit_speed(np.asarray(u_reference, dtype=float), self.limits)
        else:
            u_nom = np.zeros(self.kin.nq)

        # Assumption 2 enforced while servoing: the target's pixel stays in the image
        fov = None
        if dy is not None and target is not None and self.target is not None:
            fov = FovTarget(np.asarray(target.y_px, dtype=float), float(target.depth_m), self._target_fov_box)
        result: FilterResult = self.filter.solve(u_nom, P, rows, fov)
        self._qdot_applied = result.u.copy()
        return ControlStep(
            u=result.u, u_nom=u_nom, ok=result.ok, reason=result.reason, mode=result.mode,
            phase=phase, dy_px=dy, constraints=result.constraints, solver_status=result.status,
            solve_time_s=result.solve_time_s, solver_iterations=result.iterations,
            scaled_by=result.scaled_by, slack=result.slack_total, target=target_status,
            obstacles=obstacle_status, fov=result.fov,
        )

    def command_applied(self, qdot_rad_s: np.ndarray) -> None:
        """Tell the core which velocity the robot actually applied (e.g. after a stop)."""
        self._qdot_applied = np.asarray(qdot_rad_s, dtype=float).copy()
