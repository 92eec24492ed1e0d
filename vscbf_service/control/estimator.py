"""The adaptive estimator of θ, (27b) and (34) with MATH.md §2 and §5's corrections.

Continuous law (MATH.md §5, signs corrected)::

    dθ̂/dt = (1/ᶜz) Γ⁻¹ Yᵀ(q, q̇, y) B Δy + Γ⁻¹ Σ_j Φ(q_j)ᵀ K e_j,
    e_j = ᶜz_j [y_j; 1] − Φ(q_j) θ̂            (all three rows)

The obstacle estimators (34) use the second term only.

Discrete time: the memory term is a gradient flow of ½ Σ e_jᵀ K e_j in the Γ metric.
Its explicit Euler step is stable only for ``dt λ_max(Γ⁻¹H) < 2`` (H = Σ Φ_jᵀ K Φ_j),
which ties the gains to the loop rate. The step here is implicit in that term::

    (Γ + dt H) θ̂⁺ = Γ θ̂ + dt (g + b),   g = (1/ᶜz) Yᵀ B Δy,   b = Σ_j Φ_jᵀ K s_j,

with s_j = ᶜz_j [y_j; 1]: a proximal step that decreases V for any dt > 0 and gains.
θ̂⁺ is then projected onto the box [θ_lo, θ_hi]; with a diagonal Γ, clipping is the
Γ-metric projection, which never moves θ̂ away from a θ inside the box.

Because Φ = I₃ ⊗ rᵀ, H = K ⊗ R with R = Σ_j r_j r_jᵀ (13x13): the information in the
memory is that of the stack of regressor rows r_j. The memory keeps the samples that
make R best conditioned (a D-optimal exchange): a new pose replaces a stored one only
if that increases det R.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from vscbf_service.control.camera_model import N_ROW, N_THETA
from vscbf_service.control.intervals import IntervalArray
from vscbf_service.errors import MeasurementError


class EstimatorStatus(NamedTuple):
    """What an estimator reports after an update.

    ``residual_px``: RMS over the memory of the pixel part of e_j / ᶜz_j [px];
    ``condition_number``: of the stack of regressor rows r_j (inf below rank 13);
    ``accepted``: whether this cycle's sample entered the memory.
    """

    samples: int
    residual_px: float
    condition_number: float
    accepted: bool


def check_measurement(y_px: np.ndarray, depth_m: float, size_px: tuple[int, int], what: str) -> np.ndarray:
    """Validate a pixel and a depth; raise :class:`MeasurementError` if unusable."""
    y = y_px if isinstance(y_px, np.ndarray) and y_px.dtype == np.float64 else np.asarray(y_px, dtype=float)
    if y.shape != (2,):
        raise MeasurementError(f"pixel must have shape (2,), got {y.shape}", what=what)
    u, v = float(y[0]), float(y[1])
    if not (math.isfinite(u) and math.isfinite(v)):
        raise MeasurementError(f"pixel is not finite: {y}", what=what)
    width, height = size_px
    if not (0.0 <= u <= width - 1 and 0.0 <= v <= height - 1):
        raise MeasurementError(f"pixel ({u:.1f}, {v:.1f}) is outside the {width}x{height} image", what=what)
    if np.ndim(depth_m) != 0:
        raise MeasurementError(f"depth must be a scalar, got shape {np.shape(depth_m)}", what=what)
    z = float(depth_m)
    if not math.isfinite(z) or z <= 0.0:
        raise MeasurementError(f"depth must be finite and > 0 m, got {depth_m}", what=what)
    return y


class SampleMemory:
    """k samples (r_j, s_j), kept to maximise det Σ r_j r_jᵀ."""

    def __init__(
        self,
        capacity: int,
        min_leverage: float,
        regularisation: float = 1e-6,
        min_det_gain: float = 0.1,
        min_change: float = 0.01,
    ):
        self.capacity = capacity
        self.min_leverage = min_leverage
        #: a full memory exchanges a sample only if det R grows by this fraction
        self.min_det_gain = min_det_gain
        #: poses whose r moved less than this (max norm) since the last offer are skipped
        self.min_change = min_change
        self._rinv: tuple[int, np.ndarray] | None = None
        self._eps = regularisation
        self.r = np.zeros((capacity, N_ROW))
        self.s = np.zeros((capacity, 3))
        self.count = 0
        self.R = np.zeros((N_ROW, N_ROW))
        self.S = np.zeros((3, N_ROW))  # Σ_j s_j r_jᵀ
        self.version = 0  # bumped whenever the stored samples change
        self._cond: tuple[int, float] = (-1, float("inf"))
        self._last_offered: np.ndarray | None = None

    def _information_inverse(self) -> np.ndarray:
        cache = self._rinv
        if cache is not None and cache[0] == self.version:
            return cache[1]
        inv = np.linalg.inv(self.R + self._eps * np.eye(N_ROW))
        self._rinv = (self.version, inv)
        return inv

    def offer(self, r: np.ndarray, s: np.ndarray) -> bool:
        """Offer a sample; keep it if it brings information. Returns whether kept.

        A pose whose regressor row moved less than ``min_change`` since the last offer
        is not evaluated (it cannot bring enough information; this keeps cycles cheap).
        """
        last = self._last_offered
        if last is not None and float(np.abs(r - last).max()) < self.min_change:
            return False
        self._last_offered = r.copy()
        Rinv = self._information_inverse()
        Rinv_r = Rinv @ r
        leverage = float(r @ Rinv_r)
        if self.count > 0:
            # A near-duplicate of a stored sample adds (almost) no new direction, yet its
            # leverage r ᵀR⁻¹r can be large (≈ 1 while the memory is rank deficient), and
            # duplicating a high-leverage sample can even raise det R. Refuse a sample
            # whose difference to the nearest stored one brings too little leverage.
            diff = self.r[: self.count] - r
            novelty = float(((diff @ Rinv) * diff).sum(axis=1).min())
            if novelty <= self.min_leverage:
                return False
        if self.count < self.capacity:
            if self.count > 0 and leverage < self.min_leverage:
                return False
            self._put(self.count, r, s)
            self.count += 1
            return True
        # Exchange: det(R − r_j r_jᵀ + r rᵀ) / det R = (1 + ℓ)(1 − ℓ_j) + (r_jᵀ R⁻¹ r)².
        stored = self.r
        lev_j = ((stored @ Rinv) * stored).sum(axis=1)
        cross = stored @ Rinv_r
        ratio = (1.0 + leverage) * (1.0 - lev_j) + cross**2
        j = int(np.argmax(ratio))
        if ratio[j] <= 1.0 + self.min_det_gain:
            return False
        self._remove(j)
        self._put(j, r, s)
        return True

    def _put(self, j: int, r: np.ndarray, s: np.ndarray) -> None:
        self.r[j], self.s[j] = r, s
        self.R += np.outer(r, r)
        self.S += np.outer(s, r)
        self.version += 1

    def _remove(self, j: int) -> None:
        self.R -= np.outer(self.r[j], self.r[j])
        self.S -= np.outer(self.s[j], self.r[j])

    def data_term(self, K: np.ndarray) -> np.ndarray:
        """B = Σ_j Φ_jᵀ K s_j (39,)."""
        return (K @ self.S).ravel()

    def condition_number(self) -> float:
        """Condition number of the stack [r_1ᵀ; …; r_kᵀ] (inf below rank 13)."""
        if self._cond[0] == self.version:
            return self._cond[1]
        value = float("inf")
        if self.count >= N_ROW:
            # singular values of the stack are the square roots of R's eigenvalues
            ev = np.linalg.eigvalsh(self.R)
            if ev[0] > 1e-24 * ev[-1] and ev[0] > 0.0:
                value = math.sqrt(ev[-1] / ev[0])
        self._cond = (self.version, value)
        return value


class AdaptiveEstimator:
    """θ̂ for one tracked point (the target feature or one obstacle)."""

    def __init__(
        self,
        theta0: np.ndarray,
        box: IntervalArray,
        K: np.ndarray,
        gamma_diag: np.ndarray,
        memory_size: int,
        min_leverage: float,
        image_size_px: tuple[int, int],
        name: str = "point",
    ):
        theta0 = np.asarray(theta0, dtype=float)
        if theta0.shape != (N_THETA,) or not box.contains(theta0):
            raise ValueError(f"{name}: θ̂(0) must be a 39-vector inside the θ box")
        if gamma_diag.shape != (N_THETA,) or np.any(gamma_diag <= 0):
            raise ValueError("Γ must be a positive diagonal (39,)")
        self.name = name
        self.theta = theta0.copy()
        self.box = box
        self.K = np.asarray(K, dtype=float)
        self.gamma = gamma_diag.astype(float)
        self.memory = SampleMemory(memory_size, min_leverage)
        self.image_size_px = image_size_px
        self._step_cache: tuple[int, float, np.ndarray] | None = None
        self._affine_cache: tuple[int, float, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
        self._residual_cache: tuple[int, np.ndarray, np.ndarray] | None = None
        self._last_accepted = False

    # -- the pieces of the update, exposed for tests and telemetry ---------------------

    def information(self) -> np.ndarray:
        """H = Σ_j Φ_jᵀ K Φ_j = K ⊗ R (39x39)."""
        return np.kron(self.K, self.memory.R)

    def memory_term(self, theta: np.ndarray | None = None) -> np.ndarray:
        """Σ_j Φ_jᵀ K e_j at θ (default θ̂), e_j = s_j − Φ_j θ (39,)."""
        theta = self.theta if theta is None else theta
        Theta = theta.reshape(3, N_ROW)
        # Σ_j Φ_jᵀ K s_j − H θ, with Φ_jᵀ v = v ⊗ r_j.
        E = self.memory.S - Theta @ self.memory.R  # 3x13: Σ_j e_j r_jᵀ
        return (self.K @ E).ravel()

    def _step_matrix(self, dt: float) -> np.ndarray:
        """(Γ + dt H)⁻¹, cached per memory version and dt.

        With a diagonal K (the usual case) H = K ⊗ R is block diagonal, so the inverse
        is three 13x13 inverses, returned as a (3, 13, 13) stack; otherwise the full
        39x39 inverse.
        """
        cache = self._step_cache
        if cache is not None and cache[0] == self.memory.version and cache[1] == dt:
            return cache[2]
        K = self.K
        R = self.memory.R
        if np.count_nonzero(K - np.diag(np.diag(K))) == 0:
            g = self.gamma.reshape(3, N_ROW)
            G = np.linalg.inv(
                g[:, :, None] * np.eye(N_ROW)[None] + dt * np.diag(K)[:, None, None] * R[None]
            )
        else:
            G = np.linalg.inv(np.diag(self.gamma) + dt * self.information())
        self._step_cache = (self.memory.version, dt, G)
        return G

    def _apply_step(self, G: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        if G.ndim == 3:
            return (G @ rhs.reshape(3, N_ROW, 1)).ravel()
        return G @ rhs

    def _affine_step(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(G, GΓ, dt G b): the memory part of the step is θ⁺ = GΓ θ + dt G b (cached)."""
        cache = self._affine_cache
        if cache is not None and cache[0] == self.memory.version and cache[1] == dt:
            return cache[2]
        G = self._step_matrix(dt)
        b = self.memory.data_term(self.K)
        GG = G * (self.gamma.reshape(3, 1, N_ROW) if G.ndim == 3 else self.gamma[None, :])
        out = (G, GG, self._apply_step(G, dt * b))
        self._affine_cache = (self.memory.version, dt, out)
        return out

    # -- one cycle ----------------------------------------------------------------------

    def update(
        self,
        r: np.ndarray,
        y_px: np.ndarray,
        depth_m: float,
        dt_s: float,
        servo_term: np.ndarray | None = None,
    ) -> EstimatorStatus:
        """One discrete update.

        ``r`` is r(q) at the measurement's pose, ``y_px`` and ``depth_m`` the point's
        pixel and metric depth, ``dt_s`` the time since the last update [s].
        ``servo_term`` is g = (1/ᶜz) Yᵀ(q, q̇, y) B Δy for the target estimator (27b),
        None for obstacles (34). Raises :class:`MeasurementError` on a bad
        measurement, leaving the state unchanged.
        """
        y = check_measurement(y_px, depth_m, self.image_size_px, self.name)
        if np.ndim(dt_s) != 0 or not (np.isfinite(dt_s) and dt_s > 0):
            raise MeasurementError(f"time step must be finite and > 0 s, got {dt_s}", what=self.name)
        r = np.asarray(r, dtype=float)
        if r.shape != (N_ROW,) or not np.all(np.isfinite(r)):
            raise MeasurementError(f"regressor row must be a finite ({N_ROW},) vector", what=self.name)
        if servo_term is not None:
            servo_term = np.asarray(servo_term, dtype=float)
            if servo_term.shape != (N_THETA,) or not np.all(np.isfinite(servo_term)):
                raise MeasurementError("servo term must be a finite 39-vector", what=self.name)
        return self.update_checked(r, y, float(depth_m), float(dt_s), servo_term)

    def update_checked(
        self,
        r: np.ndarray,
        y: np.ndarray,
        depth_m: float,
        dt_s: float,
        servo_term: np.ndarray | None = None,
    ) -> EstimatorStatus:
        """:meth:`update` for inputs the caller has already validated (the control core)."""
        s = np.array([depth_m * y[0], depth_m * y[1], depth_m])
        accepted = self.memory.offer(r, s)
        G, GG, c = self._affine_step(dt_s)
        theta = self._apply_step(GG, self.theta) + c
        if servo_term is not None:
            theta += self._apply_step(G, dt_s * servo_term)
        self.theta = np.minimum(np.maximum(theta, self.box.lo), self.box.hi)
        self._last_accepted = accepted
        return self.status()

    def status(self) -> EstimatorStatus:
        """The estimator's report at the current θ̂."""
        m = self.memory
        if m.count:
            k = m.count
            cache = self._residual_cache
            if cache is None or cache[0] != m.version:
                inv_z = 1.0 / m.s[:k, 2:3]
                cache = self._residual_cache = (m.version, m.s[:k, :2] * inv_z, m.r[:k] * inv_z)
            e = cache[1] - cache[2] @ self.theta.reshape(3, N_ROW)[:2].T
            flat = e.ravel()
            residual = math.sqrt(float(flat @ flat) / k)
        else:
            residual = 0.0
        return EstimatorStatus(m.count, residual, m.condition_number(), self._last_accepted)


def gamma_diagonal(gamma: float, box: IntervalArray, scaling: str) -> np.ndarray:
    """Γ's diagonal: gamma / width_k² per parameter ("box") or gamma ("none")."""
    if scaling == "none":
        return np.full(N_THETA, float(gamma))
    width = box.hi - box.lo
    scale = np.where(width > 0, width, 1.0)
    return gamma / scale**2
