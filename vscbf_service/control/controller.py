"""The nominal kinematic controller (27a) and the estimator's servo term (27b)."""

from __future__ import annotations

import numpy as np

from vscbf_service.control.camera_model import N_ROW


def limit_speed(u: np.ndarray, limits_rad_s: np.ndarray) -> tuple[np.ndarray, float]:
    """Scale ``u`` [rad/s] uniformly into |u_j| <= limit_j; returns (u, scale <= 1).

    Uniform scaling keeps the direction, so the image still moves along −Âᵀ B Δy.
    """
    ratio = float(np.max(np.abs(u) / limits_rad_s))
    if not np.isfinite(ratio):
        return np.zeros_like(u), 0.0
    if ratio <= 1.0:
        return u, 1.0
    # u / ratio can overshoot the binding limit by an ulp; clipping removes only that
    return np.minimum(np.maximum(u / ratio, -limits_rad_s), limits_rad_s), 1.0 / ratio


def nominal_control(
    A_hat: np.ndarray, B: np.ndarray, dy_px: np.ndarray, limits_rad_s: np.ndarray
) -> np.ndarray:
    """û = −Âᵀ B Δy [rad/s], within the speed limits (27a)."""
    u, _ = limit_speed(-A_hat.T @ (B @ dy_px), limits_rad_s)
    return u


def servo_term(
    P: np.ndarray, qdot: np.ndarray, y_px: np.ndarray, B: np.ndarray, dy_px: np.ndarray, depth_m: float
) -> np.ndarray:
    """G = (1/ᶜz) Yᵀ(q, q̇, y) B Δy (39,), the first term of (27b) before Γ⁻¹.

    With w = B Δy and ρ = P q̇: Yᵀ w = [w_1 ρ, w_2 ρ, −(u w_1 + v w_2) ρ].
    """
    w = B @ dy_px
    rho = P @ qdot
    coeff = np.array([w[0], w[1], -(y_px[0] * w[0] + y_px[1] * w[1])]) / depth_m
    return (coeff[:, None] * rho[None, :N_ROW]).ravel()
