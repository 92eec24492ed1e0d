"""Benchmarks: ``vscbf bench control``.

The workload is the real one: closed-loop kinematic trajectories (excitation, then
servo) with three obstacles placed across the path so that their rows activate,
repeated over seeded miscalibrated cameras until the requested number of cycles.
Each cycle times the whole :meth:`ControlCore.step` (kinematics, four estimator
updates, nominal controller, filter) and, inside it, the filter. On a subset of
cycles the same QP is rebuilt with cvxpy and solved, side by side, for
``speedup_vs_cvxpy``.
"""

from __future__ import annotations

import dataclasses
import math
import platform
import time
from typing import Any

import numpy as np

from vscbf_service.config import VscbfConfig
from vscbf_service.control.core import ControlCore
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.control.safety_filter import FilterResult, SafetyFilter


def _cvxpy_solve(sf: SafetyFilter, u_nom: np.ndarray, P: np.ndarray, rows: Any) -> float:
    """Build the same QP with cvxpy from scratch and solve it; returns seconds."""
    import cvxpy as cp

    t0 = time.perf_counter()
    _, _, beta, mode_lin, mode_rhs = sf.constraint_data(P, rows)
    n = sf.n
    u = cp.Variable(n)
    tau = cp.Variable(beta.shape[1])
    s = cp.Variable(len(rows))
    cons = [u <= sf.limits, u >= -sf.limits, s >= 0]
    P12 = P[: beta.shape[1]]
    cons += [tau >= P12 @ u, tau >= -P12 @ u]
    for i in range(len(rows)):
        cons.append(mode_lin[i] @ u - beta[i] @ tau + s[i] >= mode_rhs[i])
        if mode_rhs[i] <= 0:
            cons.append(s[i] == 0)
    objective = cp.Minimize(
        cp.sum_squares(u - u_nom) + 1e-6 * cp.sum(tau) + sf.cfg.slack_weight * cp.sum(s)
    )
    prob = cp.Problem(objective, cons)
    prob.solve(solver=cp.OSQP, eps_abs=sf.cfg.eps_abs, eps_rel=sf.cfg.eps_rel, warm_start=False)
    return time.perf_counter() - t0


def bench_control(
    cfg: VscbfConfig, cycles: int = 10_000, cvxpy_every: int = 10, seed: int = 0
) -> dict[str, Any]:
    """Time ``cycles`` full control cycles of closed-loop runs; see the module doc."""
    from sim.kinematic import default_scenario, measure, place_obstacles_on_path
    from vscbf_service.control.excitation import excitation_command

    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, mode="exact"))
    kin = UR3Kinematics(cfg.robot.flange_frame)
    dt = 1.0 / cfg.loop.rate_hz
    cycle_s: list[float] = []
    solve_s: list[float] = []
    ours_paired: list[float] = []
    cvx_paired: list[float] = []
    visible: list[int] = []
    active: list[int] = []
    failed = 0
    trials = 0
    try:
        import cvxpy  # noqa: F401

        have_cvxpy = True
    except ImportError:
        have_cvxpy = False
    while len(cycle_s) < cycles:
        base = default_scenario(cfg, seed + trials, with_obstacles=False)
        scenario = place_obstacles_on_path(
            cfg, base, fractions=(0.3, 0.6, 0.9), depth_m=0.25, radius_px=60.0, kinematics=kin
        )
        trials += 1
        core = ControlCore(cfg, kin)
        sf = core.filter
        captured: dict[str, Any] = {}
        original = sf.solve

        def capture(
            u_nom: np.ndarray, P: np.ndarray, rows: Any, fov: Any = None, *,
            _orig: Any = original, _store: dict[str, Any] = captured,
        ) -> FilterResult:
            # the paired comparison below solves the obstacle rows alone (the comparator
            # has no field-of-view rows)
            _store["args"] = (u_nom.copy(), P.copy(), list(rows))
            return _orig(u_nom, P, rows, fov)

        sf.solve = capture  # type: ignore[method-assign]
        q = scenario.q0.copy()
        for k in range(int(20.0 / dt)):
            t = k * dt
            target, obstacles, _, _ = measure(scenario, kin, q, core.image_size_px)
            excite = t < cfg.loop.excitation_s
            servo = not excite and target is not None
            t0 = time.perf_counter()
            step = core.step(
                q, dt, target, obstacles,
                y_d_px=scenario.y_d_px if servo else None,
                u_reference=(
                    excitation_command(t, q, scenario.q0, cfg.loop.excitation_amplitude_rad,
                                       cfg.loop.excitation_s)
                    if excite else None
                ),
            )
            cycle_s.append(time.perf_counter() - t0)
            solve_s.append(step.solve_time_s)
            visible.append(len(step.constraints))
            active.append(sum(c.active for c in step.constraints))
            failed += not step.ok
            if have_cvxpy and len(cycle_s) % cvxpy_every == 0 and step.constraints:
                u_nom, P, rows = captured["args"]
                t1 = time.perf_counter()
                original(u_nom, P, rows)
                ours_paired.append(time.perf_counter() - t1)
                cvx_paired.append(_cvxpy_solve(sf, u_nom, P, rows))
            q = q + step.u * dt
            if len(cycle_s) >= cycles:
                break

    def pct(values: list[float], p: float) -> float:
        return float(np.percentile(values, p) * 1e6) if values else math.nan

    vis = np.array(visible)
    return {
        "cycles": len(cycle_s),
        "trajectories": trials,
        "cycle_p50_us": pct(cycle_s, 50),
        "cycle_p99_us": pct(cycle_s, 99),
        "solve_p50_us": pct(solve_s, 50),
        "solve_p99_us": pct(solve_s, 99),
        "speedup_vs_cvxpy": (
            float(np.median(cvx_paired) / np.median(ours_paired)) if cvx_paired else math.nan
        ),
        "cvxpy_p50_us": pct(cvx_paired, 50),
        "ours_paired_p50_us": pct(ours_paired, 50),
        "paired_samples": len(cvx_paired),
        "obstacles_visible_mean": float(vis.mean()),
        "cycles_with_3_obstacles": int(np.sum(vis >= 3)),
        "cycles_with_active_row": int(np.sum(np.array(active) > 0)),
        "failed_cycles": failed,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
