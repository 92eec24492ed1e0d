"""Benchmarks: ``vscbf bench control``.

The workload is the real one: closed-loop kinematic trajectories (excitation, then
servo) with three obstacles placed across the path so that their rows activate,
repeated over seeded miscalibrated cameras until the requested number of cycles.
Each cycle times the whole :meth:`ControlCore.step` (kinematics, four estimator
updates, nominal controller, filter) and, inside it, the filter, and counts the
cycles whose command the certification scaled towards 0 (``scaled_cycles``, with the
smallest factor ``scale_min``). On a subset of cycles the same QP is rebuilt with
cvxpy and solved, side by side, for ``speedup_vs_cvxpy``.

Then the like-for-like comparison (:mod:`vscbf_service.bench.qp_replay`): every cycle's QP,
recorded once, is replayed in order to the filter's backends, to qpsolvers' proxqp,
daqp, piqp and clarabel, and to cvxpy compiled once with parameters (DPP); the
``solvers`` object has one entry per solver (``p50_us``, ``p99_us``,
``iterations_p50``, ``max_distance`` from a reference optimum) and
``speedup_vs_cvxpy_dpp`` compares cvxpy DPP with the filter's own backend.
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
from vscbf_service.control.safety_filter import FilterResult, QPData, SafetyFilter

#: the qpsolvers backends of the replay
REPLAY_BACKENDS = ("proxqp", "daqp", "piqp", "clarabel")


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
    cfg: VscbfConfig, cycles: int = 10_000, cvxpy_every: int = 10, seed: int = 0,
    replay_cycles: int | None = None,
) -> dict[str, Any]:
    """Time ``cycles`` full control cycles of closed-loop runs; see the module doc.

    ``replay_cycles`` limits the replay to the first so many recorded QPs (all by default).
    """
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
    scales: list[float] = []
    qps: list[QPData] = []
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
            u_nom: np.ndarray, P: np.ndarray, rows: Any, geometry: Any = (),
            _orig: Any = original, _store: dict[str, Any] = captured, _sf: SafetyFilter = sf,
        ) -> FilterResult:
            _store["args"] = (u_nom.copy(), P.copy(), list(rows))
            result = _orig(u_nom, P, rows, geometry)
            _store["qp"] = _sf.last_qp()
            return result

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
            scales.append(step.scaled_by)
            qps.append(captured["qp"])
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
    sc = np.array(scales)
    replay = _replay(cfg, qps[:replay_cycles], np.array(active[: len(qps)])[:replay_cycles] > 0)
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
        "scaled_cycles": int(np.sum(sc < 1.0)),
        "scale_min": float(sc.min()) if sc.size else math.nan,
        "solver": cfg.filter.solver,
        **replay,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }


def _replay(cfg: VscbfConfig, qps: list[QPData], active: np.ndarray) -> dict[str, Any]:
    """Replay the recorded QPs to every solver (see :mod:`vscbf_service.bench.qp_replay`)."""
    import importlib.util

    from vscbf_service.bench import qp_replay as rp

    if not qps:
        return {}
    kin_nq = 6
    limits = np.array(cfg.robot.operating_speed_limits_rad_s)
    y_xi = np.array(cfg.camera.end_effector_px)
    from vscbf_service.control import camera_model as cm

    box = cm.theta_box(cfg.camera.bounds, cfg.workspace.point_box_m)

    # the recorded QPs' shape: the core's filter has h_geo rows only when something gives them
    # (a workcell, the obstacle memory); the replaying filters must have the same rows
    n_geo = qps[0].P.shape[0] - (kin_nq + 12 + cfg.filter.max_obstacles)

    def fresh(solver: str) -> SafetyFilter:
        fcfg = dataclasses.replace(cfg.filter, mode="exact", solver=solver)  # type: ignore[arg-type]
        return SafetyFilter(fcfg, box, limits, y_xi, kin_nq, geometry_rows=n_geo)

    refs = [rp.reference_optimum(qp) for qp in qps]
    entries: dict[str, rp.ReplayEntry] = {
        "vscbf": rp.replay_filter(fresh(cfg.filter.solver), qps, refs),
    }
    other = "osqp" if cfg.filter.solver == "daqp" else "daqp"
    entries[f"vscbf_{other}"] = rp.replay_filter(fresh(other), qps, refs)
    missing = []
    for name in REPLAY_BACKENDS:
        module = {"proxqp": "proxsuite"}.get(name, name)
        if importlib.util.find_spec("qpsolvers") is None or importlib.util.find_spec(module) is None:
            missing.append(name)
            continue
        entries[name] = rp.replay_qpsolvers(name, qps, refs, kin_nq)
    out: dict[str, Any] = {}
    if importlib.util.find_spec("cvxpy") is not None:
        dpp, own = rp.replay_cvxpy_dpp(fresh("osqp"), qps, refs)
        entries["cvxpy_dpp"] = dpp
        out["cvxpy_dpp_p50_us"] = float(np.median(dpp.times_s) * 1e6)
        out["cvxpy_dpp_osqp_p50_us"] = float(np.nanmedian(own) * 1e6)
    solvers = {name: e.summary(active) for name, e in entries.items()}
    ours = solvers["vscbf"]["p50_us"]
    if "cvxpy_dpp" in solvers:
        out["speedup_vs_cvxpy_dpp"] = solvers["cvxpy_dpp"]["p50_us"] / ours
        # the same solver on both sides (OSQP, the same settings): cvxpy's own overhead
        out["speedup_vs_cvxpy_dpp_same_solver"] = (
            solvers["cvxpy_dpp"]["p50_us"] / solvers["vscbf_osqp"]["p50_us"]
            if "vscbf_osqp" in solvers else math.nan
        )
    others = {k: v for k, v in solvers.items() if k not in ("vscbf", "cvxpy_dpp")}
    fastest = min(others, key=lambda k: others[k]["p50_us"])
    out.update({
        "replayed_qps": len(qps),
        "replayed_qps_with_active_row": int(active.sum()),
        "fastest_other_backend": fastest,
        "vscbf_p50_over_fastest_other": ours / others[fastest]["p50_us"],
        "solvers": solvers,
        "solvers_missing": missing,
    })
    return out
