"""Command line of the mock robot: ``vscbf mock-robot`` / ``vscbf-mock-robot``.

:func:`register` adds the ``mock-robot`` subcommand to the project's ``vscbf``
parser; :func:`main` is the ``vscbf-mock-robot`` console script. Both run
:func:`run`.

Backends: ``mujoco`` (default) is the scene's UR3 and gripper in MuJoCo
(``--scene``, default ``paper``); ``kinematic`` integrates the joint speeds, without
physics or gripper.

Lockstep from the command line: nothing drives :meth:`MockRobot.step` from outside,
so the loop steps only while at least one RTDE client is synchronised (started), and
then as fast as it can, on one core; with no client it idles. Its controller clock
then runs ahead of the wall clock, and the control program's watchdog counts
controller time: a client that writes at wall-clock rate sees its program stopped by
the watchdog. Lockstep is for in-process tests and for read-only stress of the
stream; run in real time (the default) for a client that commands the arm.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING, Any

from vscbf_service.errors import VscbfError

if TYPE_CHECKING:  # imported when run, not when the parser is built
    from sim.mock_robot.backend import RobotBackend
    from sim.mock_robot.server import MockRobot, MockRobotConfig

PROG = "vscbf-mock-robot"
DESCRIPTION = "A URSim-like mock UR3: RTDE, secondary/real-time script ports, dashboard."
BACKENDS = ("mujoco", "kinematic")
#: ticks per lockstep batch from the command line (0.1 s at 500 Hz)
_LOCKSTEP_BATCH = 50
#: how often an idle lockstep loop looks for a client [s]
_LOCKSTEP_IDLE_POLL_S = 0.02
_log = logging.getLogger("vscbf.mock_robot")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the mock robot's options to ``parser``."""
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument("--rtde-port", type=int, default=30004)
    parser.add_argument("--secondary-port", type=int, default=30002)
    parser.add_argument("--realtime-port", type=int, default=30003)
    parser.add_argument("--dashboard-port", type=int, default=29999)
    parser.add_argument("--cb3", action="store_true", help="CB3 controller: 125 Hz, software 3.15")
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="mujoco",
        help="mujoco: the scene's UR3 and gripper in MuJoCo (default); kinematic: integrated joint speeds",
    )
    parser.add_argument(
        "--scene",
        default=None,
        help="scene of the mujoco backend (default paper), or the start pose of the kinematic one:"
        " a bundled name or a .toml path",
    )
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="tick only when stepped (in-process use); from the command line the loop then"
        " steps flat out (one core) while an RTDE client streams, and idles otherwise",
    )
    parser.add_argument(
        "--start-running",
        action="store_true",
        help="start powered on with brakes released (default: powered off, as URSim)",
    )
    parser.add_argument(
        "--stats-file",
        default=None,
        help="at exit, write the loop's timing (how late ticks started) and the URScript"
        " interpreter's cost per step as JSON to this file",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")


def build_parser() -> argparse.ArgumentParser:
    """Build the stand-alone argument parser of ``vscbf-mock-robot``."""
    parser = argparse.ArgumentParser(prog=PROG, description=DESCRIPTION)
    add_arguments(parser)
    return parser


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``mock-robot`` subcommand to a ``vscbf`` parser's subparsers.

    The subcommand sets ``func``: the project CLI calls ``args.func(args)``, which
    returns the exit status.
    """
    parser = subparsers.add_parser("mock-robot", help="a URSim-like mock UR3", description=DESCRIPTION)
    add_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def config_from_args(args: argparse.Namespace) -> MockRobotConfig:
    """Turn parsed arguments into a :class:`MockRobotConfig`."""
    from sim.mock_robot.server import MockRobotConfig

    return MockRobotConfig(
        host=args.host,
        rtde_port=args.rtde_port,
        secondary_port=args.secondary_port,
        realtime_port=args.realtime_port,
        dashboard_port=args.dashboard_port,
        cb3=args.cb3,
        lockstep=args.lockstep,
        start_running=args.start_running,
    )


def backend_factory(args: argparse.Namespace) -> Callable[[], RobotBackend]:
    """Return what builds the backend that the arguments ask for.

    The scene is loaded here, so that a bad scene fails before any port is bound
    (raises :class:`~vscbf_service.errors.ConfigError`).
    """
    if args.backend == "kinematic":
        from sim.mock_robot.kinematic import KinematicBackend

        if args.scene is None:
            return KinematicBackend
        from sim.scene import load_scene

        start = load_scene(args.scene).robot.start_q_rad  # no physics: only the scene's start pose
        return lambda: KinematicBackend(q0_rad=start)
    from sim.mock_robot.mujoco_backend import MuJoCoBackend
    from sim.scene import build_model, load_scene

    spec = load_scene(args.scene if args.scene is not None else "paper")
    model = build_model(spec)
    return lambda: MuJoCoBackend(spec, model=model)


def run(args: argparse.Namespace) -> int:
    """Run the mock robot until SIGINT or SIGTERM; return the exit status."""
    from sim.mock_robot.server import MockRobot

    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        robot = MockRobot(config_from_args(args), backend_factory(args))
    except VscbfError as error:
        _log.error("cannot build the mock robot: %s", error)
        return 2
    try:
        robot.start()
    except OSError as error:
        robot.stop()  # the servers that did bind
        _log.error("cannot start the mock robot: %s", error)
        return 1
    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, _on_signal)
    _log.info(
        "mock UR3 (%s, %s backend, %g Hz%s) on %s: RTDE %d, secondary %d, real-time %d, dashboard %d",
        "CB3" if args.cb3 else "e-Series",
        args.backend,
        robot.controller.version.max_frequency_hz,
        ", lockstep" if args.lockstep else "",
        args.host,
        robot.rtde_port,
        robot.secondary_port,
        robot.realtime_port,
        robot.dashboard_port,
    )
    try:
        if args.lockstep:
            _run_lockstep(robot, stop)
        else:
            while not stop.is_set():
                stop.wait(0.5)
    finally:
        robot.stop()
        for sig, handler in previous.items():  # an embedding process keeps its own
            signal.signal(sig, handler)
        if getattr(args, "stats_file", None):
            write_stats(robot, args.stats_file)
    return 0


def write_stats(robot: MockRobot, path: str) -> None:
    """Write the loop's timing and the interpreter's step costs as JSON to ``path``.

    ``tick_lateness_ms``: how late each real-time tick started after its due time;
    ``urscript_step_us``: the cost of each controller step of a running program (its
    threads and the motion they command, not the physics), as CPU time of the loop's
    thread [µs], and ``urscript_step_wall_us`` its wall time (preemption included);
    percentiles of each.
    """
    import numpy as np

    def percentiles(values: list[float], scale: float) -> dict[str, float | int | None]:
        if not values:
            return {"n": 0, "p50": None, "p99": None, "max": None}
        a = np.asarray(values) * scale
        return {"n": len(values), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max())}

    stats = {
        "ticks": robot.controller.ticks,
        "late_ticks": robot.late_ticks,
        "period_s": robot.controller.period_s,
        "tick_lateness_ms": percentiles(list(robot.tick_lateness_s), 1e3),
        "urscript_step_us": percentiles(list(robot.controller.step_costs_s), 1e6),
        "urscript_step_wall_us": percentiles(list(robot.controller.step_walls_s), 1e6),
    }
    with open(path, "w", encoding="utf-8") as f:
        json.dump(stats, f)


def _run_lockstep(robot: MockRobot, stop: threading.Event) -> None:
    """Step flat out while an RTDE client streams; idle otherwise."""
    stepping = False
    while not stop.is_set():
        clients = robot.rtde.streaming_clients if robot.rtde is not None else 0
        if clients != 0 and not stepping:
            _log.info("lockstep: %d RTDE client(s) streaming: stepping as fast as possible", clients)
        elif clients == 0 and stepping:
            _log.info("lockstep: no RTDE client streaming: idle at %.3f s", robot.controller.time_s)
        stepping = clients != 0
        if stepping:
            robot.step(_LOCKSTEP_BATCH)
        else:
            stop.wait(_LOCKSTEP_IDLE_POLL_S)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``vscbf-mock-robot`` console script."""
    return run(build_parser().parse_args(argv))
