"""``vscbf bench service``: the service loop's latency and the camera rate it sustains.

The workload is the real one: the frames of a closed-loop run of the paper's task (the
rendered simulation, ``sim.closed_loop.ClosedLoop``), taken from the grasp servo with
obstacle_a in view, so that perception finds the markers, both estimators update and
the safety filter solves a QP whose constraint is active (:data:`BENCH_PHASE`: the place
servo until issue 13; with the camera tilted towards the gripper the carried object hides
the place marker). y_ξ is the value the closed loop measured from the gripper's fiducial,
given to the service. These frames, with the joint
angles they were rendered at, are replayed into the *whole* service (camera thread and
frame slot, perception, task sequencer in that servo phase, control core, speedj over
RTDE to the mock robot in its own process, Zenoh telemetry, the run record) at a given
camera rate. Rendering is done beforehand: a real camera renders nothing in the
service's process.

Measured:

- ``latency_p50_ms``, ``latency_p99_ms``: from a frame's arrival in the frame slot to
  its speedj having left the process (the socket send returned), at ``rate_hz`` (30);
- ``max_rate_hz``: the highest camera rate of ``rates_hz`` at which the loop took every
  frame (no frame overwritten in the slot before the loop took it) over ``seconds``;
- per rate: frames offered and dropped, cycle-time percentiles, and whether the filter
  had active constraints (``active_fraction``).

Frames replayed do not follow the commands (open loop in the images); the loop's work
per frame is that of the closed loop the frames came from.
"""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np

from drivers.camera.source import CameraSource
from vscbf_service.config import VscbfConfig, config_dir, load_config
from vscbf_service.frame import Frame

DEFAULT_RATES_HZ = (30.0, 60.0, 90.0, 120.0, 150.0, 200.0, 250.0)
#: the task phase whose frames are replayed
BENCH_PHASE = "servo_grasp"


class FrameBank(CameraSource):
    """Replays ``frames`` (with their joint angles) in a loop; the reader paces it."""

    name = "frame-bank"

    def __init__(self, frames: list[tuple[Frame, tuple[float, ...]]]):
        super().__init__()
        if not frames:
            raise ValueError("an empty frame bank")
        self._bank = frames
        self._i = 0
        self._number = 0

    def _open(self) -> None:
        pass

    def _start(self) -> None:
        self._i = 0

    def _read(self, timeout_s: float) -> Frame:
        frame, q = self._bank[self._i % len(self._bank)]
        self._i += 1
        self._number += 1
        self._joints = q
        now = time.monotonic()
        return dataclasses.replace(frame, host_timestamp_s=now, device_timestamp_s=now,
                                   frame_number=self._number)


def record_bank(
    cfg: VscbfConfig, n_frames: int = 120
) -> tuple[list[tuple[Frame, tuple[float, ...]]], tuple[float, float]]:
    """The frames of :data:`BENCH_PHASE` of a rendered closed-loop run and their joint angles; y_ξ [px]."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import dataclasses as dc

    from sim.closed_loop import ClosedLoop, ExperimentSettings
    from sim.scene import load_scene
    from vscbf_service.task.sequencer import TaskSequencer

    spec = load_scene("paper")
    settings = ExperimentSettings()
    loop = ClosedLoop(cfg, spec, settings=settings)
    task = TaskSequencer(dc.replace(cfg, task=settings), loop.kin, loop.size_px)
    task.features = loop.features
    bank: list[tuple[Frame, tuple[float, ...]]] = []
    try:
        y_xi = loop.calibrate_end_effector().y_px
        assert y_xi is not None
        while task.phase != BENCH_PHASE and not task.finished and loop.sim.time_s < 120.0:
            loop.cycle("", plan_with=task)
        if task.phase != BENCH_PHASE:
            why = task.failure or task.phase
            raise RuntimeError(f"the closed loop did not reach {BENCH_PHASE} ({why})")
        while len(bank) < n_frames and task.phase == BENCH_PHASE:  # its first seconds: filter at work
            q = tuple(float(v) for v in loop.q)
            loop.cycle("", plan_with=task)
            assert loop.last_frame is not None
            bank.append((loop.last_frame, q))
    finally:
        loop.close()
    return bank, (float(y_xi[0]), float(y_xi[1]))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run_at(cfg: VscbfConfig, bank: list[tuple[Frame, tuple[float, ...]]], rate_hz: float, seconds: float,
            run_dir: Path, y_xi_px: tuple[float, float]) -> dict[str, Any]:
    from drivers.rtde.client import RTDEClient
    from sim.scene import load_scene
    from vscbf_service.runtime.service import Service
    from vscbf_service.telemetry import TelemetryPublisher

    spec = load_scene("paper")
    cfg = dataclasses.replace(
        cfg,
        loop=dataclasses.replace(cfg.loop, rate_hz=rate_hz),
        task=dataclasses.replace(cfg.task, goal_px=1e-9),  # the servo never ends
        # y_ξ given (the closed loop measured it; the replayed frames need not start still)
        camera=dataclasses.replace(cfg.camera, end_effector_fiducial_id=-1, end_effector_px=y_xi_px),
        rtde=dataclasses.replace(cfg.rtde, speedj_time_s=max(cfg.rtde.speedj_time_s, 1.0 / rate_hz)),
        service=dataclasses.replace(
            cfg.service, frame_timeout_s=max(cfg.service.frame_timeout_s, 2.5 / rate_hz)
        ),
    )
    robot = RTDEClient.from_config(cfg)
    telemetry = TelemetryPublisher(cfg.telemetry).start()
    service = Service(
        cfg, FrameBank(bank), robot, run_dir, telemetry=telemetry, pace_hz=rate_hz,
        obstacle_names={o.marker.marker_id: o.name for o in spec.obstacles},
        marker_ids=(spec.object.marker.marker_id, spec.place.marker.marker_id, spec.obstacle_ids),
    )
    # the place servo of the task, as in the frames
    service.task.start_at(BENCH_PHASE, 0.0, "benchmark")
    active = []
    publish = telemetry.publish_state

    def counting(step: Any, extra: Any) -> bool:
        active.append(any(c.active for c in step.constraints))
        return publish(step, extra)

    telemetry.publish_state = counting  # type: ignore[method-assign]
    try:
        service.camera_thread.start()
        service.camera_thread.wait_ready(30.0)
        robot.connect()
        import threading

        dropped_at_stop: list[int] = []

        def stop() -> None:
            dropped_at_stop.append(service.slot.dropped)
            service.request_stop("benchmark over")

        timer = threading.Timer(seconds, stop)
        timer.start()
        service.run()
        timer.cancel()
    finally:
        robot.close()
        telemetry.close()
    st = service.stats
    lat = np.array(st.latencies_s[5:]) * 1e3  # the first cycles warm the caches up
    comp = np.array(st.compute_s[5:]) * 1e3
    return {
        "rate_hz": rate_hz,
        "frames": service.slot.received,
        "cycles": st.cycles,
        "dropped": dropped_at_stop[0] if dropped_at_stop else service.slot.dropped,
        "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else math.nan,
        "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else math.nan,
        "latency_samples": int(lat.size),
        "cycle_p50_ms": float(np.percentile(comp, 50)) if comp.size else math.nan,
        "cycle_p99_ms": float(np.percentile(comp, 99)) if comp.size else math.nan,
        "active_fraction": float(np.mean(active)) if active else 0.0,
        "faults": dict(st.faults),
        "min_h": st.min_h,
    }


def bench_service(
    cfg: VscbfConfig | None = None, *, rate_hz: float = 30.0, seconds: float = 6.0,
    rates_hz: tuple[float, ...] = DEFAULT_RATES_HZ, latency_seconds: float = 20.0,
    compare_marker_search: bool = False,
) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); the JSON-ready result.

    The run at ``rate_hz`` lasts ``latency_seconds`` (20 s at 30 Hz: about 600 cycles,
    so that p99 is not one cycle's time), the others of the sweep ``seconds`` each.
    With ``compare_marker_search`` the latency is measured again, right after, with the
    other ``service.marker_search`` (``marker_search_comparison``).
    """
    cfg = cfg if cfg is not None else load_config(config_dir() / "sim.toml")
    t0 = time.perf_counter()
    bank, y_xi = record_bank(cfg)
    record_s = time.perf_counter() - t0
    ports = {"rtde": _free_port(), "secondary": _free_port(), "dashboard": _free_port()}
    cfg = dataclasses.replace(
        cfg,
        rtde=dataclasses.replace(cfg.rtde, rtde_port=ports["rtde"], secondary_port=ports["secondary"],
                                 dashboard_port=ports["dashboard"]),
        telemetry=dataclasses.replace(cfg.telemetry, robot=f"bench{os.getpid()}",
                                      listen=(f"tcp/127.0.0.1:{_free_port()}",)),
        service=dataclasses.replace(cfg.service, log_format="text"),
    )
    from vscbf_service.runtime.run_cli import launch_mock_robot

    mock = launch_mock_robot(cfg, "kinematic", "paper", 30.0, quiet=True)
    runs = []
    comparison: dict[str, dict[str, Any]] = {}
    try:
        with tempfile.TemporaryDirectory(prefix="vscbf-bench-") as tmp:
            for r in sorted({rate_hz, *rates_hz}):
                length_s = latency_seconds if r == rate_hz else seconds
                runs.append(_run_at(cfg, bank, r, length_s, Path(tmp) / f"rate-{r:g}", y_xi))
                if r > rate_hz and runs[-1]["dropped"] > 0 and r >= 90.0:
                    break  # the first rate that drops ends the sweep
            if compare_marker_search:
                other: Literal["background", "inline"] = (
                    "inline" if cfg.service.marker_search == "background" else "background")
                ocfg = dataclasses.replace(cfg, service=dataclasses.replace(cfg.service, marker_search=other))
                comparison = {cfg.service.marker_search: next(x for x in runs if x["rate_hz"] == rate_hz),
                              other: _run_at(ocfg, bank, rate_hz, latency_seconds, Path(tmp) / other, y_xi)}
    finally:
        mock.terminate()
        try:
            mock.wait(5)
        except subprocess.TimeoutExpired:
            mock.kill()
    at = next(x for x in runs if x["rate_hz"] == rate_hz)
    sustained = [x["rate_hz"] for x in runs if x["dropped"] == 0]
    return {
        "latency_p50_ms": at["latency_p50_ms"],
        "latency_p99_ms": at["latency_p99_ms"],
        "rate_hz": rate_hz,
        "max_rate_hz": max(sustained) if sustained else 0.0,
        "goal_latency_p99_ms": 5.0,
        "goal_max_rate_hz": 90.0,
        "latency_samples": at["latency_samples"],
        "latency_seconds": latency_seconds,
        "seconds_per_rate": seconds,
        "bank_frames": len(bank),
        "bank_record_s": record_s,
        "runs": runs,
        "marker_search": cfg.service.marker_search,
        **({"marker_search_comparison": {
            mode: {k: x[k] for k in ("latency_p50_ms", "latency_p99_ms", "cycle_p50_ms", "cycle_p99_ms",
                                     "latency_samples", "dropped")}
            for mode, x in comparison.items()}} if comparison else {}),
    }
