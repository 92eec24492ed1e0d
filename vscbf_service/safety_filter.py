"""The safety filter (44): a QP on OSQP with one VS-CBF row per visible obstacle.

    min ‖u − û‖²  s.t.  |u_j| <= q̇_max,j  and, per obstacle i, the CBF row of the mode

Modes:

- ``exact`` (default): MATH.md §6's robust counterpart, sound for every θ_O in the
  box: ``L_i u − β_iᵀ τ ≥ −γ h_i`` with ``τ ≥ |P u|`` (12 shared auxiliary variables;
  see :mod:`vscbf_service.cbf` for why this is exactly MATH.md's 39-variable form).
- ``paper``: the paper's constant bound B of (37), evaluated at the speed limits:
  ``ĝ_i u ≥ −γ h_i + B_i`` with
  ``B_i = (‖2λ d‖ ‖Y_O(q, q̇_max, y_O)‖ / ᶜz + ‖Y_z,3(q, q̇_max)‖) ‖θ_hi − θ_lo‖``.
- ``off``: û only (the rows are still evaluated, for telemetry).

One OSQP problem, set up once with the sparsity of ``max_obstacles`` rows, is
updated and warm started every cycle. A row whose bound is not met by u = 0
(h_i < 0, or B_i > γ h_i in ``paper`` mode) gets a slack with a heavy weight, and
the result says so. Every solution is checked against the exact rows before it is
returned; a solution that misses them is scaled towards u = 0, which meets every
row with h_i >= 0 (the exact rows are concave in u), and a solver failure gives
u = 0 with the reason. Never a stale or unchecked command.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from vscbf_service import cbf
from vscbf_service.camera_model import N_ROW, Y, Y_z
from vscbf_service.config import FilterConfig
from vscbf_service.errors import SolverError
from vscbf_service.intervals import IntervalArray

_N_TAU = N_ROW - 1  # rows of P that can be nonzero
_INF = np.inf
_CHECK_TOL = 1e-9  # [m/s] an exact row counts as met down to this margin
_TAU_P = 1e-9  # curvature on τ
_TAU_Q = 1e-6  # linear cost on τ
_OSQP_EXTRA: dict[str, object] = {}


@dataclass(frozen=True)
class ObstacleRow:
    """The inputs of one obstacle's CBF row: measurement and estimate."""

    name: str
    measurement: cbf.ObstacleMeasurement
    theta_hat: np.ndarray


@dataclass(frozen=True)
class ConstraintReport:
    """One obstacle's row after the solve.

    ``h``: the barrier [m]; ``margin``: left side minus right side of the mode's row
    at the returned u (for ``exact``, the worst case over the box) [m/s];
    ``true_margin``-like checks are the caller's; ``active``: the row binds;
    ``slack``: slack used [m/s] (0 unless the row was unmeetable at u = 0).
    """

    name: str
    h: float
    margin: float
    active: bool
    slack: float
    bound: float


@dataclass(frozen=True)
class FilterResult:
    """The filter's output for one cycle."""

    u: np.ndarray
    u_nom: np.ndarray
    mode: str
    status: str
    ok: bool
    constraints: tuple[ConstraintReport, ...]
    solve_time_s: float
    iterations: int
    scaled_by: float
    reason: str = ""

    @property
    def slack_total(self) -> float:
        """Sum of the slacks [m/s]."""
        return float(sum(c.slack for c in self.constraints))


class SafetyFilter:
    """The QP of (44), kept and warm started across cycles."""

    def __init__(
        self,
        cfg: FilterConfig,
        box: IntervalArray,
        speed_limits_rad_s: np.ndarray,
        y_xi_px: np.ndarray,
        n_joints: int = 6,
    ):
        self.cfg = cfg
        self.mode = cfg.mode
        self.limits = np.asarray(speed_limits_rad_s, dtype=float)
        self.y_xi = np.asarray(y_xi_px, dtype=float)
        self.lo, self.hi = box.lo.copy(), box.hi.copy()
        self.mid = 0.5 * (box.lo + box.hi)
        self.half = 0.5 * (box.hi - box.lo)
        self._mid3 = self.mid.reshape(3, N_ROW)
        self._half3 = self.half.reshape(3, N_ROW)
        self.box_width_norm = float(np.linalg.norm(box.hi - box.lo))
        self.n = n_joints
        self.m_max = cfg.max_obstacles
        n, m = self.n, self.m_max
        self._iu = slice(0, n)
        self._itau = slice(n, n + _N_TAU)
        self._islack = slice(n + _N_TAU, n + _N_TAU + m)
        self.nx = n + _N_TAU + m
        # Rows: box (n), τ − P u >= 0 (12), τ + P u >= 0 (12), CBF (m), slack bounds (m).
        self._r_box = slice(0, n)
        self._r_tau_minus = slice(n, n + _N_TAU)
        self._r_tau_plus = slice(n + _N_TAU, n + 2 * _N_TAU)
        self._r_cbf = slice(n + 2 * _N_TAU, n + 2 * _N_TAU + m)
        self._r_slack = slice(n + 2 * _N_TAU + m, n + 2 * _N_TAU + 2 * m)
        self.nc = n + 2 * _N_TAU + 2 * m

        pattern = np.zeros((self.nc, self.nx))
        pattern[self._r_box, self._iu] = np.eye(n)
        pattern[self._r_tau_minus, self._iu] = 1.0
        pattern[self._r_tau_plus, self._iu] = 1.0
        pattern[self._r_tau_minus, self._itau] = np.eye(_N_TAU)
        pattern[self._r_tau_plus, self._itau] = np.eye(_N_TAU)
        pattern[self._r_cbf, self._iu] = 1.0
        pattern[self._r_cbf, self._itau] = 1.0
        pattern[self._r_cbf, self._islack] = np.eye(m)
        pattern[self._r_slack, self._islack] = np.eye(m)
        A = sp.csc_matrix(pattern)
        A.sort_indices()
        # Gather map: A.data[k] = dense[rows[k], cols[k]].
        cols = np.repeat(np.arange(self.nx), np.diff(A.indptr))
        self._gather = (A.indices.copy(), cols)
        self._A_dense = np.zeros((self.nc, self.nx))
        self._A_dense[self._r_box, self._iu] = np.eye(n)
        self._A_dense[self._r_tau_minus, self._itau] = np.eye(_N_TAU)
        self._A_dense[self._r_tau_plus, self._itau] = np.eye(_N_TAU)
        self._A_dense[self._r_cbf, self._islack] = np.eye(m)
        self._A_dense[self._r_slack, self._islack] = np.eye(m)

        # A slack costs slack_weight * s², but only while it is allowed: a large curvature
        # on a slack pinned to 0 would wreck OSQP's conditioning for nothing. τ gets a
        # tiny linear cost that pushes it onto |P u| without biasing u, and is pinned to
        # 0 while no exact row uses it.
        p_diag = np.concatenate([np.full(n, 2.0), np.full(_N_TAU, _TAU_P), np.full(m, 2.0)])
        self._p_diag = p_diag.copy()
        self._q = np.zeros(self.nx)
        self._q[self._itau] = _TAU_Q
        self._l = np.full(self.nc, -_INF)
        self._u = np.full(self.nc, _INF)
        self._l[self._r_box], self._u[self._r_box] = -self.limits, self.limits
        self._l[self._r_tau_minus] = 0.0
        self._l[self._r_tau_plus] = 0.0
        self._l[self._r_slack], self._u[self._r_slack] = 0.0, 0.0
        A.data = self._A_dense[self._gather]
        self._solver = osqp.OSQP()
        try:
            self._solver.setup(
                sp.diags(p_diag, format="csc"), self._q, A, self._l, self._u,
                eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
                polishing=False, warm_starting=True, verbose=False, **_OSQP_EXTRA,
            )
        except Exception as error:  # osqp raises ValueError and its own types
            raise SolverError(f"OSQP setup failed: {error}") from error
        self._osqp_inf = float(osqp.constant("OSQP_INFTY"))
        self._accepted_status = {
            int(osqp.SolverStatus.OSQP_SOLVED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        }

    # ---------------------------------------------------------------------------------

    def paper_bound(self, row: ObstacleRow, P: np.ndarray) -> float:
        """B of (37) evaluated at the speed limits [m/s]."""
        meas = row.measurement
        d = np.asarray(meas.center_px) - self.y_xi
        grad_y = 2.0 * self.cfg.lambda_m_per_px2 * d
        Y_O = Y(P, self.limits, np.asarray(meas.center_px, dtype=float))
        Yz3 = Y_z(P, self.limits)[2]
        return float(
            (np.linalg.norm(grad_y) * np.linalg.norm(Y_O, 2) / meas.point_depth_m + np.linalg.norm(Yz3))
            * self.box_width_norm
        )

    def _osqp_solve(self, A_data: np.ndarray) -> tuple[int, str, int, np.ndarray | None]:
        """Update and solve; returns (status value, status text, iterations, x).

        osqp's Python wrapper rebuilds a results namespace from every info field on
        each solve (tens of µs); the extension object underneath it is used directly
        when it is there, the public API otherwise.
        """
        ext = getattr(self._solver, "_solver", None)
        if ext is not None and hasattr(ext, "update_data_vec") and hasattr(ext, "update_data_mat"):
            ext.update_data_vec(q=self._q, l=np.maximum(self._l, -self._osqp_inf),
                                u=np.minimum(self._u, self._osqp_inf))
            ext.update_data_mat(P_x=self._p_diag, P_i=None, A_x=A_data, A_i=None)
            ext.solve()
            info = ext.info
            return int(info.status_val), str(info.status), int(info.iter), np.array(ext.solution.x)
        self._solver.update(q=self._q, l=self._l, u=self._u, Ax=A_data, Px=self._p_diag)
        res = self._solver.solve(raise_error=False)
        x = None if res.x is None else np.asarray(res.x)
        return int(res.info.status_val), str(res.info.status), int(res.info.iter), x

    def constraint_data(
        self, P: np.ndarray, rows: Sequence[ObstacleRow]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per obstacle: h, the exact row's linear part, β, and the mode's row (lin, rhs).

        The mode's row reads ``mode_lin @ u − β @ τ >= mode_rhs`` (β only in ``exact``).
        Vectorised over the obstacles (see :mod:`vscbf_service.cbf` for the terms).
        """
        cfg = self.cfg
        lam, gamma = cfg.lambda_m_per_px2, cfg.gamma_per_s
        k = len(rows)
        if k == 0:
            empty = np.zeros((0, self.n))
            return np.zeros(0), empty, np.zeros((0, _N_TAU)), empty, np.zeros(0)
        y = np.array([r.measurement.center_px for r in rows], dtype=float)
        radius = np.array([r.measurement.radius_px for r in rows], dtype=float)
        z_min = np.array([r.measurement.min_depth_m for r in rows], dtype=float)
        z_pt = np.array([r.measurement.point_depth_m for r in rows], dtype=float)
        if (
            y.shape != (k, 2) or not np.isfinite(y).all() or not np.isfinite(radius).all()
            or not (radius >= 0).all() or not (z_min > 0).all() or not (z_pt > 0).all()
            or not np.isfinite(z_min).all() or not np.isfinite(z_pt).all()
        ):
            for r in rows:  # name the offending obstacle
                r.measurement.checked(r.name)
        d = y - self.y_xi
        h = lam * (np.einsum("ij,ij->i", d, d) - radius**2) + (z_min - cfg.d_s_m)
        kk = 2.0 * lam / z_pt
        c = np.empty((k, 3))
        c[:, 0] = kk * d[:, 0]
        c[:, 1] = kk * d[:, 1]
        c[:, 2] = 1.0 - kk * np.einsum("ij,ij->i", d, y)
        exact_lin = (c @ self._mid3) @ P
        beta = (np.abs(c) @ self._half3)[:, :_N_TAU]
        if self.mode == "paper":
            theta = np.array([r.theta_hat for r in rows]).reshape(k, 3, N_ROW)
            mode_lin = np.einsum("kb,kbl->kl", c, theta) @ P
            mode_rhs = -gamma * h + np.array([self.paper_bound(r, P) for r in rows])
        else:
            mode_lin = exact_lin
            mode_rhs = -gamma * h
        return h, exact_lin, beta, mode_lin, mode_rhs

    def solve(self, u_nom: np.ndarray, P: np.ndarray, rows: Sequence[ObstacleRow]) -> FilterResult:
        """Filter û [rad/s] at the motion regressor P(q) with the visible obstacles."""
        t0 = time.perf_counter()
        u_nom = np.asarray(u_nom, dtype=float)
        cfg = self.cfg
        if not np.all(np.isfinite(u_nom)) or not np.all(np.isfinite(P)):
            return self._fail(u_nom, (), t0, "non-finite nominal command or kinematics")
        if len(rows) > self.m_max:
            return self._fail(
                u_nom, (), t0,
                f"{len(rows)} obstacles visible but the filter has rows for {self.m_max} "
                "(filter.max_obstacles)",
            )
        gamma = cfg.gamma_per_s
        h, exact_lin, beta, mode_lin, mode_rhs = self.constraint_data(P, rows)
        P12 = P[:_N_TAU]
        if self.mode == "off":
            u = np.clip(u_nom, -self.limits, self.limits)
            return self._report(u, u_nom, rows, h, exact_lin, beta, mode_lin, mode_rhs, P12,
                                np.zeros(len(rows)), t0, "off", 0, 1.0)

        # Fill the per-cycle entries of A, l, u, q.
        A = self._A_dense
        A[self._r_tau_minus, self._iu] = -P12
        A[self._r_tau_plus, self._iu] = P12
        A[self._r_cbf, self._iu] = 0.0
        A[self._r_cbf, self._itau] = 0.0
        lower, upper = self._l, self._u
        cbf_rows = np.arange(self._r_cbf.start, self._r_cbf.stop)
        slack_rows = np.arange(self._r_slack.start, self._r_slack.stop)
        lower[cbf_rows] = -_INF
        upper[slack_rows] = 0.0
        self._q[self._islack] = 0.0
        self._p_diag[self._islack] = 2.0
        # τ rows: τ >= ±P u while an exact row is present, else τ pinned to 0 (and the
        # u coefficients zeroed, so the rows say 0 <= τ <= 0).
        uses_tau = self.mode == "exact" and len(rows) > 0
        tau_upper = _INF if uses_tau else 0.0
        upper[self._r_tau_minus] = tau_upper
        upper[self._r_tau_plus] = tau_upper
        if not uses_tau:
            A[self._r_tau_minus, self._iu] = 0.0
            A[self._r_tau_plus, self._iu] = 0.0
        row_scale = np.ones(len(rows))
        for i in range(len(rows)):
            A[cbf_rows[i], self._iu] = mode_lin[i] / row_scale[i]
            if self.mode == "exact":
                A[cbf_rows[i], self._itau] = -beta[i] / row_scale[i]
            lower[cbf_rows[i]] = mode_rhs[i] / row_scale[i]
            if mode_rhs[i] > 0.0:
                # u = 0 does not meet the row: allow a slack, at most down to "no worse
                # than now" (the row at 0), so that u = 0 stays feasible.
                upper[slack_rows[i]] = mode_rhs[i] / row_scale[i]
                self._p_diag[self._islack.start + i] = 2.0 * cfg.slack_weight
        self._q[self._iu] = -2.0 * u_nom
        status_val, status, iterations, x = self._osqp_solve(A[self._gather])
        if status_val not in self._accepted_status or x is None:
            return self._fail(u_nom, rows, t0, f"OSQP: {status}", h=h, iterations=iterations)
        if not np.isfinite(x).all():
            return self._fail(u_nom, rows, t0, f"OSQP returned non-finite values ({status})", h=h)
        u = np.clip(x[self._iu], -self.limits, self.limits)
        slack = np.maximum(x[self._islack][: len(rows)], 0.0) * row_scale

        # Check against the exact rows; scale towards 0 where a row with h >= 0 is missed.
        scaled_by = 1.0
        g = self._exact_margins(u, h, exact_lin, beta, P12)
        missed = g < -_CHECK_TOL
        if np.any(missed & (h >= 0.0)) and self.mode == "exact":
            # g concave with g(0) = γh >= 0: g(s u) >= s g(u) + (1 − s) γh >= 0 for this s.
            gh = gamma * h
            s_each = np.where(missed & (h >= 0), gh / np.maximum(gh - g, 1e-300), 1.0)
            scaled_by = float(np.clip(np.min(s_each), 0.0, 1.0))
            u = u * scaled_by
        return self._report(u, u_nom, rows, h, exact_lin, beta, mode_lin, mode_rhs, P12,
                            slack, t0, status, iterations, scaled_by)

    # ---------------------------------------------------------------------------------

    def _exact_margins(
        self, u: np.ndarray, h: np.ndarray, exact_lin: np.ndarray, beta: np.ndarray, P12: np.ndarray
    ) -> np.ndarray:
        """Min over the box of ḣ, plus γ h, per row [m/s]."""
        return exact_lin @ u - beta @ np.abs(P12 @ u) + self.cfg.gamma_per_s * h

    def _report(
        self,
        u: np.ndarray,
        u_nom: np.ndarray,
        rows: Sequence[ObstacleRow],
        h: np.ndarray,
        exact_lin: np.ndarray,
        beta: np.ndarray,
        mode_lin: np.ndarray,
        mode_rhs: np.ndarray,
        P12: np.ndarray,
        slack: np.ndarray,
        t0: float,
        status: str,
        iterations: int,
        scaled_by: float,
    ) -> FilterResult:
        if self.mode == "paper":
            margins = mode_lin @ u - mode_rhs
        else:
            margins = self._exact_margins(u, h, exact_lin, beta, P12)
        scale = 1e-6 * (1.0 + np.abs(mode_rhs))
        reports = tuple(
            ConstraintReport(
                row.name, float(h[i]), float(margins[i]),
                bool(margins[i] <= scale[i] and self.mode != "off"),
                float(slack[i]), float(mode_rhs[i]),
            )
            for i, row in enumerate(rows)
        )
        ok = True
        reason = ""
        if self.mode == "exact" and np.any((margins < -1e-7) & (h >= 0)):
            # Cannot happen after the scaling above; fail closed if it ever does.
            return self._fail(u_nom, rows, t0, "exact row missed after scaling", h=h)
        if np.any(h < 0):
            reason = "h < 0 on " + ", ".join(r.name for r, hi in zip(rows, h, strict=True) if hi < 0)
        if np.any(slack > 1e-9):
            reason = (reason + "; " if reason else "") + "slack used"
        return FilterResult(u, u_nom, self.mode, status, ok, reports, time.perf_counter() - t0,
                            iterations, scaled_by, reason)

    def _fail(
        self,
        u_nom: np.ndarray,
        rows: Sequence[ObstacleRow],
        t0: float,
        reason: str,
        *,
        h: np.ndarray | None = None,
        iterations: int = 0,
    ) -> FilterResult:
        reports = tuple(
            ConstraintReport(r.name, float(h[i]) if h is not None else float("nan"), float("nan"),
                             False, 0.0, float("nan"))
            for i, r in enumerate(rows)
        )
        return FilterResult(np.zeros(self.n), u_nom, self.mode, "failed", False, reports,
                            time.perf_counter() - t0, iterations, 0.0, reason)
