"""A service in mock-robot mode for tests: the mock UR3 server, the RTDE client, the MuJoCo camera.

The mock robot runs in this process (its real-time thread, its RTDE, secondary and
dashboard servers on free ports of 127.0.0.1), so that a test can inject faults into it
and time what reaches it; the service talks to it over RTDE exactly as to a real UR.
:class:`FaultyCamera` wraps the camera to stop frames, blank the markers or invalidate
depth on demand. :class:`StopLog` records, with the host's monotonic clock, every stop
command that reaches the mock (RTDE speed stop / stopj, a stop program on the
secondary interface).
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from service_process import free_port

from drivers.camera.source import CameraSource
from drivers.rtde.client import RTDEClient
from drivers.rtde.control_script import Command, RegisterMap
from vscbf_service.config import VscbfConfig, config_dir, load_config
from vscbf_service.errors import CameraError
from vscbf_service.frame import Frame

os.environ.setdefault("MUJOCO_GL", "egl")

__all__ = ["FaultyCamera", "Harness", "StopLog", "free_port", "harness_config"]


class FaultyCamera(CameraSource):
    """``inner`` with faults a test switches on: ``freeze``, ``blank``, ``nan_depth_over``, ``shift_px``."""

    def __init__(self, inner: CameraSource):
        super().__init__()
        self.inner = inner
        self.name = f"faulty({inner.name})"
        self.freeze = threading.Event()
        self.blank = False
        #: marker id whose surroundings get NaN depth
        self.nan_depth_over: int | None = None
        #: the whole view shifted this many pixels to the right (the camera turned on its mount)
        self.shift_px = 0
        #: when each fault first took effect (host monotonic [s])
        self.fault_s: dict[str, float] = {}
        self.last_frame_s = float("nan")
        tags = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        self._dictionary = cv2.aruco.ArucoDetector(tags)

    def warm_up(self) -> None:
        self.inner.warm_up()

    def _open(self) -> None:
        self.inner.open()

    def _start(self) -> None:
        self.inner.start()

    def _stop(self) -> None:
        self.inner.stop()

    def _close(self) -> None:
        self.inner.close()

    def _read(self, timeout_s: float) -> Frame:
        if self.freeze.is_set():
            self.fault_s.setdefault("freeze", time.monotonic())
            deadline = time.monotonic() + timeout_s
            while self.freeze.is_set():
                if time.monotonic() > deadline:
                    raise CameraError(f"no frame within {timeout_s:g} s (frozen by the test)")
                time.sleep(0.005)
        frame = self.inner.read(timeout_s)
        if self.blank:
            frame = dataclasses.replace(frame, color=np.full_like(frame.color, 128))
            self.fault_s.setdefault("blank", time.monotonic())
        if self.nan_depth_over is not None:
            frame = self._nan_depth(frame, self.nan_depth_over)
        if self.shift_px:
            frame = dataclasses.replace(
                frame, color=np.roll(np.asarray(frame.color), self.shift_px, axis=1),
                depth_m=np.roll(np.asarray(frame.depth_m), self.shift_px, axis=1),
            )
            self.fault_s.setdefault("shift", time.monotonic())
        self.last_frame_s = time.monotonic()
        return frame

    def _nan_depth(self, frame: Frame, marker_id: int) -> Frame:
        grey = cv2.cvtColor(np.asarray(frame.color), cv2.COLOR_RGB2GRAY)
        corners, ids, _ = self._dictionary.detectMarkers(grey)
        if ids is None:
            return frame
        for c, i in zip(corners, ids.reshape(-1), strict=True):
            if int(i) != marker_id:
                continue
            pts = c.reshape(4, 2)
            centre = pts.mean(axis=0)
            # the whole obstacle: through the tilted camera its side extends well below its marker
            half = 8.0 * float(np.max(np.abs(pts - centre)))
            h, w = frame.depth_m.shape
            u0, u1 = int(max(centre[0] - half, 0)), int(min(centre[0] + half, w))
            v0, v1 = int(max(centre[1] - half, 0)), int(min(centre[1] + half, h))
            depth = np.array(frame.depth_m, copy=True)
            depth[v0:v1, u0:u1] = np.nan
            self.fault_s.setdefault("nan_depth", time.monotonic())
            return dataclasses.replace(frame, depth_m=depth)
        return frame


class StopLog:
    """Times (host monotonic [s]) of the stop commands that reach the mock controller."""

    def __init__(self, mock: Any, registers: RegisterMap):
        self.times: list[tuple[float, str]] = []
        controller = mock.controller
        key = f"input_int_register_{registers.command}"
        write_inputs, load_program = controller.write_inputs, controller.load_program

        def logged_write(values: Any) -> None:
            code = values.get(key)
            if code in (Command.SPEED_STOP, Command.STOPJ):
                self.times.append((time.monotonic(), Command(code).name))
            write_inputs(values)

        def logged_load(text: str, source: str) -> bool:
            if "stopj(" in text and "def vscbf_stop" in text:
                self.times.append((time.monotonic(), "stop_program"))
            return bool(load_program(text, source))

        controller.write_inputs = logged_write
        controller.load_program = logged_load

    def first_after(self, t_s: float) -> tuple[float, str] | None:
        return next(((t, k) for t, k in self.times if t >= t_s), None)


#: the loop's SCHED_FIFO priority in the harness, as on the robot PC (config/ur3-d435i.toml
#: has 80): the fault tests judge "stop sent within one robot period of detection" on a
#: loop that other processes cannot preempt. Where the process may not (no CAP_SYS_NICE,
#: no RLIMIT_RTPRIO) the service says so in an event and runs at normal priority.
HARNESS_REALTIME_PRIORITY = 10


def harness_config(mock: Any, tmp: Path, **service: Any) -> VscbfConfig:
    service.setdefault("realtime_priority", HARNESS_REALTIME_PRIORITY)
    cfg = load_config(config_dir() / "sim.toml")
    return dataclasses.replace(
        cfg,
        rtde=dataclasses.replace(
            cfg.rtde, rtde_port=mock.rtde_port, secondary_port=mock.secondary_port,
            dashboard_port=mock.dashboard_port,
        ),
        service=dataclasses.replace(cfg.service, start_mock_robot=False, run_dir=str(tmp), **service),
    )


class Harness:
    """The mock robot in this process and a :class:`Service` on a thread (its status: :attr:`status`)."""

    def __init__(self, tmp: Path, *, backend: str = "kinematic", cb3: bool = False, **service: Any):
        from sim.camera_source import MujocoSource
        from sim.mock_robot.server import MockRobot, MockRobotConfig
        from sim.scene import load_scene
        from vscbf_service.runtime.service import Service

        scene = load_scene("paper")
        if backend == "kinematic":
            from sim.mock_robot.kinematic import KinematicBackend

            def factory() -> Any:
                return KinematicBackend(q0_rad=scene.robot.start_q_rad)
        else:
            from sim.mock_robot.mujoco_backend import MuJoCoBackend

            def factory() -> Any:
                return MuJoCoBackend(scene)
        self.mock = MockRobot(
            MockRobotConfig(rtde_port=0, secondary_port=0, realtime_port=0, dashboard_port=0,
                            start_running=True, cb3=cb3),
            factory,
        ).start()
        self.cfg = harness_config(self.mock, tmp, **service)
        self.stops = StopLog(self.mock, RegisterMap(self.cfg.rtde.register_base))
        self.robot = RTDEClient.from_config(self.cfg)
        self.camera = FaultyCamera(MujocoSource(scene, robot=self.robot,
                                                gripper=lambda: self.robot.gripper_closed))
        self.run_dir = tmp / "run"
        self.service = Service(
            self.cfg, self.camera, self.robot, self.run_dir, once=True, pace_hz=self.cfg.loop.rate_hz,
            obstacle_names={o.marker.marker_id: o.name for o in scene.obstacles},
            marker_ids=(scene.object.marker.marker_id, scene.place.marker.marker_id, scene.obstacle_ids),
        )
        self.status: int | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="service-under-test", daemon=True)

    def start(self) -> Harness:
        self.service.camera_thread.start()
        assert self.service.camera_thread.wait_ready(60.0), self.service.slot.error
        self.robot.connect()
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            self.status = self.service.run()
        except BaseException as error:  # surfaced by join()
            self.error = error

    def wait_for(self, predicate: Any, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return
            if not self._thread.is_alive():
                raise AssertionError(f"the service ended ({self.status}, {self.error}) before: {what}")
            time.sleep(0.01)
        raise AssertionError(f"timed out after {timeout_s} s waiting for: {what}")

    def join(self, timeout_s: float = 20.0) -> int | None:
        self._thread.join(timeout_s)
        assert not self._thread.is_alive(), "the service did not end"
        if self.error is not None:
            raise self.error
        return self.status

    def close(self) -> None:
        if self._thread.is_alive():
            self.service.request_stop("test teardown")
            self._thread.join(20.0)
        self.robot.close()
        self.camera.close()
        self.mock.stop()

    def events(self) -> list[dict[str, Any]]:
        import json

        path = self.run_dir / "events.jsonl"
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
