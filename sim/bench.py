"""A small benchmark of the simulated camera: rendering and perception per frame."""

from __future__ import annotations

import time

import numpy as np

from sim.render import RgbdRenderer
from sim.scene import Simulation, build_model, load_scene
from vscbf_service.perception import Perception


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
