"""The URSim-like mock robot: a controller, its backend, and its four servers.

:class:`MockRobot` ticks the controller at its motion rate (500 Hz, 125 Hz in CB3
mode), either in real time on its own thread or, in lockstep mode, only when
:meth:`MockRobot.step` is called (as fast as the caller likes, for tests). After
every tick the RTDE server streams whatever is due.

The backend comes from ``backend_factory``: :class:`KinematicBackend` by default (light,
for tests), or the scene's UR3 in MuJoCo::

    MockRobot(config, lambda: MuJoCoBackend(load_scene("paper")))

(``sim.mock_robot.mujoco_backend``; the command line's default).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType

from sim.mock_robot.backend import RobotBackend
from sim.mock_robot.controller import MockController, Snapshot
from sim.mock_robot.dashboard import DashboardServer
from sim.mock_robot.kinematic import KinematicBackend
from sim.mock_robot.rtde_server import RTDEServer
from sim.mock_robot.secondary_server import ScriptServer

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MockRobotConfig:
    """Where the mock listens and how it runs.

    Ports of 0 pick free ports (read them back from :class:`MockRobot`); ``None``
    disables that server. ``cb3`` runs the CB3 personality (125 Hz, software 3.15).
    ``lockstep`` ticks only on :meth:`MockRobot.step`. ``start_running`` starts
    powered on with brakes released.
    """

    host: str = "127.0.0.1"
    rtde_port: int | None = 30004
    secondary_port: int | None = 30002
    realtime_port: int | None = 30003
    dashboard_port: int | None = 29999
    cb3: bool = False
    lockstep: bool = False
    start_running: bool = False


class MockRobot:
    """A mock UR controller serving RTDE, the script interfaces and the dashboard."""

    def __init__(
        self,
        config: MockRobotConfig | None = None,
        backend_factory: Callable[[], RobotBackend] = KinematicBackend,
    ):
        self.config = config if config is not None else MockRobotConfig()
        cfg = self.config
        self.backend = backend_factory()
        self.controller = MockController(self.backend, cb3=cfg.cb3, start_running=cfg.start_running)
        self.rtde = (
            RTDEServer(self.controller, cfg.host, cfg.rtde_port) if cfg.rtde_port is not None else None
        )
        self.secondary = (
            ScriptServer(self.controller, cfg.host, cfg.secondary_port)
            if cfg.secondary_port is not None
            else None
        )
        self.realtime = (
            ScriptServer(self.controller, cfg.host, cfg.realtime_port)
            if cfg.realtime_port is not None
            else None
        )
        if self.realtime is not None:
            self.realtime.name = "realtime"
        self.dashboard = (
            DashboardServer(self.controller, cfg.host, cfg.dashboard_port)
            if cfg.dashboard_port is not None
            else None
        )
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.late_ticks = 0
        #: how late each real-time tick started after its due time, the recent ones [s]
        self.tick_lateness_s: deque[float] = deque(maxlen=200_000)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> MockRobot:
        """Bind every server and, unless lockstep, start the real-time loop."""
        for server in self._servers():
            server.start()
        if not self.config.lockstep:
            self._thread = threading.Thread(target=self._run, name="mock-robot-loop", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and every server."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for server in self._servers():
            server.stop()

    def __enter__(self) -> MockRobot:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def _servers(self) -> list[RTDEServer | ScriptServer | DashboardServer]:
        return [s for s in (self.rtde, self.secondary, self.realtime, self.dashboard) if s is not None]

    # ------------------------------------------------------------------ ports

    @property
    def rtde_port(self) -> int:
        """The bound RTDE port."""
        assert self.rtde is not None
        return self.rtde.port

    @property
    def secondary_port(self) -> int:
        """The bound secondary-interface port."""
        assert self.secondary is not None
        return self.secondary.port

    @property
    def realtime_port(self) -> int:
        """The bound real-time-interface port."""
        assert self.realtime is not None
        return self.realtime.port

    @property
    def dashboard_port(self) -> int:
        """The bound dashboard port."""
        assert self.dashboard is not None
        return self.dashboard.port

    # ------------------------------------------------------------------ ticking

    def step(self, n: int = 1) -> Snapshot:
        """Advance ``n`` ticks now (lockstep mode); return the last snapshot."""
        if not self.config.lockstep:
            raise RuntimeError("step() is for lockstep mode; the real-time loop is ticking")
        snapshot = self._tick()
        for _ in range(n - 1):
            snapshot = self._tick()
        return snapshot

    def _tick(self) -> Snapshot:
        snapshot = self.controller.tick()
        if self.rtde is not None:
            self.rtde.publish(snapshot)
        return snapshot

    def _run(self) -> None:
        period = self.controller.period_s
        next_s = time.perf_counter()
        while not self._stop.is_set():
            self.tick_lateness_s.append(max(0.0, time.perf_counter() - next_s))
            try:
                self._tick()
            except Exception:
                # the motion loop must not die: log, halt the arm, keep serving
                _log.exception("mock robot tick failed; halting the arm")
                self.backend.halt()
            next_s += period
            delay = next_s - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.05:
                # more than 50 ms behind: do not try to catch up in a burst
                self.late_ticks += 1
                _log.warning("mock robot loop %.1f ms late; resynchronising", -delay * 1e3)
                next_s = time.perf_counter()
