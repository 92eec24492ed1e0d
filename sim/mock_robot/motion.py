"""The mock controller's motion generators, one controller step at a time.

What ``movej``, ``movel``, ``speedj``, ``speedl``, ``servoj``, ``stopj`` and ``stopl``
do to the arm.

A URScript motion function starts a :class:`Motion` and blocks its thread until the
motion is finished (or replaced by a newer one). Every step :class:`MotionController`
steps the current motion, which commands the backend: a joint position reference
(``movej``, ``movel``, ``servoj``: the arm follows a planned path) or a joint velocity
target with an acceleration (``speedj``, ``speedl``, the stops). A step in which no
motion runs stops the arm as the controller does: velocity modes decelerate at the
last acceleration, position modes hold where the reference is.

Profiles: ``movej`` is a synchronised trapezoid in joint space (the leading joint at
``a``, ``v``; ``t`` stretches it), ``movel`` a trapezoid along the straight tool path
(position linear, orientation interpolated on the geodesic; the rotation alone when the
tool does not translate), solved by inverse kinematics at every step. ``servoj``
reaches its target in ``t``, moving the reference linearly (``lookahead_time`` and
``gain`` are checked for range; their filtering is not modelled: the mock tracks
ideally within the joint speed limits).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from sim.mock_robot.backend import BackendState, RobotBackend
from vscbf_service.control.kinematics import UR3Kinematics

#: a joint slower than this counts as at rest [rad/s]
REST_RAD_S = 1e-3
_IK_ITERATIONS = 100
Vector = Sequence[float] | np.ndarray


class IKError(ValueError):
    """No inverse-kinematics solution within the tolerance."""


class Kinematics:
    """UR3 forward and inverse kinematics in the controller's pose convention.

    A pose is ``(x, y, z, rx, ry, rz)``: position [m] and rotation vector [rad] of the
    flange in the base frame (no TCP offset). Not thread-safe: one per ticking thread.
    """

    def __init__(self, model: UR3Kinematics | None = None):
        self.model = model if model is not None else UR3Kinematics()

    def forward(self, q: Vector) -> tuple[np.ndarray, np.ndarray]:
        """Rotation (3x3) and position (3,) [m] at ``q`` [rad]."""
        return self.model.flange_pose(np.asarray(q, dtype=float))

    def pose(self, q: Vector) -> list[float]:
        """The pose at ``q`` [rad] as ``[x, y, z, rx, ry, rz]``."""
        R, p = self.forward(q)
        return [*p.tolist(), *pin.log3(R).tolist()]

    def jacobian_base(self, q: Vector) -> np.ndarray:
        """The 6x6 flange Jacobian in the base frame, rows [v; ω]."""
        st = self.model.state(np.asarray(q, dtype=float))
        J = np.empty((6, 6))
        J[:3] = st.R @ st.J_v
        J[3:] = st.R @ st.J_w
        return J

    def inverse(
        self,
        R_target: np.ndarray,
        p_target: np.ndarray,
        q_near: Vector,
        max_position_error_m: float = 1e-10,
        max_orientation_error_rad: float = 1e-10,
    ) -> np.ndarray:
        """Joint angles [rad] that put the flange at (R, p), nearest ``q_near`` (damped least squares).

        Raises IKError when no solution within the tolerances is found.
        """
        q = np.array(q_near, dtype=float)
        tol_p = max(max_position_error_m, 1e-10)
        tol_r = max(max_orientation_error_rad, 1e-10)
        for _ in range(_IK_ITERATIONS):
            st = self.model.state(q)
            e_p = p_target - st.xi
            e_r = pin.log3(R_target @ st.R.T)
            if np.linalg.norm(e_p) <= tol_p and np.linalg.norm(e_r) <= tol_r:
                return q
            J = np.vstack((st.R @ st.J_v, st.R @ st.J_w))
            e = np.concatenate((e_p, e_r))
            lam2 = 1e-6
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
            step = float(np.max(np.abs(dq)))
            if step > 0.5:
                dq *= 0.5 / step
            q = q + dq
        st = self.model.state(q)
        err_p = float(np.linalg.norm(p_target - st.xi))
        err_r = float(np.linalg.norm(pin.log3(R_target @ st.R.T)))
        if err_p <= max(tol_p, 1e-6) and err_r <= max(tol_r, 1e-6):
            return q
        raise IKError(
            f"no inverse kinematics solution (position error {err_p:.2e} m, orientation {err_r:.2e} rad)"
        )

    def inverse_pose(self, pose: Vector, q_near: Vector, **tolerances: float) -> np.ndarray:
        """:meth:`inverse` of a ``[x, y, z, rx, ry, rz]`` pose."""
        R = pin.exp3(np.asarray(pose[3:6], dtype=float))
        return self.inverse(R, np.asarray(pose[:3], dtype=float), q_near, **tolerances)


def trapezoid_duration(distance: float, v: float, a: float) -> float:
    """Time [s] to cover ``distance`` from rest to rest at speed ``v`` and acceleration ``a``."""
    if distance <= 0:
        return 0.0
    if distance < v * v / a:
        return 2.0 * math.sqrt(distance / a)
    return distance / v + v / a


def trapezoid_fraction(tau: float, duration: float, distance: float, v: float, a: float) -> float:
    """Fraction [0, 1] of ``distance`` covered at ``tau`` [s] on a trapezoid stretched to ``duration``."""
    natural = trapezoid_duration(distance, v, a)
    if duration <= 0 or natural <= 0:
        return 1.0
    t = min(max(tau, 0.0), duration) * natural / duration
    if distance < v * v / a:
        half = natural / 2
        s = 0.5 * a * t * t if t <= half else distance - 0.5 * a * (natural - t) ** 2
    else:
        t_acc = v / a
        if t <= t_acc:
            s = 0.5 * a * t * t
        elif t <= natural - t_acc:
            s = 0.5 * v * t_acc + v * (t - t_acc)
        else:
            s = distance - 0.5 * a * (natural - t) ** 2
    return min(max(s / distance, 0.0), 1.0)


class Motion:
    """One motion command; :meth:`step` commands the backend for one controller step."""

    #: "position" (the backend follows references) or "velocity" (speed targets)
    mode = "velocity"

    def __init__(self, name: str):
        self.name = name
        self.finished = False
        self.steps = 0
        self.accel = 1.0

    def step(self, backend: RobotBackend, state: BackendState, dt: float) -> None:
        """Command one step; set :attr:`finished` on the last one."""
        raise NotImplementedError


class JointPath(Motion):
    """A precomputed joint-space path: ``movej`` (trapezoid) or ``servoj`` (linear in ``t``)."""

    mode = "position"

    def __init__(self, name: str, q0: np.ndarray, q1: np.ndarray, duration_s: float, v: float, a: float,
                 linear: bool = False):
        super().__init__(name)
        self.q0, self.q1 = q0, q1
        self.delta = q1 - q0
        self.distance = float(np.max(np.abs(self.delta))) if self.delta.size else 0.0
        self.v, self.a = v, a
        self.accel = a
        self.duration = duration_s
        self.linear = linear

    def step(self, backend: RobotBackend, state: BackendState, dt: float) -> None:  # noqa: D102
        self.steps += 1
        tau = self.steps * dt
        if tau >= self.duration - 1e-9:
            q = self.q1
            self.finished = True
        elif self.linear:
            q = self.q0 + self.delta * (tau / self.duration)
        else:
            q = self.q0 + self.delta * trapezoid_fraction(tau, self.duration, self.distance, self.v, self.a)
        backend.set_position_target(q, dt)


class LinearPath(Motion):
    """``movel``: the flange on a straight line, orientation on the geodesic, IK every step."""

    mode = "position"

    def __init__(self, kin: Kinematics, q0: np.ndarray, pose1: Vector, v: float, a: float,
                 t: float = 0.0):
        super().__init__("movel")
        self.kin = kin
        self.R0, self.p0 = kin.forward(q0)
        self.R1 = pin.exp3(np.asarray(pose1[3:6], dtype=float))
        self.p1 = np.asarray(pose1[:3], dtype=float)
        self.log_rel = pin.log3(self.R0.T @ self.R1)
        length = float(np.linalg.norm(self.p1 - self.p0))
        angle = float(np.linalg.norm(self.log_rel))
        self.distance = length if length > 1e-6 else angle
        self.v, self.a = v, a
        self.accel = a
        self.duration = max(trapezoid_duration(self.distance, v, a), t)
        self.q = np.array(q0, dtype=float)
        # the end must be reachable before the arm sets off
        self.q_end = kin.inverse(self.R1, self.p1, q0)

    def step(self, backend: RobotBackend, state: BackendState, dt: float) -> None:  # noqa: D102
        self.steps += 1
        tau = self.steps * dt
        if tau >= self.duration - 1e-9 or self.distance <= 0:
            s = 1.0
            self.finished = True
        else:
            s = trapezoid_fraction(tau, self.duration, self.distance, self.v, self.a)
        R = self.R0 @ pin.exp3(self.log_rel * s)
        p = self.p0 + (self.p1 - self.p0) * s
        self.q = self.kin.inverse(R, p, self.q)
        backend.set_position_target(self.q, dt)


class SpeedJ(Motion):
    """``speedj(qd, a, t)``: accelerate to ``qd``; for ``t`` [s], else until reached."""

    def __init__(self, qd: np.ndarray, a: float, t: float, period_s: float):
        super().__init__("speedj")
        self.qd, self.accel = qd, a
        self.n = max(1, math.ceil(t / period_s - 1e-9)) if t > 0 else 0

    def step(self, backend: RobotBackend, state: BackendState, dt: float) -> None:  # noqa: D102
        self.steps += 1
        backend.set_velocity_target(self.qd, self.accel)
        if self.n:
            self.finished = self.steps >= self.n
        else:
            self.finished = bool(np.max(np.abs(np.asarray(state.qd_rad_s) - self.qd)) < REST_RAD_S)


class SpeedL(Motion):
    """``speedl(xd, a, t)``: the tool's base-frame twist ramps to ``xd`` at ``a``; joints by the Jacobian."""

    def __init__(self, kin: Kinematics, xd: np.ndarray, a: float, t: float, period_s: float,
                 start_twist: np.ndarray):
        super().__init__("speedl")
        self.kin = kin
        self.xd, self.a = xd, a
        self.accel = 10.0
        self.twist = start_twist.copy()
        self.n = max(1, math.ceil(t / period_s - 1e-9)) if t > 0 else 0

    def step(self, backend: RobotBackend, state: BackendState, dt: float) -> None:  # noqa: D102
        self.steps += 1
        delta = self.xd - self.twist
        norm = float(np.linalg.norm(delta))
        if norm > self.a * dt:
            delta *= self.a * dt / norm
        self.twist = self.twist + delta
        J = self.kin.jacobian_base(state.target_q_rad)
        qd = np.linalg.solve(J.T @ J + 1e-6 * np.eye(6), J.T @ self.twist)
        backend.set_velocity_target(qd, 1e3)
        reached = bool(np.linalg.norm(self.xd - self.twist) < 1e-9)
        self.finished = self.steps >= self.n if self.n else reached


class Stop(Motion):
    """``stopj(a)`` / ``stopl(a)``: decelerate to rest; finished when the joints are at rest."""

    def __init__(self, name: str, decel: float, limit_s: float, period_s: float):
        super().__init__(name)
        self.accel = decel
        self.limit = max(1, math.ceil(limit_s / period_s))

    def step(self, backend: RobotBackend, state: BackendState, dt: float) -> None:  # noqa: D102
        self.steps += 1
        backend.set_velocity_target((0.0,) * 6, self.accel)
        at_rest = max(abs(v) for v in state.qd_rad_s) < REST_RAD_S and max(
            abs(v) for v in state.target_qd_rad_s
        ) < REST_RAD_S
        self.finished = (self.steps > 1 and at_rest) or self.steps >= self.limit


class MotionController:
    """The current motion, stepped once per controller step; the arm stops when none runs."""

    def __init__(self, backend: RobotBackend, period_s: float):
        self.backend = backend
        self.period_s = period_s
        self.current: Motion | None = None
        self._last_mode = "velocity"
        self._last_accel = 1.0
        self._idle_held = False

    def start(self, motion: Motion) -> None:
        """Make ``motion`` the current one; a running motion is replaced (finished)."""
        if self.current is not None:
            self.current.finished = True
        self.current = motion

    def step(self) -> None:
        """Command this step: the current motion, or the stop of an idle arm."""
        m = self.current
        if m is not None and not m.finished:
            m.step(self.backend, self.backend.state(), self.period_s)
            self._last_mode, self._last_accel = m.mode, m.accel
            self._idle_held = False
            return
        self.current = None
        if self._last_mode == "position":
            if not self._idle_held:
                self.backend.hold()
                self._idle_held = True
        else:
            self.backend.set_velocity_target((0.0,) * 6, self._last_accel)

    def stop(self, decel: float) -> None:
        """Stop whatever runs: decelerate at ``decel`` [rad/s²] (the program ended)."""
        if self.current is not None:
            self.current.finished = True
            self.current = None
        self._last_mode, self._last_accel = "velocity", decel
        self.backend.set_velocity_target((0.0,) * 6, decel)
