"""The visual-servoing CBF (41), (46) and its constraint terms (MATH.md §6).

For obstacle i with pixel centre y_O, pixel radius r_O, minimum depth ᶜz_O and the
end effector's pixel y_ξ::

    h = λ (‖y_O − y_ξ‖² − r_O²) + (ᶜz_O − d_s)
    ḣ = ĝ u − w(u)ᵀ Δθ_O,   ĝ = 2λ (y_O − y_ξ)ᵀ Â_O / ᶜz + â_Oᵀ

Write d = y_O − y_ξ and the 3-vector ``c = [2λ d_u / ᶜz, 2λ d_v / ᶜz, 1 − 2λ d·y_O / ᶜz]``.
Then ĝ u = Σ_b c_b θ̂_bᵀ P u and w(u) = W u with W = [c_1 P; c_2 P; c_3 P] (39x6), so
the true rate is ``ḣ = Σ_b c_b θ_bᵀ P u = w(u)ᵀ θ``: linear in the true θ_O.

**The exact worst case.** MATH.md's robust term
``Σ_k max((θ̂ − θ_lo)_k w_k, (θ̂ − θ_hi)_k w_k)`` equals, with the box midpoint θ_m and
half-width δ, ``Σ_k (θ̂ − θ_m)_k w_k + δ_k |w_k|``, so the robust constraint is
``min_{θ ∈ box} w(u)ᵀ θ = (Σ_b c_b θ_m,bᵀ P) u − Σ_ℓ β_ℓ |P_ℓ u| ≥ −α(h)`` with
``β_ℓ = Σ_b δ_{b,ℓ} |c_b|`` ≥ 0. Only 12 distinct absolute values |P_ℓ u| appear
(row 13 of P is zero), and P is the same for every obstacle, so 12 auxiliary
variables τ_ℓ ≥ |P_ℓ u|, shared by all obstacles, make it linear, exactly (no
conservatism is added: τ = |P u| is feasible for every row at once). Note that θ̂_O
cancels: the exact constraint depends on the box, not on the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vscbf_service.control.camera_model import N_ROW
from vscbf_service.errors import MeasurementError


@dataclass(frozen=True)
class ObstacleMeasurement:
    """What perception reports for one obstacle.

    ``center_px``: y_O, centre of its pixel region [px]; ``radius_px``: r_O, an
    over-approximated pixel radius [px]; ``min_depth_m``: ᶜz_O, minimum depth over the
    region [m] (enters h); ``center_depth_m``: depth of the tracked centre point [m]
    (enters ẏ_O = A_O u / ᶜz and the obstacle's estimator; default the minimum depth).
    """

    center_px: np.ndarray
    radius_px: float
    min_depth_m: float
    center_depth_m: float | None = None

    @property
    def point_depth_m(self) -> float:
        """Depth of the tracked point [m]."""
        return self.min_depth_m if self.center_depth_m is None else self.center_depth_m

    def checked(self, what: str) -> ObstacleMeasurement:
        """Validate finiteness and signs; raise :class:`MeasurementError` otherwise."""
        c = np.asarray(self.center_px, dtype=float)
        if c.shape != (2,) or not (math.isfinite(c[0]) and math.isfinite(c[1])):
            raise MeasurementError(f"obstacle centre must be a finite (2,) pixel, got {c}", what=what)
        for name, value in (("radius_px", self.radius_px), ("min_depth_m", self.min_depth_m),
                            ("center_depth_m", self.point_depth_m)):
            if np.ndim(value) != 0 or not math.isfinite(value):
                raise MeasurementError(f"{name} must be a finite scalar, got {value}", what=what)
        if self.radius_px < 0:
            raise MeasurementError(f"obstacle radius must be >= 0 px, got {self.radius_px}", what=what)
        for name, z in (("min_depth_m", self.min_depth_m), ("center_depth_m", self.point_depth_m)):
            if z <= 0:
                raise MeasurementError(f"{name} must be > 0 m, got {z}", what=what)
        return self


def barrier(meas: ObstacleMeasurement, y_xi_px: np.ndarray, lam: float, d_s_m: float) -> float:
    """H = λ (‖y_O − y_ξ‖² − r_O²) + (ᶜz_O − d_s) [m]."""
    d = np.asarray(meas.center_px) - y_xi_px
    return float(lam * (d @ d - meas.radius_px**2) + (meas.min_depth_m - d_s_m))


def rate_coefficients(meas: ObstacleMeasurement, y_xi_px: np.ndarray, lam: float) -> np.ndarray:
    """C (3,): ḣ = Σ_b c_b θ_bᵀ P u (see the module docstring)."""
    y = np.asarray(meas.center_px, dtype=float)
    d = y - y_xi_px
    k = 2.0 * lam / meas.point_depth_m
    return np.array([k * d[0], k * d[1], 1.0 - k * (d @ y)])


def rate_row(c: np.ndarray, theta: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(Σ_b c_b θ_bᵀ) P (6,): ḣ = row · u for the given θ (θ̂ gives ĝ)."""
    return (c @ theta.reshape(3, N_ROW)) @ P


def W_matrix(c: np.ndarray, P: np.ndarray) -> np.ndarray:
    """W (39x6) with w(u) = W u."""
    return np.kron(c[:, None], P)


def robust_weights(c: np.ndarray, half_width: np.ndarray) -> np.ndarray:
    """β (12,): the worst case of −w(u)ᵀΔθ beyond the midpoint is Σ_ℓ β_ℓ |P_ℓ u|."""
    return (np.abs(c) @ half_width.reshape(3, N_ROW))[: N_ROW - 1]


def worst_case_rate(c: np.ndarray, P: np.ndarray, lo: np.ndarray, hi: np.ndarray, u: np.ndarray) -> float:
    """Min over θ in [lo, hi] of ḣ = w(u)ᵀ θ, evaluated directly (for checks)."""
    w = W_matrix(c, P) @ u
    return float(np.sum(np.minimum(lo * w, hi * w)))
