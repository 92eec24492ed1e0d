"""``vscbf bench sim``: the rendered closed loop, timed stage by stage."""

from __future__ import annotations

import dataclasses
import math
import platform
import time
from collections.abc import Sequence

import numpy as np

from sim.closed_loop import ClosedLoop, frame_costs
from sim.experiment import preset_config
from sim.scene import load_scene
from vscbf_service.config import VscbfConfig
from vscbf_service.control.excitation import excitation_command
from vscbf_service.errors import VscbfError

# --------------------------------------------------------------------------- benchmark


#: named start poses of the benchmark [rad]: the scene's start, and (paper scene) a view
#: of the object and two obstacles through the camera tilted towards the gripper (issue 13)
BENCH_START_POSES: dict[str, tuple[float, ...] | None] = {
    "start": None,
    "obstacles": (2.1107, -1.6955, 1.4631, -1.5741, -1.6166, -2.6932),
}


def bench_closed_loop(
    cfg: VscbfConfig | None = None, sim_seconds: float = 10.0, *, start: str | Sequence[float] = "start",
    scene: str = "paper",
) -> dict[str, object]:
    """Time the rendered closed loop (``vscbf bench sim``): 500 Hz physics, 30 Hz camera at 640x480.

    Runs the paper task's excitation and grasp servo (:class:`ClosedLoop`, as
    :func:`run_paper_task` runs them: render, perceive, control, command, step the
    physics) for ``sim_seconds`` of simulated time [s], from ``start`` (a name of
    :data:`BENCH_START_POSES` or six joint angles [rad]). Reports the realtime factor
    (simulated / wall time of the whole loop) and per stage the median, mean and 90th
    percentile of the per-frame wall-clock cost [ms] and the median process CPU time
    (``*_cpu_ms``: all threads, so rendering's GL threads count; less sensitive to other
    load on a shared machine). ``beyond_render_fraction`` is the share of a frame that
    is not rendering, (perception + control + physics) / (render + perception + control
    + physics) of the medians (``beyond_render_fraction_mean``: of the means).
    Diagnostics that only the simulation runs (true clearance, contact counting is in
    physics) are reported apart, ``diagnostics_median_ms``, and not in the fraction;
    ``cycle_median_ms`` is the whole cycle.
    """
    cfg = cfg if cfg is not None else preset_config("tuned")
    spec = load_scene(scene)
    if isinstance(start, str):
        if start not in BENCH_START_POSES:
            raise VscbfError(f"unknown start pose {start!r} (known: {', '.join(BENCH_START_POSES)})")
        q_start = BENCH_START_POSES[start]
    else:
        q_start = tuple(float(x) for x in start)
        if len(q_start) != 6:
            raise VscbfError(f"a start pose needs six joint angles, got {len(q_start)}")
    if q_start is not None:
        spec = dataclasses.replace(spec, robot=dataclasses.replace(spec.robot, start_q_rad=q_start))
    loop = ClosedLoop(cfg, spec)
    n = round(sim_seconds * cfg.loop.rate_hz)
    n_excite = min(n, round(cfg.loop.excitation_s * cfg.loop.rate_hz))
    q0 = loop.q
    y_d = np.array(loop.settings.y_d1_px)
    visible: list[int] = []
    target_frames = servo_frames = 0
    loop.renderer.render(loop.sim.data)  # GL warm-up, not timed
    loop.calibrate_end_effector()  # y_ξ and the gripper's silhouette, the arm held, not timed
    loop.stats = type(loop.stats)()  # the benchmark's frames only
    q0 = loop.q
    t_sim0 = loop.sim.time_s
    wall0 = time.perf_counter()
    try:
        for k in range(n):
            if k < n_excite:
                u_ref = excitation_command(
                    k * loop.dt, loop.q, q0, cfg.loop.excitation_amplitude_rad, cfg.loop.excitation_s
                )
                out = loop.cycle("excite", u_reference=u_ref)
            else:
                out = loop.cycle("servo_grasp", y_d_px=y_d)
                servo_frames += 1
            visible.append(len(out.perception.visible_obstacles()))
            target_frames += out.target is not None
    finally:
        wall = time.perf_counter() - wall0
        loop.close()
    st = loop.stats
    med, mean = frame_costs(st), frame_costs(st, np.mean)
    p90 = frame_costs(st, lambda x: float(np.percentile(x, 90)))

    def fraction(c: dict[str, float]) -> float:
        beyond = c["perception"] + c["control"] + c["physics"]
        return beyond / (c["render"] + beyond)

    simulated = loop.sim.time_s - t_sim0
    return {
        "sim_time_s": simulated,
        "wall_time_s": wall,
        "realtime_factor": simulated / wall,
        "frames": float(st.cycles),
        "physics_hz": 1.0 / loop.sim.dt,
        "camera_hz": float(cfg.loop.rate_hz),
        **{f"{k}_median_ms": v for k, v in med.items()},
        "beyond_render_fraction": fraction(med),
        "beyond_render_fraction_mean": fraction(mean),
        **{f"{k}_mean_ms": v for k, v in mean.items()},
        **{f"{k}_p90_ms": v for k, v in p90.items()},
        "diagnostics_median_ms": float(np.median(st.diagnostics_s) * 1e3) if st.diagnostics_s else math.nan,
        "cycle_median_ms": float(np.median(st.cycle_s) * 1e3) if st.cycle_s else math.nan,
        **{f"{k}_cpu_ms": float(np.median(v) * 1e3) for k, v in st.cpu_s.items()},
        "width_px": float(spec.camera.width_px),
        "height_px": float(spec.camera.height_px),
        "start": start if isinstance(start, str) else list(q_start or ()),
        "obstacles_visible_mean": float(np.mean(visible)) if visible else 0.0,
        "frames_with_target": target_frames,
        "servo_frames": servo_frames,
        "failed_cycles": st.failed_cycles,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
