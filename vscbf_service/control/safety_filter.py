"""The safety filter (44): a QP on OSQP with one VS-CBF row per visible obstacle.

    min ‖u − û‖²  s.t.  |u_j| <= q̇_max,j  and, per obstacle i, the CBF row of the mode

Modes:

- ``exact`` (default): MATH.md §6's robust counterpart, sound for every θ_O in the
  box: ``L_i u − β_iᵀ τ ≥ −γ h_i`` with ``τ ≥ |P u|`` (12 shared auxiliary variables;
  see :mod:`vscbf_service.control.cbf` for why this is exactly MATH.md's 39-variable form).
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
from typing import NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp

from vscbf_service.config import FilterConfig
from vscbf_service.control import cbf
from vscbf_service.control.camera_model import N_ROW, Y, Y_z
from vscbf_service.control.fov import FOV_NAMES, FovTarget, fov_barriers, fov_rate_coefficients
from vscbf_service.control.intervals import IntervalArray
from vscbf_service.errors import SolverError

_N_TAU = N_ROW - 1  # rows of P that can be nonzero
_INF = np.inf
_CHECK_TOL = 1e-9  # [m/s] an exact row counts as met down to this margin
_OSQP_EXTRA: dict[str, object] = {}


class ObstacleRow(NamedTuple):
    """The inputs of one obstacle's CBF row: measurement, estimate, and its θ box.

    ``box`` is the obstacle's own box [θ_lo, θ_hi] (e.g. refined at its first sighting);
    None uses the filter's box.
    """

    name: str
    measurement: cbf.ObstacleMeasurement
    theta_hat: np.ndarray
    box: IntervalArray | None = None


class ConstraintReport(NamedTuple):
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


class FilterResult(NamedTuple):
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
    #: the field-of-view rows (``exact`` mode with ``filter.fov_margin_px`` > 0 and a target):
    #: h [px], margin [px/s]
    fov: tuple[ConstraintReport, ...] = ()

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
        image_size_px: tuple[int, int] = (640, 480),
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
        self.image_size_px = image_size_px
        self.max_obstacles = cfg.max_obstacles
        #: field-of-view rows (MATH.md §8) in ``exact`` mode
        self.n_fov = len(FOV_NAMES) if (cfg.mode == "exact" and cfg.fov_margin_px > 0) else 0
        self.m_max = cfg.max_obstacles + self.n_fov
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
        self._cbf_rows = np.arange(self._r_cbf.start, self._r_cbf.stop)
        self._slack_rows = np.arange(self._r_slack.start, self._r_slack.stop)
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

        # The objective. τ costs (ε/2)‖τ‖², which makes τ = |P u| at the optimum (with a
        # cost of zero the τ directions are degenerate and ADMM crawls along them), and the
        # u block carries −ε PᵀP to cancel it exactly: at the optimum the objective is
        # ‖u − û‖² − ‖û‖², nothing else. ε <= 1 / tr(PᵀP) keeps the u block >= I.
        # A slack costs slack_weight * s², but only while it is allowed: a large curvature
        # on a slack pinned to 0 would wreck OSQP's conditioning for nothing.
        p_pattern = np.zeros((self.nx, self.nx))
        p_pattern[self._iu, self._iu] = 1.0
        p_pattern[np.arange(self.nx), np.arange(self.nx)] = 1.0
        P_csc = sp.csc_matrix(np.triu(p_pattern))
        P_csc.sort_indices()
        self._p_gather = (P_csc.indices.copy(), np.repeat(np.arange(self.nx), np.diff(P_csc.indptr)))
        self._P_dense = np.zeros((self.nx, self.nx))
        self._P_dense[self._iu, self._iu] = 2.0 * np.eye(n)
        self._P_dense[self._itau, self._itau] = np.eye(_N_TAU)
        self._P_dense[self._islack, self._islack] = 2.0 * np.eye(m)
        self._p_diag_idx = np.arange(self.nx)
        P_csc.data = self._P_dense[self._p_gather]
        self._two_eye = 2.0 * np.eye(n)
        self._tau_diag = np.arange(self._itau.start, self._itau.stop)
        self._q = np.zeros(self.nx)
        self._slack_sigma = 1.0 / float(np.sqrt(cfg.slack_weight))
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
                P_csc, self._q, A, self._l, self._u,
                eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
                polishing=False, warm_starting=True, verbose=False,
                # Check convergence and adapt ρ every 10 iterations (default 25 and
                # automatic): measured on closed-loop instances, the median solve drops from
                # 50 to 30 iterations and the 99th percentile from 175 to 120.
                check_termination=10, adaptive_rho_interval=10,
                **_OSQP_EXTRA,
            )
        except Exception as error:  # osqp raises ValueError and its own types
            raise SolverError(f"OSQP setup failed: {error}") from error
        self._osqp_inf = float(osqp.constant("OSQP_INFTY"))
        # An iterate that stopped at max_iter is still used: it is checked against the
        # exact rows below (and scaled towards 0 until it meets them) like any solution.
        # Infeasibility, non-convexity and the like fail closed.
        self._accepted_status = {
            int(osqp.SolverStatus.OSQP_SOLVED),
            int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE),
            int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED),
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
            ext.update_data_mat(P_x=self._P_dense[self._p_gather], P_i=None, A_x=A_data, A_i=None)
            ext.solve()
            info = ext.info
            return int(info.status_val), str(info.status), int(info.iter), np.array(ext.solution.x)
        self._solver.update(q=self._q, l=self._l, u=self._u, Ax=A_data, Px=self._P_dense[self._p_gather])
        res = self._solver.solve(raise_error=False)
        x = None if res.x is None else np.asarray(res.x)
        return int(res.info.status_val), str(res.info.status), int(res.info.iter), x

    def constraint_data(
        self, P: np.ndarray, rows: Sequence[ObstacleRow]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per obstacle: h, the exact row's linear part, β, and the mode's row (lin, rhs).

        The mode's row reads ``mode_lin @ u − β @ τ >= mode_rhs`` (β only in ``exact``).
        Vectorised over the obstacles (see :mod:`vscbf_service.control.cbf` for the terms).
        """
        cfg = self.cfg
        lam, gamma = cfg.lambda_m_per_px2, cfg.gamma_per_s
        k = len(rows)
        if k == 0:
            empty = np.zeros((0, self.n))
            return np.zeros(0), empty, np.zeros((0, _N_TAU)), empty, np.zeros(0)
        try:
            data = np.array(
                [(m.center_px[0], m.center_px[1], m.radius_px, m.min_depth_m, m.point_depth_m)
                 for m in (r.measurement for r in rows)],
                dtype=float,
            )
        except (TypeError, ValueError, IndexError):
            data = np.full((k, 5), np.nan)
        # finite everything, radius >= 0, depths > 0; otherwise name the offending obstacle
        if not (np.isfinite(data).all() and (data[:, 2] >= 0.0).all() and (data[:, 3:] > 0.0).all()):
            for r in rows:
                r.measurement.checked(r.name)
        y = data[:, :2]
        z_pt = data[:, 4]
        d = y - self.y_xi
        du, dv = d[:, 0], d[:, 1]
        h = lam * (du * du + dv * dv - data[:, 2] ** 2) + (data[:, 3] - cfg.d_s_m)
        kk = 2.0 * lam / z_pt
        c = np.empty((k, 3))
        c[:, 0] = kk * du
        c[:, 1] = kk * dv
        c[:, 2] = 1.0 - kk * (du * y[:, 0] + dv * y[:, 1])
        if all(r.box is None for r in rows):
            exact_lin = (c @ self._mid3) @ P
            beta = (np.abs(c) @ self._half3)[:, :_N_TAU]
        else:
            mid3 = np.stack([self._mid3 if r.box is None else r.box.mid3 for r in rows])
            half3 = np.stack([self._half3 if r.box is None else r.box.half3 for r in rows])
            exact_lin = np.einsum("kb,kbl->kl", c, mid3) @ P
            beta = np.einsum("kb,kbl->kl", np.abs(c), half3)[:, :_N_TAU]
        if self.mode == "paper":
            theta = np.array([r.theta_hat for r in rows]).reshape(k, 3, N_ROW)
            mode_lin = np.einsum("kb,kbl->kl", c, theta) @ P
            mode_rhs = -gamma * h + np.array([self.paper_bound(r, P) for r in rows])
        else:
            mode_lin = exact_lin
            mode_rhs = -gamma * h
        return h, exact_lin, beta, mode_lin, mode_rhs

    def fov_data(
        self, P: np.ndarray, target: FovTarget
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The field-of-view rows (MATH.md §8): h [px], the exact row's linear part, β."""
        h = fov_barriers(target.y_px, self.image_size_px, self.cfg.fov_margin_px)
        c = fov_rate_coefficients(target.y_px, target.depth_m)
        exact_lin = (c @ target.box.mid3) @ P
        beta = (np.abs(c) @ target.box.half3)[:, :_N_TAU]
        return h, exact_lin, beta

    def solve(
        self, u_nom: np.ndarray, P: np.ndarray, rows: Sequence[ObstacleRow], fov: FovTarget | None = None
    ) -> FilterResult:
        """Filter û [rad/s] at the motion regressor P(q) with the visible obstacles.

        With ``fov`` (the target, in ``exact`` mode with ``filter.fov_margin_px`` > 0) the four
        field-of-view rows join the QP in the same robust form, over the target's θ box.
        """
        t0 = time.perf_counter()
        u_nom = np.asarray(u_nom, dtype=float)
        if u_nom.shape != (self.n,) or not np.isfinite(u_nom).all() or not np.isfinite(P).all():
            return self._fail(u_nom, (), t0, "non-finite or malformed nominal command or kinematics")
        k = len(rows)
        if k > self.max_obstacles:
            return self._fail(
                u_nom, (), t0,
                f"{k} obstacles visible but the filter has rows for {self.max_obstacles} "
                "(filter.max_obstacles)",
            )
        h, exact_lin, beta, mode_lin, mode_rhs = self.constraint_data(P, rows)
        names = [r.name for r in rows]
        if fov is not None and self.n_fov:
            fh, flin, fbeta = self.fov_data(P, fov)
            h = np.concatenate([h, fh])
            exact_lin = np.vstack([exact_lin, flin])
            beta = np.vstack([beta, fbeta])
            mode_lin = np.vstack([mode_lin, flin])
            mode_rhs = np.concatenate([mode_rhs, -self.cfg.gamma_per_s * fh])
            names += list(FOV_NAMES)
            k = len(names)
        P12 = P[:_N_TAU]
        lim = self.limits
        if self.mode == "off":
            u = np.minimum(np.maximum(u_nom, -lim), lim)
            return self._report(u, u_nom, names, h, self._exact_margins(u, h, exact_lin, beta, P12),
                                mode_rhs, np.zeros(k), t0, "off", 0, 1.0)

        # Fill the per-cycle entries of A, l, u, q, P.
        A, lower, upper = self._A_dense, self._l, self._u
        cbf_rows, slack_rows = self._cbf_rows, self._slack_rows
        iu, itau = self._iu, self._itau
        uses_tau = self.mode == "exact" and k > 0
        # τ rows: τ >= ±P u while an exact row is present, else τ pinned to 0 (and the
        # u coefficients zeroed, so the rows say 0 <= τ <= 0).
        Pd = self._P_dense
        if uses_tau:
            A[self._r_tau_minus, iu] = -P12
            A[self._r_tau_plus, iu] = P12
            upper[self._r_tau_minus] = _INF
            upper[self._r_tau_plus] = _INF
            M = P12.T @ P12
            eps = 1.0 / max(1.0, float(np.trace(M)))
            Pd[iu, iu] = self._two_eye - eps * M
            Pd[self._tau_diag, self._tau_diag] = eps
        else:
            Pd[iu, iu] = self._two_eye
            Pd[self._tau_diag, self._tau_diag] = 1.0
            A[self._r_tau_minus, iu] = 0.0
            A[self._r_tau_plus, iu] = 0.0
            upper[self._r_tau_minus] = 0.0
            upper[self._r_tau_plus] = 0.0
        A[self._r_cbf, iu] = 0.0
        A[self._r_cbf, itau] = 0.0
        lower[self._r_cbf] = -_INF
        upper[self._r_slack] = 0.0
        A[self._cbf_rows, self._p_diag_idx[self._islack]] = 1.0
        if k:
            bound = mode_rhs
            lin = mode_lin
            hard = np.zeros(k, dtype=bool)
            if self.mode == "paper":
                # A paper row is linear, ĝ_i u >= −γh_i + B_i, and its best value over the
                # speed box is Σ_j |ĝ_ij| q̇max_j. B_i is usually far beyond that reach. A
                # heavily weighted slack, w Σ_i (bound_i − ĝ_i u)², then makes u maximise
                # Σ_i bound_i ĝ_i u over the box before it minimises ‖u − û‖². Such a weight
                # would put numbers of 10¹² into OSQP, so its limit is written directly: the
                # rows out of reach are replaced by one hard row, c u >= 0.99 Σ_j |c_j| q̇max_j
                # with c = Σ_i bound_i ĝ_i (always feasible), in the first such row's slot.
                reach = np.abs(mode_lin) @ lim
                hard = bound > 0.99 * reach
                if hard.any():
                    c = bound[hard] @ mode_lin[hard]
                    c = c / max(float(np.abs(c).max()), 1e-300)
                    first = int(np.flatnonzero(hard)[0])
                    lin = mode_lin.copy()
                    bound = np.where(hard, -_INF, bound)
                    lin[hard] = 0.0
                    lin[first] = c
                    bound[first] = 0.99 * float(np.abs(c) @ lim)
            A[cbf_rows[:k], iu] = lin
            if uses_tau:
                A[cbf_rows[:k], itau] = -beta
            lower[cbf_rows[:k]] = bound
            # Any other row that u = 0 does not meet gets a slack, at most down to "no worse
            # than now" (the row at 0), so that u = 0 stays feasible. The slack is scaled,
            # s = σ s' with σ = 1/√w: s' has unit curvature (w s² = s'²), which keeps OSQP's
            # KKT system well conditioned for any weight w.
            needs = (bound > 0.0) & ~hard & np.isfinite(bound)
            if needs.any():
                sigma = self._slack_sigma
                upper[slack_rows[:k][needs]] = bound[needs] / sigma
                cols = self._islack.start + np.flatnonzero(needs)
                A[cbf_rows[:k][needs], cols] = sigma
        self._q[iu] = -2.0 * u_nom
        status_val, status, iterations, x = self._osqp_solve(A[self._gather])
        if status_val not in self._accepted_status or x is None:
            return self._fail(u_nom, rows, t0, f"OSQP: {status}", h=h[: len(rows)], iterations=iterations)
        if not np.isfinite(x).all():
            return self._fail(u_nom, rows, t0, f"OSQP returned non-finite values ({status})",
                              h=h[: len(rows)])
        u = np.minimum(np.maximum(x[iu], -lim), lim)

        # Certify against the exact rows. Row i needs g_i(u) >= f_i with g_i the worst-case
        # ḣ_i + γh_i (see _exact_margins), f_i = 0 while h_i >= 0 and f_i = γh_i ("no worse
        # than now") while h_i < 0. g_i is concave with g_i(0) = γh_i >= f_i, so
        # g_i(s u) >= s g_i(u) + (1 − s) γh_i >= f_i for s <= (γh_i − f_i) / (γh_i − g_i(u)):
        # a missed row scales u towards 0 by the largest such s.
        scaled_by = 1.0
        g = self._exact_margins(u, h, exact_lin, beta, P12)
        if self.mode == "exact":
            g0 = self.cfg.gamma_per_s * h
            floor = np.minimum(0.0, g0)
            missed = g < floor - _CHECK_TOL
            if missed.any():
                s_max = (g0[missed] - floor[missed]) / (g0[missed] - g[missed])
                scaled_by = min(1.0, max(0.0, float(s_max.min())))
                u = u * scaled_by
                g = self._exact_margins(u, h, exact_lin, beta, P12)
                if (g < floor - 1e-7).any():  # cannot happen; fail closed if it does
                    return self._fail(u_nom, rows, t0, "exact row missed after scaling", h=h[: len(rows)])
        margins = g if self.mode == "exact" else mode_lin @ u - mode_rhs
        # The slack reported is the shortfall of the returned u against the mode's row (the
        # QP's slack variable is only as accurate as the solver's iterate).
        slack = np.maximum(-margins, 0.0)
        return self._report(u, u_nom, names, h, margins, mode_rhs, slack, t0, status, iterations,
                            scaled_by)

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
        names: Sequence[str],
        h: np.ndarray,
        margins: np.ndarray,
        mode_rhs: np.ndarray,
        slack: np.ndarray,
        t0: float,
        status: str,
        iterations: int,
        scaled_by: float,
    ) -> FilterResult:
        # A row is active when it binds within the solver's tolerance.
        tol = 10.0 * (self.cfg.eps_abs + self.cfg.eps_rel * np.abs(mode_rhs))
        active = (margins <= tol) & (self.mode != "off")
        reports = tuple(
            ConstraintReport(name, hi, mi, ai, si, bi)
            for name, hi, mi, ai, si, bi in zip(
                names, h.tolist(), margins.tolist(), active.tolist(), slack.tolist(), mode_rhs.tolist(),
                strict=True,
            )
        )
        reason = ""
        if k_neg := [name for name, hi in zip(names, h.tolist(), strict=True) if hi < 0]:
            reason = "h < 0 on " + ", ".join(k_neg)
        if (slack > 1e-9).any():
            reason = (reason + "; " if reason else "") + "slack used"
        n_obs = len(names) - (len(FOV_NAMES) if names[-len(FOV_NAMES):] == list(FOV_NAMES) else 0)
        return FilterResult(u, u_nom, self.mode, status, True, reports[:n_obs], time.perf_counter() - t0,
                            iterations, scaled_by, reason, reports[n_obs:])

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
