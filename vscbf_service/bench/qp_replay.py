"""Replaying the safety filter's QPs to other solvers, like for like (``vscbf bench control``).

Each closed-loop cycle's QP is recorded once, as the filter hands it to its backend
(:class:`~vscbf_service.control.safety_filter.QPData`: ``min ½xᵀPx + qᵀx, l <= Ax <= u``), and
the whole sequence is then replayed, in order, to every solver: the filter's own
backends through :meth:`SafetyFilter.solve_qp` (each warm started by the previous
cycle's problem, as in the loop), qpsolvers' proxqp, daqp, piqp and clarabel (warm
started with the previous cycle's solution where the backend takes one), and cvxpy
with ``Parameter``s compiled once (DPP) on OSQP with the filter's OSQP settings. Every
answer is compared with a reference optimum (Clarabel at 1e-12 on the same QP).

Only the solve is timed (the conversion of a recorded QP into a backend's format is
done beforehand, once); the filter's certification against the exact rows is not part
of any entry (it is in ``solve_p50_us`` of the closed loop).
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NamedTuple

import numpy as np

from vscbf_service.control.safety_filter import QPData, SafetyFilter

#: tolerances of the qpsolvers backends: all far tighter than the 1e-3·|û| goal, so that
#: the comparison is at equal (high) accuracy
QPSOLVERS_SETTINGS: dict[str, dict[str, Any]] = {
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0},
    "daqp": {"primal_tol": 1e-10},
    "piqp": {"eps_abs": 1e-9, "eps_rel": 1e-9},
    "clarabel": {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9},
}
#: cvxpy's parameters cannot hold ±inf: an infinite bound is written as this, far beyond
#: any value the rows take (|u| <= 1.2 rad/s, τ = |P u| < 10 m/s)
_CVXPY_BIG = 1e6


class ReplayEntry(NamedTuple):
    """One solver over the replayed sequence."""

    times_s: list[float]
    iterations: list[float]
    distances: list[float]
    failures: int

    def summary(self, mask: np.ndarray | None = None) -> dict[str, Any]:
        """``p50_us``, ``p99_us``, ``iterations_p50``, ``max_distance`` (rad/s), ``failures``."""
        t = np.array(self.times_s)
        its = np.array(self.iterations, dtype=float)
        d = np.array(self.distances)
        out: dict[str, Any] = {
            "p50_us": float(np.median(t) * 1e6),
            "p99_us": float(np.percentile(t, 99) * 1e6),
            "iterations_p50": float(np.nanmedian(its)) if np.isfinite(its).any() else None,
            "max_distance": float(np.nanmax(d)) if np.isfinite(d).any() else math.nan,
            "failures": self.failures,
        }
        if mask is not None and mask.any():
            out["p50_active_us"] = float(np.median(t[mask]) * 1e6)
        return out


class _Split(NamedTuple):
    """A QP as bounds, inequalities and equalities (qpsolvers' and Clarabel's form)."""

    lb: np.ndarray
    ub: np.ndarray
    G: np.ndarray
    h: np.ndarray
    A: np.ndarray
    b: np.ndarray


def split(qp: QPData) -> _Split:
    """The bounds, inequalities and equalities of a recorded QP.

    Rows on one variable with coefficient 1 become bounds, l = u rows equalities, the rest
    one inequality per finite side; rows with no finite side are dropped.
    """
    n = len(qp.q)
    lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
    G, h, A, b = [], [], [], []
    for row, lo, hi in zip(qp.A, qp.l, qp.u, strict=True):
        nz = np.flatnonzero(row)
        if len(nz) == 1 and row[nz[0]] == 1.0:
            j = int(nz[0])
            lb[j], ub[j] = max(lb[j], lo), min(ub[j], hi)
        elif len(nz) == 0:
            continue
        elif math.isfinite(lo) and lo == hi:
            A.append(row)
            b.append(hi)
        else:
            if math.isfinite(hi):
                G.append(row)
                h.append(hi)
            if math.isfinite(lo):
                G.append(-row)
                h.append(-lo)
    return _Split(lb, ub, np.array(G).reshape(-1, n), np.array(h), np.array(A).reshape(-1, n), np.array(b))


def reference_optimum(qp: QPData) -> np.ndarray:
    """The QP's optimum by Clarabel at 1e-12 (bounds as inequalities)."""
    import clarabel
    import scipy.sparse as sp

    s = split(qp)
    n = len(qp.q)
    eye = np.eye(n)
    fin_lb, fin_ub = np.isfinite(s.lb), np.isfinite(s.ub)
    fixed = fin_lb & fin_ub & (s.lb == s.ub)
    rows_eq = [s.A, eye[fixed]]
    rhs_eq = [s.b, s.ub[fixed]]
    rows_in = [s.G, eye[fin_ub & ~fixed], -eye[fin_lb & ~fixed]]
    rhs_in = [s.h, s.ub[fin_ub & ~fixed], -s.lb[fin_lb & ~fixed]]
    Aeq, beq = np.vstack(rows_eq), np.concatenate(rhs_eq)
    Ain, bin_ = np.vstack(rows_in), np.concatenate(rhs_in)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    cones = [clarabel.ZeroConeT(len(beq)), clarabel.NonnegativeConeT(len(bin_))]
    solver = clarabel.DefaultSolver(
        sp.csc_matrix(np.triu(qp.P)), qp.q, sp.csc_matrix(np.vstack([Aeq, Ain])),
        np.concatenate([beq, bin_]), cones, settings,
    )
    return np.array(solver.solve().x)


def _distance(x: np.ndarray | None, ref: np.ndarray, n_u: int) -> float:
    """Distance of a solution's command part from the reference's [rad/s] (inf if none)."""
    if x is None or not np.isfinite(x).all():
        return math.inf
    return float(np.linalg.norm(np.asarray(x)[:n_u] - ref[:n_u]))


def replay_filter(sf: SafetyFilter, qps: Sequence[QPData], refs: Sequence[np.ndarray]) -> ReplayEntry:
    """The filter's backend on the sequence, warm started by each previous problem."""
    times, its, dist, fails = [], [], [], 0
    for qp, ref in zip(qps, refs, strict=True):
        t0 = time.perf_counter()
        ok, _, iterations, x = sf.solve_qp(qp)
        times.append(time.perf_counter() - t0)
        its.append(float(iterations))
        fails += not ok
        dist.append(_distance(x, ref, sf.n))
    return ReplayEntry(times, its, dist, fails)


def _iterations(name: str, extras: dict[str, Any], counted: list[float]) -> float:
    info = extras.get("info")
    if name in ("proxqp", "piqp") and info is not None:
        return float(info.iter)
    return counted.pop() if counted else math.nan


class _Counting:
    """A stand-in for the ``daqp`` or ``clarabel`` module inside qpsolvers' backend module.

    qpsolvers drops the iteration count of these two backends; this records it from the
    backend's own result on each call (one Python call more inside the timed solve: well
    under a microsecond) and delegates everything else to the real module.
    """

    def __init__(self, module: Any, counted: list[float]):
        self._module = module
        self._counted = counted

    def __getattr__(self, attr: str) -> Any:
        return getattr(self._module, attr)

    def solve(self, *args: Any, **kwargs: Any) -> Any:  # daqp.solve
        out = self._module.solve(*args, **kwargs)
        self._counted.append(float(out[3]["iterations"]))
        return out

    def DefaultSolver(self, *args: Any, **kwargs: Any) -> Any:  # clarabel.DefaultSolver
        solver = self._module.DefaultSolver(*args, **kwargs)
        counted = self._counted

        class _Solver:
            def solve(self) -> Any:
                result = solver.solve()
                counted.append(float(result.iterations))
                return result

        return _Solver()


@contextlib.contextmanager
def _iteration_counter(name: str) -> Iterator[list[float]]:
    """While active, qpsolvers' daqp or clarabel backend records its iterations (a list)."""
    counted: list[float] = []
    module_name = {"daqp": "qpsolvers.solvers.daqp_", "clarabel": "qpsolvers.solvers.clarabel_"}.get(name)
    backend = sys.modules.get(module_name) if module_name else None
    if backend is None or not hasattr(backend, name):
        yield counted
        return
    real = getattr(backend, name)
    setattr(backend, name, _Counting(real, counted))
    try:
        yield counted
    finally:
        setattr(backend, name, real)


def replay_qpsolvers(name: str, qps: Sequence[QPData], refs: Sequence[np.ndarray], n_u: int) -> ReplayEntry:
    """One qpsolvers backend on the sequence (problems converted beforehand, untimed)."""
    import scipy.sparse as sp
    from qpsolvers import Problem, solve_problem

    sparse = name == "clarabel"  # qpsolvers converts dense matrices for it on every call otherwise

    def problem(qp: QPData) -> Any:
        s = split(qp)
        mats: list[Any] = [qp.P, s.G if len(s.h) else None, s.A if len(s.b) else None]
        if sparse:
            mats = [None if m is None else sp.csc_matrix(m) for m in mats]
        return Problem(mats[0], qp.q, mats[1], s.h if len(s.h) else None, mats[2],
                       s.b if len(s.b) else None, s.lb, s.ub)

    problems = [problem(qp) for qp in qps]
    settings = QPSOLVERS_SETTINGS[name]
    times, its, dist, fails = [], [], [], 0
    x_prev: np.ndarray | None = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "warm start ignored by this backend" and the like
        solve_problem(problems[0], solver=name, **settings)  # load the backend once, untimed
        with _iteration_counter(name) as counted:
            for prob, ref in zip(problems, refs, strict=True):
                counted.clear()
                t0 = time.perf_counter()
                sol = solve_problem(prob, solver=name, initvals=x_prev, **settings)
                times.append(time.perf_counter() - t0)
                found = bool(sol.found) and sol.x is not None
                fails += not found
                x_prev = np.asarray(sol.x) if found else None
                its.append(_iterations(name, sol.extras or {}, counted))
                dist.append(_distance(x_prev, ref, n_u))
    return ReplayEntry(times, its, dist, fails)


def cvxpy_dpp(sf: SafetyFilter) -> tuple[Callable[[QPData], tuple[np.ndarray | None, float, float]], Any]:
    """The filter's QP in cvxpy with ``Parameter``s, compiled once (DPP).

    Same objective (½xᵀPx + qᵀx, written ½‖F x‖² with P = FᵀF) and rows, on OSQP with
    the filter's OSQP settings, warm started. Returns a function that loads a recorded QP
    into the parameters and solves it: (x, wall time [s], OSQP's own solve time [s]).
    """
    import cvxpy as cp

    nx, nc = sf.nx, sf.nc
    F = cp.Parameter((nx, nx))
    q = cp.Parameter(nx)
    A = cp.Parameter((nc, nx))
    lo = cp.Parameter(nc)
    hi = cp.Parameter(nc)
    x = cp.Variable(nx)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(F @ x) + q @ x), [A @ x >= lo, A @ x <= hi])
    assert prob.is_dpp()
    cfg = sf.cfg
    options = dict(eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter, polishing=True,
                   check_termination=10, adaptive_rho_interval=10, warm_start=True)

    def solve(qp: QPData) -> tuple[np.ndarray | None, float, float]:
        t0 = time.perf_counter()
        F.value = np.linalg.cholesky(qp.P).T
        q.value = qp.q
        A.value = qp.A
        lo.value = np.maximum(qp.l, -_CVXPY_BIG)
        hi.value = np.minimum(qp.u, _CVXPY_BIG)
        prob.solve(solver=cp.OSQP, **options)
        wall = time.perf_counter() - t0
        own = prob.solver_stats.solve_time if prob.solver_stats is not None else math.nan
        ok = prob.status in ("optimal", "optimal_inaccurate") and x.value is not None
        return (np.asarray(x.value) if ok else None), wall, float(own or math.nan)

    return solve, prob


def replay_cvxpy_dpp(
    sf: SafetyFilter, qps: Sequence[QPData], refs: Sequence[np.ndarray]
) -> tuple[ReplayEntry, list[float]]:
    """Replay to cvxpy DPP; also returns OSQP's own solve times inside it."""
    solve, prob = cvxpy_dpp(sf)
    solve(qps[0])  # the compilation, once, untimed
    times, own, its, dist, fails = [], [], [], [], 0
    for qp, ref in zip(qps, refs, strict=True):
        x, wall, osqp_time = solve(qp)
        times.append(wall)
        own.append(osqp_time)
        stats = prob.solver_stats
        its.append(float(stats.num_iters) if stats is not None and stats.num_iters is not None else math.nan)
        fails += x is None
        dist.append(_distance(x, ref, sf.n))
    return ReplayEntry(times, its, dist, fails), own
