"""The eye-in-hand camera in the paper's 39-parameter linear form (MATH.md §1–4).

A feature point fixed in the base frame at ᵇx is seen in the flange frame at
``c(q) = Rᵀ(ᵇx − ξ)``, and ``ᶜz [y; 1] = M [c; 1]`` with ``M = K [R_c t_c] = [Ω χ]``.
Row k of ``M [c; 1]`` is ``θ_kᵀ r(q)`` with

- ``θ_k = [vec(Ω_k ᵇxᵀ) (9), Ω_k (3), χ_k (1)]`` (row-major vec) and
- ``r(q) = [vec(Rᵀ) (9), −Rᵀξ (3), 1]``,

so ``ᶜz [y; 1] = Φ(q) θ`` with ``θ = [θ_1; θ_2; θ_3] ∈ R³⁹`` and
``Φ = blockdiag(r, r, r)``. Velocities enter through the 13x6 *motion regressor*
``P(q)``: ``ρ(q, q̇) = P(q) q̇ = [vec(−sk(ω)Rᵀ), sk(ω)Rᵀξ − v, 0]`` with
``ω = J_ω q̇``, ``v = J_v q̇`` (LOCAL Jacobian), and then

- ``Ω_k (∂c/∂q) q̇ = θ_kᵀ ρ(q, q̇)``, so ``N(θ) = Θ P`` (3x6, Θ = θ as 3x13) holds the
  rows ``Ω_k ∂c/∂q`` without needing ᵇx on its own;
- ``A = [N_1 − u N_3; N_2 − v N_3]`` (depth-independent interaction matrix, 2x6) and
  ``aᵀ = N_3`` (1x6), with ``ẏ = A q̇ / ᶜz`` and ``ᶜż = aᵀ q̇``;
- ``Y_z(q, q̇) = blockdiag(ρ, ρ, ρ)`` and ``Y = [Y_z,1 − u Y_z,3; Y_z,2 − v Y_z,3]`` give
  ``A q̇ = Y θ`` and ``aᵀ q̇ = Y_z,3 θ`` exactly.

All functions are pure: arrays in, arrays out.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from vscbf_service.config import CameraBoundsConfig, CameraPhysicalConfig, Intervals
from vscbf_service.control.intervals import IntervalArray, interval_cos, interval_sin
from vscbf_service.control.kinematics import FlangeState

N_THETA = 39
N_ROW = 13

# E[a] = sk(e_a): sk(ω) = Σ_a ω_a E[a].
_E = np.zeros((3, 3, 3))
_E[0, 2, 1], _E[0, 1, 2] = 1.0, -1.0
_E[1, 0, 2], _E[1, 2, 0] = 1.0, -1.0
_E[2, 1, 0], _E[2, 0, 1] = 1.0, -1.0


def sk(x: np.ndarray) -> np.ndarray:
    """The skew-symmetric matrix of a 3-vector: sk(x) y = x × y."""
    return np.array([[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]])


def rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) for rpy = [roll, pitch, yaw] [rad]."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


@dataclass(frozen=True)
class CameraTruth:
    """Physical camera parameters (intrinsics [px], mounting [m], [rad]).

    The mounting is the camera's pose in the flange frame: optical centre
    ``mount_xyz_m`` and orientation ``rpy_matrix(mount_rpy_rad)`` (optical axis +z).
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    mount_xyz_m: np.ndarray
    mount_rpy_rad: np.ndarray

    @staticmethod
    def from_config(cfg: CameraPhysicalConfig) -> CameraTruth:
        """From a configuration section."""
        return CameraTruth(
            cfg.fx_px, cfg.fy_px, cfg.cx_px, cfg.cy_px,
            np.array(cfg.mount_xyz_m), np.array(cfg.mount_rpy_rad),
        )

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix (3x3) [px]."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0, 0, 1.0]])

    @property
    def extrinsic(self) -> tuple[np.ndarray, np.ndarray]:
        """(R_c, t_c): flange-frame point p maps to camera-frame R_c p + t_c."""
        R_fc = rpy_matrix(self.mount_rpy_rad)
        return R_fc.T, -R_fc.T @ self.mount_xyz_m

    @property
    def M(self) -> np.ndarray:
        """The 3x4 perspective projection matrix M = K [R_c t_c] = [Ω χ]."""
        R_c, t_c = self.extrinsic
        return self.K @ np.hstack([R_c, t_c[:, None]])


def theta_from_physical(camera: CameraTruth, point_m: np.ndarray) -> np.ndarray:
    """θ ∈ R³⁹ for a camera and a point ᵇx [m] in the base frame."""
    M = camera.M
    Omega, chi = M[:, :3], M[:, 3]
    rows = [np.concatenate([np.outer(Omega[k], point_m).ravel(), Omega[k], chi[k : k + 1]]) for k in range(3)]
    return np.concatenate(rows)


def regressor_row(flange: FlangeState) -> np.ndarray:
    """r(q) = [vec(Rᵀ), −Rᵀξ, 1] (13,)."""
    Rt = flange.R.T
    return np.concatenate([Rt.ravel(), -Rt @ flange.xi, [1.0]])


def Phi(flange: FlangeState) -> np.ndarray:
    """Φ(q) = blockdiag(r, r, r) (3x39)."""
    r = regressor_row(flange)
    out = np.zeros((3, N_THETA))
    for k in range(3):
        out[k, k * N_ROW : (k + 1) * N_ROW] = r
    return out


def motion_regressor(flange: FlangeState) -> np.ndarray:
    """P(q) (13x6): ρ(q, q̇) = P q̇ = [vec(−sk(ω)Rᵀ), sk(ω)Rᵀξ − v, 0]."""
    Rt = flange.R.T
    J_v, J_w = flange.J_local[:3], flange.J_local[3:]
    n = J_w.shape[1]
    P = np.zeros((N_ROW, n))
    G = (_E @ Rt).reshape(3, 9)  # row a: vec(sk(e_a) Rᵀ)
    P[:9] = -(G.T @ J_w)
    P[9:12] = -sk(Rt @ flange.xi) @ J_w - J_v
    return P


def motion_rows(theta: np.ndarray, P: np.ndarray) -> np.ndarray:
    """N = Θ P (3x6): row k is Ω_k ∂c/∂q."""
    return theta.reshape(3, N_ROW) @ P


def interaction_matrix(N: np.ndarray, y_px: np.ndarray) -> np.ndarray:
    """A(q, y) (2x6) from the motion rows N = Θ P at the pixel y = [u, v]."""
    return N[:2] - np.outer(y_px, N[2])


def depth_row(N: np.ndarray) -> np.ndarray:
    """aᵀ(q) (6,) from the motion rows: ᶜż = aᵀ q̇."""
    return N[2]


def dc_dq(flange: FlangeState, point_m: np.ndarray) -> np.ndarray:
    """∂c/∂q = sk(c) J_ω − J_v (3x6), c = Rᵀ(ᵇx − ξ) (MATH.md §3)."""
    c = flange.R.T @ (point_m - flange.xi)
    return sk(c) @ flange.J_local[3:] - flange.J_local[:3]


def Y_z(P: np.ndarray, qdot: np.ndarray) -> np.ndarray:
    """Y_z(q, q̇) = blockdiag(ρ, ρ, ρ) (3x39), ρ = P q̇."""
    rho = P @ qdot
    out = np.zeros((3, N_THETA))
    for k in range(3):
        out[k, k * N_ROW : (k + 1) * N_ROW] = rho
    return out


def Y(P: np.ndarray, qdot: np.ndarray, y_px: np.ndarray) -> np.ndarray:
    """Y(q, q̇, y) (2x39): A q̇ = Y θ."""
    Yz = Y_z(P, qdot)
    return Yz[:2] - np.outer(y_px, Yz[2])


def project(
    camera: CameraTruth, flange: FlangeState, point_m: np.ndarray
) -> tuple[np.ndarray, float]:
    """The true projection (5)–(6): pixel y [px] and metric depth ᶜz [m] of ᵇx."""
    c = flange.R.T @ (point_m - flange.xi)
    R_c, t_c = camera.extrinsic
    p = R_c @ c + t_c
    z = float(p[2])
    return (camera.K @ p)[:2] / z, z


@functools.lru_cache(maxsize=8)
def mount_rotation_box(bounds: CameraBoundsConfig) -> IntervalArray:
    """Interval enclosure of R_fc = Rz(yaw) Ry(pitch) Rx(roll) over the mounting's angle box."""
    rot = [(interval_cos(lo, hi), interval_sin(lo, hi)) for lo, hi in bounds.mount_rpy_rad]

    def elementary(axis: int) -> IntervalArray:
        (clo, chi_), (slo, shi) = rot[axis]
        lo, hi = np.eye(3), np.eye(3)
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        lo[i, i], hi[i, i], lo[j, j], hi[j, j] = clo, chi_, clo, chi_
        # Rx: [[c, -s], [s, c]] on (1, 2); Ry: [[c, s], [-s, c]] on (0, 2); Rz like Rx.
        sign = -1.0 if axis != 1 else 1.0
        for (a, b), sgn in (((i, j), sign), ((j, i), -sign)):
            lo[a, b], hi[a, b] = (slo, shi) if sgn > 0 else (-shi, -slo)
        return IntervalArray(lo, hi)

    return (elementary(2) @ elementary(1) @ elementary(0)).intersect(-1.0, 1.0)


@functools.lru_cache(maxsize=8)
def _projection_box(bounds: CameraBoundsConfig) -> tuple[IntervalArray, IntervalArray]:
    """Interval enclosures of Ω = K R_c and χ = K t_c over the camera box (cached)."""
    R_c = mount_rotation_box(bounds).transpose()
    p_fc = IntervalArray.of(*np.array(bounds.mount_xyz_m).T)
    t_c = -(R_c @ p_fc)
    K = IntervalArray.of(
        np.array([[bounds.fx_px[0], 0, bounds.cx_px[0]], [0, bounds.fy_px[0], bounds.cy_px[0]], [0, 0, 1]]),
        np.array([[bounds.fx_px[1], 0, bounds.cx_px[1]], [0, bounds.fy_px[1], bounds.cy_px[1]], [0, 0, 1]]),
    )
    return K @ R_c, K @ t_c


def theta_box(bounds: CameraBoundsConfig, point_box_m: Intervals) -> IntervalArray:
    """The box [θ_lo, θ_hi] that contains θ for every camera and point in the bounds.

    Interval arithmetic through the same formulas as :func:`theta_from_physical`.
    """
    Omega, chi = _projection_box(bounds)
    x = IntervalArray.of(*np.array(point_box_m).T)
    lo, hi = [], []
    for k in range(3):
        Om_k = Omega[k]
        column = IntervalArray(Om_k.lo[:, None], Om_k.hi[:, None])
        outer = column * IntervalArray(x.lo[None, :], x.hi[None, :])
        lo.append(np.concatenate([outer.lo.ravel(), Om_k.lo, chi.lo[k : k + 1]]))
        hi.append(np.concatenate([outer.hi.ravel(), Om_k.hi, chi.hi[k : k + 1]]))
    return IntervalArray(np.concatenate(lo), np.concatenate(hi))


def sighting_point_box(
    bounds: CameraBoundsConfig,
    flange: FlangeState,
    y_px: np.ndarray,
    depth_m: float,
    *,
    pixel_tol_px: float,
    depth_tol_m: float,
    depth_tol_rel: float,
) -> Intervals:
    """Where a point seen at pixel y with depth ᶜz can be, for every camera in the box.

    ᵇx = R (R_fc ᶜz [(u − c_x)/f_x, (v − c_y)/f_y, 1] + p_fc) + ξ, evaluated in interval
    arithmetic over the intrinsic and mounting boxes, with the pixel and the depth widened
    by their tolerances. Sound: the true point of a measurement within tolerance lies in it.
    """
    u, v = float(y_px[0]), float(y_px[1])
    z_lo = max(1e-6, depth_m * (1.0 - depth_tol_rel) - depth_tol_m)
    z_hi = depth_m * (1.0 + depth_tol_rel) + depth_tol_m
    z = IntervalArray.of(z_lo, z_hi)

    def normalised(px: float, c: tuple[float, float], f: tuple[float, float]) -> IntervalArray:
        offset = IntervalArray.of(px - pixel_tol_px - c[1], px + pixel_tol_px - c[0])
        return offset * IntervalArray.of(1.0 / f[1], 1.0 / f[0])

    ray = [normalised(u, bounds.cx_px, bounds.fx_px), normalised(v, bounds.cy_px, bounds.fy_px)]
    p_cam = IntervalArray(
        np.array([(ray[0] * z).lo, (ray[1] * z).lo, z.lo]).ravel(),
        np.array([(ray[0] * z).hi, (ray[1] * z).hi, z.hi]).ravel(),
    )
    p_fc = IntervalArray.of(*np.array(bounds.mount_xyz_m).T)
    p_flange = mount_rotation_box(bounds) @ p_cam + p_fc
    point = IntervalArray.point(flange.R) @ p_flange + IntervalArray.point(flange.xi)
    return tuple((float(lo), float(hi)) for lo, hi in zip(point.lo, point.hi, strict=True))


def intersect_boxes(a: Intervals, b: Intervals) -> Intervals | None:
    """Intersection of two axis-aligned boxes, None if they are disjoint."""
    out = tuple((max(x[0], y[0]), min(x[1], y[1])) for x, y in zip(a, b, strict=True))
    return None if any(lo > hi for lo, hi in out) else out
