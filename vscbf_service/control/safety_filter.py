"""The safety filter (44): a QP (DAQP by default, OSQP selectable) with one VS-CBF row per visible obstacle.

    min ‖u − û‖²  s.t.  |u_j| <= q̇_max,j  and, per obstacle i, the CBF row of the mode

Modes:

- ``exact`` (default): MATH.md §6's robust counterpart, sound for every θ_O in the
  box: ``L_i u − β_iᵀ τ ≥ −γ h_i`` with ``τ ≥ |P u|`` (12 shared auxiliary variables;
  see :mod:`vscbf_service.control.cbf` for why this is exactly MATH.md's 39-variable form).
- ``paper``: the paper's constant bound B of (37), evaluated at the speed limits:
  ``ĝ_i u ≥ −γ h_i + B_i`` with
  ``B_i = (‖2λ d‖ ‖Y_O(q, q̇_max, y_O)‖ / ᶜz + ‖Y_z,3(q, q̇_max)‖) ‖θ_hi − θ_lo‖``.
- ``off``: û only (the rows are still evaluated, for telemetry).

One QP, set up once with room for ``max_obstacles`` rows, is updated and warm
started every cycle, on DAQP (``filter.solver = "daqp"``, the default: a dual
active-set method whose answer is the QP's optimum to rounding, warm started from
the previous cycle's active set) or OSQP (``"osqp"``: ADMM to eps_abs/eps_rel, then
polished). A row whose bound is not met by u = 0 (h_i < 0, or B_i > γ h_i in
``paper`` mode) gets a slack with a heavy weight, and the result says so. Every
solution is checked against the exact rows before it is returned; a solution that
misses them is scaled towards u = 0, which meets every row with h_i >= 0 (the exact
rows are concave in u), and a solver failure gives u = 0 with the reason. Never a
stale or unchecked command.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import NamedTuple

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

from vscbf_service.config import FilterConfig
from vscbf_service.control import cbf
from vscbf_service.control.camera_model import N_ROW, Y, Y_z
from vscbf_service.control.intervals import IntervalArray
from vscbf_service.errors import SolverError

_N_TAU = N_ROW - 1  # rows of P that can be nonzero
_INF = np.inf
_CHECK_TOL = 1e-9  # [m/s] an exact row counts as met down to this margin
_OSQP_EXTRA: dict[str, object] = {}
#: DAQP's primal feasibility tolerance: far inside the certification's _CHECK_TOL
_DAQP_PRIMAL_TOL = 1e-10
_DAQP_INF = 1e30
#: DAQP exit flags: 1 optimal; -1 infeasible, -2 cycling, -3 unbounded, -4 iteration
#: limit, -5 non-convex, -6 overdetermined initial active set
_DAQP_STATUS = {1: "solved", 2: "solved (soft)", -1: "primal infeasible", -2: "cycling",
                -3: "unbounded", -4: "iteration limit reached", -5: "non-convex",
                -6: "overdetermined initial active set"}


class QPData(NamedTuple):
    """One cycle's QP as the filter hands it to its backend, dense.

    ``min ½ xᵀ P x + qᵀ x  s.t.  l <= A x <= u`` over x = [u (n), τ (12), slack (m)];
    infinite bounds are ±inf. ``P`` is the full symmetric matrix.
    """

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    l: np.ndarray  # noqa: E741 - the QP literature's name
    u: np.ndarray


class ObstacleRow(NamedTuple):
    """The inputs of one obstacle's CBF row: measurement, estimate, and its θ box.

    ``box`` is the obstacle's own box [θ_lo, θ_hi] (e.g. refined at its first sighting);
    None uses the filter's box.
    """

    name: str
    measurement: cbf.ObstacleMeasurement
    theta_hat: np.ndarray
    box: IntervalArray | None = None


class GeometryRow(NamedTuple):
    """One robot-shape/obstacle pair for an h_geo row: h_geo = d − ``filter.geometry_margin_m``.

    ``distance_m`` is the signed distance d(q) [m] and ``gradient`` ∂d/∂q (n,) [m/rad]
    at the witness point (:class:`vscbf_service.control.distances.Proximity`), so that
    ḣ_geo = gradient · u for a static obstacle.
    """

    name: str
    distance_m: float
    gradient: np.ndarray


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
    #: the h_geo rows (h = d − geometry_margin_m [m], margin = ḣ + γ_geo h [m/s])
    geometry: tuple[ConstraintReport, ...] = ()

    @property
    def slack_total(self) -> float:
        """Sum of the slacks [m/s]."""
        return float(sum(c.slack for c in self.constraints) + sum(c.slack for c in self.geometry))


class SafetyFilter:
    """The QP of (44), kept and warm started across cycles."""

    def __init__(
        self,
        cfg: FilterConfig,
        box: IntervalArray,
        speed_limits_rad_s: np.ndarray,
        y_xi_px: np.ndarray,
        n_joints: int = 6,
        geometry_rows: int | None = None,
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
        #: h_geo rows kept in the QP: ``geometry_rows``, default filter.max_geometry_rows (0 with
        #: filter.geometry off, or when nothing can give them: the paper's QP alone)
        if not cfg.geometry:
            self.g_max = 0
        else:
            self.g_max = cfg.max_geometry_rows if geometry_rows is None else geometry_rows
        n, m, g = self.n, self.m_max, self.g_max
        self._iu = slice(0, n)
        self._itau = slice(n, n + _N_TAU)
        # slacks: the obstacle rows' (m), then the h_geo rows' (g)
        self._islack = slice(n + _N_TAU, n + _N_TAU + m + g)
        self._islack_cbf = slice(n + _N_TAU, n + _N_TAU + m)
        self._islack_geo = slice(n + _N_TAU + m, n + _N_TAU + m + g)
        self.nx = n + _N_TAU + m + g
        # Rows: box (n), τ − P u >= 0 (12), τ + P u >= 0 (12), CBF (m), h_geo (g),
        # slack bounds (m + g).
        self._r_box = slice(0, n)
        self._r_tau_minus = slice(n, n + _N_TAU)
        self._r_tau_plus = slice(n + _N_TAU, n + 2 * _N_TAU)
        self._r_cbf = slice(n + 2 * _N_TAU, n + 2 * _N_TAU + m)
        self._r_geo = slice(self._r_cbf.stop, self._r_cbf.stop + g)
        self._r_slack = slice(self._r_geo.stop, self._r_geo.stop + m + g)
        self._cbf_rows = np.arange(self._r_cbf.start, self._r_cbf.stop)
        self._geo_rows = np.arange(self._r_geo.start, self._r_geo.stop)
        self._slack_rows = np.arange(self._r_slack.start, self._r_slack.stop)
        self.nc = self._r_slack.stop

        pattern = np.zeros((self.nc, self.nx))
        pattern[self._r_box, self._iu] = np.eye(n)
        pattern[self._r_tau_minus, self._iu] = 1.0
        pattern[self._r_tau_plus, self._iu] = 1.0
        pattern[self._r_tau_minus, self._itau] = np.eye(_N_TAU)
        pattern[self._r_tau_plus, self._itau] = np.eye(_N_TAU)
        pattern[self._r_cbf, self._iu] = 1.0
        pattern[self._r_cbf, self._itau] = 1.0
        pattern[self._r_cbf, self._islack_cbf] = np.eye(m)
        pattern[self._r_geo, self._iu] = 1.0
        pattern[self._r_geo, self._islack_geo] = np.eye(g)
        pattern[self._r_slack, self._islack] = np.eye(m + g)
        A = sp.csc_matrix(pattern)
        A.sort_indices()
        # Gather map: A.data[k] = dense[rows[k], cols[k]].
        cols = np.repeat(np.arange(self.nx), np.diff(A.indptr))
        self._gather = (A.indices.copy(), cols)
        self._A_dense = np.zeros((self.nc, self.nx))
        self._A_dense[self._r_box, self._iu] = np.eye(n)
        self._A_dense[self._r_tau_minus, self._itau] = np.eye(_N_TAU)
        self._A_dense[self._r_tau_plus, self._itau] = np.eye(_N_TAU)
        self._A_dense[self._r_cbf, self._islack_cbf] = np.eye(m)
        self._A_dense[self._r_geo, self._islack_geo] = np.eye(g)
        self._A_dense[self._r_slack, self._islack] = np.eye(m + g)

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
        self._P_dense[self._islack, self._islack] = 2.0 * np.eye(m + g)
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
        self.solver = cfg.solver
        self._osqp_inf = float(osqp.constant("OSQP_INFTY"))
        self._solver = osqp.OSQP()
        self._daqp = daqp.Model()
        self._sense_cold = np.zeros(self.nc, dtype=np.intc)
        try:
            if self.solver == "osqp":
                self._solver.setup(
                    P_csc, self._q, A, self._l, self._u,
                    eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
                    # Polishing: from ADMM's active set, one KKT solve gives the optimum to
                    # rounding whenever that set is right (without it, an answer that misses
                    # an exact row by eps_abs is scaled towards 0, further from the optimum).
                    polishing=True, warm_starting=True, verbose=False,
                    # Check convergence and adapt ρ every 10 iterations (default 25 and
                    # automatic): measured on closed-loop instances, the median solve drops from
                    # 50 to 30 iterations and the 99th percentile from 175 to 120.
                    check_termination=10, adaptive_rho_interval=10,
                    **_OSQP_EXTRA,
                )
            else:
                flag, _ = self._daqp.setup(
                    self._P_dense, self._q, self._A_dense, np.minimum(self._u, _DAQP_INF),
                    np.maximum(self._l, -_DAQP_INF), self._sense_cold,
                )
                if flag < 0:
                    raise ValueError(f"exit flag {flag}")
                self._daqp.settings = {"primal_tol": _DAQP_PRIMAL_TOL, "iter_limit": cfg.max_iter}
        except Exception as error:  # osqp and daqp raise ValueError and their own types
            raise SolverError(f"{self.solver.upper()} setup failed: {error}") from error
        # An OSQP iterate that stopped at max_iter is still used: it is checked against the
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

    def _daqp_solve(
        self, P: np.ndarray, q: np.ndarray, A: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[bool, str, int, np.ndarray | None]:
        """Update DAQP's workspace with a cycle's data and solve.

        The workspace keeps the previous cycle's active set as the warm start; a warm start
        that the new data makes unusable (cycling, an overdetermined set) is retried once
        from scratch.
        """
        model = self._daqp
        model.update(H=P, f=q, A=A, bupper=np.minimum(upper, _DAQP_INF),
                     blower=np.maximum(lower, -_DAQP_INF))
        x, _, flag, info = model.solve()
        iterations = int(info["iterations"])
        if flag < 0 and flag != -1:
            model.update(sense=self._sense_cold)
            x, _, flag, info = model.solve()
            iterations += int(info["iterations"])
        if flag != 1:
            return False, _DAQP_STATUS.get(int(flag), f"exit flag {flag}"), iterations, None
        return True, "solved", iterations, x

    def _backend_solve(self) -> tuple[bool, str, int, np.ndarray | None]:
        """Solve the QP held in the dense arrays; (accepted, status, iterations, x)."""
        if self.solver == "daqp":
            return self._daqp_solve(self._P_dense, self._q, self._A_dense, self._l, self._u)
        status_val, status, iterations, x = self._osqp_solve(self._A_dense[self._gather])
        return status_val in self._accepted_status and x is not None, status, iterations, x

    def last_qp(self) -> QPData:
        """The QP of the last :meth:`solve` (copies), e.g. to replay it to other solvers."""
        return QPData(self._P_dense.copy(), self._q.copy(), self._A_dense.copy(),
                      self._l.copy(), self._u.copy())

    def solve_qp(self, qp: QPData) -> tuple[bool, str, int, np.ndarray | None]:
        """Solve a recorded QP on this filter's backend, warm started by its previous solve.

        For benchmarks: the QP must have this filter's shape. Returns (accepted, status,
        iterations, x); x is not certified here (:meth:`solve` does that).
        """
        if self.solver == "daqp":
            return self._daqp_solve(qp.P, qp.q, qp.A, qp.l, qp.u)
        self._P_dense[:] = qp.P
        self._q[:] = qp.q
        self._A_dense[:] = qp.A
        self._l[:] = qp.l
        self._u[:] = qp.u
        return self._backend_solve()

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

    def solve(
        self,
        u_nom: np.ndarray,
        P: np.ndarray,
        rows: Sequence[ObstacleRow],
        geometry: Sequence[GeometryRow] = (),
    ) -> FilterResult:
        """Filter û [rad/s] at the motion regressor P(q) with the visible obstacles.

        ``geometry`` holds the robot-shape/obstacle pairs within the activation distance:
        each gives the row ḣ_geo = ∇d · u >= −γ_geo h_geo in the same QP.
        """
        t0 = time.perf_counter()
        u_nom = np.asarray(u_nom, dtype=float)
        if u_nom.shape != (self.n,) or not np.isfinite(u_nom).all() or not np.isfinite(P).all():
            return self._fail(u_nom, (), t0, "non-finite or malformed nominal command or kinematics")
        k = len(rows)
        if k > self.m_max:
            return self._fail(
                u_nom, (), t0,
                f"{k} obstacles visible but the filter has rows for {self.m_max} (filter.max_obstacles)",
            )
        kg = len(geometry)
        if kg > self.g_max:
            if not self.cfg.geometry:
                where = "filter.geometry is off"
            elif self.g_max == 0:
                where = "built without h_geo rows: no workcell and workspace.remember_obstacles off"
            else:
                where = "filter.max_geometry_rows"
            return self._fail(
                u_nom, (), t0,
                f"{kg} robot-obstacle pairs within filter.geometry_activation_m but the filter has"
                f" rows for {self.g_max} ({where})",
            )
        h_geo, lin_geo = self.geometry_data(geometry)
        if not (np.isfinite(h_geo).all() and np.isfinite(lin_geo).all()):
            bad = [r.name for r, hi, li in zip(geometry, h_geo, lin_geo, strict=True)
                   if not (np.isfinite(hi) and np.isfinite(li).all())]
            return self._fail(u_nom, (), t0, "non-finite distance or gradient on " + ", ".join(bad))
        gamma_geo = self.cfg.geometry_gamma_per_s
        h, exact_lin, beta, mode_lin, mode_rhs = self.constraint_data(P, rows)
        P12 = P[:_N_TAU]
        lim = self.limits
        if self.mode == "off":
            u = np.minimum(np.maximum(u_nom, -lim), lim)
            geo = self._geometry_reports(geometry, h_geo, lin_geo @ u + gamma_geo * h_geo, np.zeros(kg))
            return self._report(u, u_nom, rows, h, self._exact_margins(u, h, exact_lin, beta, P12),
                                mode_rhs, np.zeros(k), t0, "off", 0, 1.0, geo)

        # Fill the per-cycle entries of A, l, u, q, P.
        A, lower, upper = self._A_dense, self._l, self._u
        cbf_rows, slack_rows = self._cbf_rows, self._slack_rows
        iu, itau = self._iu, self._itau
        uses_tau = self.mode == "exact" and k > 0
        # τ rows: τ >= ±P u while an exact row is present, else τ pinned to 0 (and the
        # u coefficients zeroed: the first set says 0 <= τ <= 0, the second is left free,
        # so that no two rows are the same constraint, which an active-set method minds).
        Pd = self._P_dense
        if uses_tau:
            A[self._r_tau_minus, iu] = -P12
            A[self._r_tau_plus, iu] = P12
            upper[self._r_tau_minus] = _INF
            upper[self._r_tau_plus] = _INF
            lower[self._r_tau_plus] = 0.0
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
            lower[self._r_tau_plus] = -_INF
            upper[self._r_tau_plus] = _INF
        A[self._r_cbf, iu] = 0.0
        A[self._r_cbf, itau] = 0.0
        lower[self._r_cbf] = -_INF
        upper[self._r_slack] = 0.0
        A[self._cbf_rows, self._p_diag_idx[self._islack_cbf]] = 1.0
        # h_geo rows: linear in u, with a slack like the obstacle rows' when u = 0 misses them
        geo_rows = self._geo_rows
        A[geo_rows, iu] = 0.0
        lower[geo_rows] = -_INF
        A[geo_rows, self._p_diag_idx[self._islack_geo]] = 1.0
        if kg:
            bound_geo = -gamma_geo * h_geo
            A[geo_rows[:kg], iu] = lin_geo
            lower[geo_rows[:kg]] = bound_geo
            needs_geo = bound_geo > 0.0
            if needs_geo.any():
                sigma = self._slack_sigma
                idx = np.flatnonzero(needs_geo)
                upper[slack_rows[self.m_max + idx]] = bound_geo[needs_geo] / sigma
                A[geo_rows[idx], self._islack_geo.start + idx] = sigma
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
        accepted, status, iterations, x = self._backend_solve()
        name = self.solver.upper()
        if not accepted or x is None:
            return self._fail(u_nom, rows, t0, f"{name}: {status}", h=h, iterations=iterations)
        if not np.isfinite(x).all():
            return self._fail(u_nom, rows, t0, f"{name} returned non-finite values ({status})", h=h)
        u = np.minimum(np.maximum(x[iu], -lim), lim)

        # Certify against the exact rows. Row i needs g_i(u) >= f_i with g_i the worst-case
        # ḣ_i + γh_i (see _exact_margins), f_i = 0 while h_i >= 0 and f_i = γh_i ("no worse
        # than now") while h_i < 0. g_i is concave with g_i(0) = γh_i >= f_i, so
        # g_i(s u) >= s g_i(u) + (1 − s) γh_i >= f_i for s <= (γh_i − f_i) / (γh_i − g_i(u)):
        # a missed row scales u towards 0 by the largest such s.
        # The h_geo rows are linear, g(u) = ∇d · u + γ_geo h_geo, and certified the same way
        # in every mode that filters.
        scaled_by = 1.0
        g = self._exact_margins(u, h, exact_lin, beta, P12)
        g_geo = lin_geo @ u + gamma_geo * h_geo
        g0_geo = gamma_geo * h_geo
        floor_geo = np.minimum(0.0, g0_geo)
        g0 = self.cfg.gamma_per_s * h
        floor = np.minimum(0.0, g0)
        exact = self.mode == "exact"
        missed = g < floor - _CHECK_TOL if exact else np.zeros(k, dtype=bool)
        missed_geo = g_geo < floor_geo - _CHECK_TOL
        if missed.any() or missed_geo.any():
            s_max = np.concatenate([
                (g0[missed] - floor[missed]) / (g0[missed] - g[missed]),
                (g0_geo[missed_geo] - floor_geo[missed_geo]) / (g0_geo[missed_geo] - g_geo[missed_geo]),
            ])
            scaled_by = min(1.0, max(0.0, float(s_max.min())))
            u = u * scaled_by
            g = self._exact_margins(u, h, exact_lin, beta, P12)
            g_geo = lin_geo @ u + gamma_geo * h_geo
            # cannot happen; fail closed if it does
            if (exact and (g < floor - 1e-7).any()) or (g_geo < floor_geo - 1e-7).any():
                return self._fail(u_nom, rows, t0, "exact or h_geo row missed after scaling", h=h)
        margins = g if exact else mode_lin @ u - mode_rhs
        # The slack reported is the shortfall of the returned u against the mode's row (the
        # QP's slack variable is only as accurate as the solver's iterate).
        # A shortfall within the certification's tolerance is rounding, not slack.
        slack = np.where(margins < -_CHECK_TOL, -margins, 0.0)
        geo = self._geometry_reports(geometry, h_geo, g_geo, np.where(g_geo < -_CHECK_TOL, -g_geo, 0.0))
        return self._report(u, u_nom, rows, h, margins, mode_rhs, slack, t0, status, iterations,
                            scaled_by, geo)

    def geometry_data(self, geometry: Sequence[GeometryRow]) -> tuple[np.ndarray, np.ndarray]:
        """h_geo = d − ``filter.geometry_margin_m`` [m] and ∇d (kg x n) of the h_geo rows."""
        kg = len(geometry)
        h_geo = np.array([r.distance_m for r in geometry], dtype=float) - self.cfg.geometry_margin_m
        lin = np.full((kg, self.n), np.nan)
        for i, r in enumerate(geometry):
            grad = np.asarray(r.gradient, dtype=float)
            if grad.shape == (self.n,):
                lin[i] = grad
        return h_geo.reshape(kg), lin

    def _geometry_reports(
        self, geometry: Sequence[GeometryRow], h_geo: np.ndarray, margins: np.ndarray, slack: np.ndarray
    ) -> tuple[ConstraintReport, ...]:
        gamma_geo = self.cfg.geometry_gamma_per_s
        filtering = self.mode != "off"
        return tuple(
            ConstraintReport(r.name, float(hi), float(mi), bool(filtering and mi <= 10.0 * self.cfg.eps_abs),
                             float(si), float(-gamma_geo * hi))
            for r, hi, mi, si in zip(geometry, h_geo, margins, slack, strict=True)
        )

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
        margins: np.ndarray,
        mode_rhs: np.ndarray,
        slack: np.ndarray,
        t0: float,
        status: str,
        iterations: int,
        scaled_by: float,
        geometry: tuple[ConstraintReport, ...] = (),
    ) -> FilterResult:
        # A row is active when it binds within the solver's tolerance.
        tol = 10.0 * (self.cfg.eps_abs + self.cfg.eps_rel * np.abs(mode_rhs))
        active = (margins <= tol) & (self.mode != "off")
        reports = tuple(
            ConstraintReport(row.name, hi, mi, ai, si, bi)
            for row, hi, mi, ai, si, bi in zip(
                rows, h.tolist(), margins.tolist(), active.tolist(), slack.tolist(), mode_rhs.tolist(),
                strict=True,
            )
        )
        reason = ""
        if k_neg := [r.name for r, hi in zip(rows, h.tolist(), strict=True) if hi < 0]:
            reason = "h < 0 on " + ", ".join(k_neg)
        if g_neg := [c.name for c in geometry if c.h < 0]:
            reason = (reason + "; " if reason else "") + "h_geo < 0 on " + ", ".join(g_neg)
        if (slack > 1e-9).any() or any(c.slack > 1e-9 for c in geometry):
            reason = (reason + "; " if reason else "") + "slack used"
        return FilterResult(u, u_nom, self.mode, status, True, reports, time.perf_counter() - t0,
                            iterations, scaled_by, reason, geometry)

    def fail_closed(self, u_nom: np.ndarray, reason: str) -> FilterResult:
        """Zero velocity with the reason, for a cycle whose rows could not be formed."""
        return self._fail(np.asarray(u_nom, dtype=float), (), time.perf_counter(), reason)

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
