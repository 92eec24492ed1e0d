"""Benchmarks of the simulated camera loop: ``vscbf bench sim`` and a render/perception bench.

:func:`bench_sim` runs the simulated closed loop as the service's mock-robot mode runs
it: physics at 500 Hz (MuJoCo steps of 2 ms), the eye-in-hand camera rendered at
30 Hz at 640x480 (one pass for colour and depth), perception of every frame, and one
control step per frame with the real control core (:meth:`ControlCore.step`, the
target marker as target, every visible obstacle as an :class:`ObstacleMeasurement`)
whose command goes back to the arm (:meth:`Simulation.speedj`): a closed loop. The
task is the paper's first phase: excitation (``cfg.loop.excitation_s``), then the
object's marker servoed to the grasp pixel y_d1.

Per frame it times the physics (the steps up to the frame's time), rendering,
perception (including the obstacles' centre depths) and control (measurements,
core step, command), and reports medians in milliseconds (wall clock, and process
CPU time as ``*_cpu_ms``, which other load on a shared machine inflates less), the
fraction of a frame spent beyond rendering, and the real-time factor (simulated
seconds per wall second of the whole loop).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim.render import RgbdRenderer
from sim.scene import Simulation, build_model, load_scene
from vscbf_service.cbf import ObstacleMeasurement
from vscbf_service.config import load_config
from vscbf_service.core import ControlCore, PointMeasurement
from vscbf_service.errors import VscbfError
from vscbf_service.excitation import excitation_command
from vscbf_service.frame import Frame
from vscbf_service.perception import Outcome, Perception, PerceptionResult, feature_point

#: the paper's grasp pixel y_d1 [px]
Y_D_PX = (461.0, 460.0)
#: named start poses [rad]: the scene's start, and (paper scene) a view of the object
#: and all three obstacles
START_POSES: dict[str, tuple[float, ...] | None] = {
    "start": None,
    "obstacles": (1.9707, -2.0881, 1.1636, -1.0961, -1.7516, 0.0238),
}
PHYSICS_HZ = 500.0
CAMERA_HZ = 30.0


def obstacle_measurements(
    frame: Frame, result: PerceptionResult, names: dict[int, str], size_px: tuple[int, int]
) -> dict[str, ObstacleMeasurement]:
    """The core's obstacle inputs: disc (y_O, r_O), ᶜz_O and the depth of the marker's centre.

    A disc whose centre lies outside the image (partly visible obstacle) becomes the
    disc centred at the nearest image pixel, its radius grown by the shift: it contains
    the original disc, so h can only decrease.
    """
    w, h = size_px
    out = {}
    for o in result.obstacles:
        obs = o.observation
        if obs is None or o.detection is None:
            continue
        centre = np.asarray(obs.y_px, dtype=float)
        clipped = np.clip(centre, [0.0, 0.0], [w - 1.0, h - 1.0])
        radius = float(obs.r_px + np.linalg.norm(centre - clipped))
        point = feature_point(frame, o.detection)
        z_centre = point.depth_m if not isinstance(point, Outcome) else None
        out[names[o.marker_id]] = ObstacleMeasurement(clipped, radius, float(obs.z_min_m), z_centre)
    return out


def target_measurement(result: PerceptionResult) -> PointMeasurement | None:
    """The core's target input (None unless the target marker was measured with depth)."""
    obs = result.target.observation
    if obs is None:
        return None
    return PointMeasurement(np.asarray(obs.y_px, dtype=float), float(obs.depth_m))


def bench_sim(
    n_frames: int = 300,
    scene: str = "paper",
    start: str | Sequence[float] = "start",
    config: str | Path | None = None,
    y_d_px: Sequence[float] = Y_D_PX,
) -> dict[str, Any]:
    """Run ``n_frames`` frames of the simulated closed loop (see the module doc); the report.

    ``start`` is a name of :data:`START_POSES` or six joint angles [rad].
    """
    cfg = load_config(config)
    spec = load_scene(scene)
    model = build_model(spec)
    model.opt.timestep = 1.0 / PHYSICS_HZ
    sim = Simulation(spec, model)
    q_start = START_POSES[start] if isinstance(start, str) else tuple(float(x) for x in start)
    sim.reset(q_start)
    q0 = sim.q
    core = ControlCore(cfg)
    perception = Perception(spec.object.marker.marker_id, spec.place.marker.marker_id, spec.obstacle_ids)
    size_px = (spec.camera.width_px, spec.camera.height_px)
    names = {o.marker.marker_id: o.name for o in spec.obstacles}
    frame_dt = 1.0 / CAMERA_HZ
    y_d = np.asarray(y_d_px, dtype=float)
    stages = ("physics", "render", "perception", "control", "frame")
    times: dict[str, list[float]] = {k: [] for k in stages}  # wall clock [s]
    cpu: dict[str, list[float]] = {k: [] for k in stages}  # process CPU time (GL threads too) [s]
    visible: list[int] = []
    refused = failed = servo_frames = target_frames = 0
    with RgbdRenderer.for_scene(model, spec) as renderer:
        renderer.render(sim.data)  # GL warm-up, not timed
        t_sim0 = sim.time_s
        wall0 = time.perf_counter()
        for k in range(1, n_frames + 1):
            c0, t0 = time.process_time(), time.perf_counter()
            # physics up to the frame's time: 500 Hz steps, 16 or 17 per 30 Hz frame
            n_steps = max(0, math.floor((t_sim0 + k * frame_dt - sim.time_s) / sim.dt + 1e-9))
            if n_steps:
                sim.step(n_steps * sim.dt)
            c1, t1 = time.process_time(), time.perf_counter()
            frame = renderer.render(sim.data)
            c2, t2 = time.process_time(), time.perf_counter()
            result = perception(frame)
            obstacles = obstacle_measurements(frame, result, names, size_px)
            c3, t3 = time.process_time(), time.perf_counter()
            target = target_measurement(result)
            t = sim.time_s - t_sim0
            excite = t < cfg.loop.excitation_s
            servo = not excite and target is not None
            q = sim.q
            try:
                step = core.step(
                    q, frame_dt, target, obstacles,
                    y_d_px=y_d if servo else None,
                    u_reference=(
                        excitation_command(t, q, q0, cfg.loop.excitation_amplitude_rad, cfg.loop.excitation_s)
                        if excite else None
                    ),
                    phase="excite" if excite else "servo",
                )
                u = step.u if step.ok else np.zeros(6)
                failed += not step.ok
            except VscbfError:  # a refused measurement: fail closed
                u = np.zeros(6)
                refused += 1
            sim.speedj(u)
            c4, t4 = time.process_time(), time.perf_counter()
            for key, dt, dc in (("physics", t1 - t0, c1 - c0), ("render", t2 - t1, c2 - c1),
                                ("perception", t3 - t2, c3 - c2), ("control", t4 - t3, c4 - c3),
                                ("frame", t4 - t0, c4 - c0)):
                times[key].append(dt)
                cpu[key].append(dc)
            visible.append(len(obstacles))
            servo_frames += servo
            target_frames += target is not None
        wall = time.perf_counter() - wall0
        simulated = sim.time_s - t_sim0

    def ms(key: str, p: float = 50.0) -> float:
        return float(np.percentile(times[key], p) * 1e3)

    frame_s, render_s = np.array(times["frame"]), np.array(times["render"])
    return {
        "realtime_factor": simulated / wall,
        "render_ms": ms("render"),
        "perception_ms": ms("perception"),
        "control_ms": ms("control"),
        "physics_ms": ms("physics"),
        "frame_ms": ms("frame"),
        "beyond_render_ms": float(np.median(frame_s - render_s) * 1e3),
        "beyond_render_fraction": float(np.median((frame_s - render_s) / frame_s)),
        # process CPU time per stage: less sensitive to other load on a shared machine
        **{f"{k}_cpu_ms": float(np.median(cpu[k]) * 1e3) for k in stages},
        "render_p90_ms": ms("render", 90),
        "perception_p90_ms": ms("perception", 90),
        "control_p90_ms": ms("control", 90),
        "frames": n_frames,
        "resolution": f"{size_px[0]}x{size_px[1]}",
        "physics_hz": PHYSICS_HZ,
        "camera_hz": CAMERA_HZ,
        "simulated_s": simulated,
        "wall_s": wall,
        "start": start if isinstance(start, str) else [float(x) for x in start],
        "obstacles_visible_mean": float(np.mean(visible)),
        "frames_with_target": target_frames,
        "servo_frames": servo_frames,
        "failed_steps": failed,
        "refused_steps": refused,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }


def bench_render(n_frames: int = 100, scene: str = "paper") -> dict[str, float]:
    """Median and 90th-percentile times [ms] of colour+depth rendering and of perception.

    The arm moves with a slow joint velocity so that every frame differs.
    """
    spec = load_scene(scene)
    model = build_model(spec)
    sim = Simulation(spec, model)
    perception = Perception(spec.object.marker.marker_id, spec.place.marker.marker_id, spec.obstacle_ids)
    render_ms, perception_ms = [], []
    sim.speedj([0.05, 0.0, 0.0, 0.0, 0.0, 0.05])
    with RgbdRenderer.for_scene(model, spec) as renderer:
        renderer.render(sim.data)  # warm-up
        for _ in range(n_frames):
            sim.step(1.0 / 30.0)
            t0 = time.perf_counter()
            frame = renderer.render(sim.data)
            t1 = time.perf_counter()
            perception(frame)
            t2 = time.perf_counter()
            render_ms.append(1e3 * (t1 - t0))
            perception_ms.append(1e3 * (t2 - t1))
    return {
        "frames": float(n_frames),
        "render_median_ms": float(np.median(render_ms)),
        "render_p90_ms": float(np.percentile(render_ms, 90)),
        "perception_median_ms": float(np.median(perception_ms)),
        "perception_p90_ms": float(np.percentile(perception_ms, 90)),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """``bench sim``: run :func:`bench_sim` and print its report as one JSON object."""
    parser = argparse.ArgumentParser(prog="vscbf bench sim", description=bench_sim.__doc__)
    parser.add_argument("--frames", type=int, default=300, help="camera frames to run (30 per second)")
    parser.add_argument("--scene", default="paper", help="scene name or TOML file")
    parser.add_argument(
        "--start", default="start",
        help=f"start pose: {', '.join(START_POSES)} or six comma-separated joint angles [rad]",
    )
    parser.add_argument("--config", type=Path, default=None, help="control core configuration (TOML)")
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error("--frames must be >= 1")
    start: str | list[float] = args.start
    if args.start not in START_POSES:
        try:
            start = [float(x) for x in args.start.split(",")]
        except ValueError:
            parser.error(f"--start: not a pose name or six numbers: {args.start!r}")
        if len(start) != 6:
            parser.error("--start needs six joint angles")
    print(json.dumps(bench_sim(args.frames, args.scene, start, args.config)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
