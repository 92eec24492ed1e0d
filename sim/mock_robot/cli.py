"""Command line of the mock robot: ``vscbf mock-robot`` / ``vscbf-mock-robot``."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from types import FrameType

from sim.mock_robot.server import MockRobot, MockRobotConfig


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser (exposed so that the project CLI can embed it)."""
    parser = argparse.ArgumentParser(
        prog="vscbf-mock-robot",
        description="A URSim-like mock UR3: RTDE, secondary/real-time script ports, dashboard.",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument("--rtde-port", type=int, default=30004)
    parser.add_argument("--secondary-port", type=int, default=30002)
    parser.add_argument("--realtime-port", type=int, default=30003)
    parser.add_argument("--dashboard-port", type=int, default=29999)
    parser.add_argument("--cb3", action="store_true", help="CB3 controller: 125 Hz, software 3.15")
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="tick only when stepped (in-process use); from the command line the loop then"
        " steps as fast as it can",
    )
    parser.add_argument(
        "--start-running",
        action="store_true",
        help="start powered on with brakes released (default: powered off, as URSim)",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    return parser


def config_from_args(args: argparse.Namespace) -> MockRobotConfig:
    """Turn parsed arguments into a :class:`MockRobotConfig`."""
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


def main(argv: list[str] | None = None) -> int:
    """Run the mock robot until SIGINT or SIGTERM; return the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_signal)
        signal.signal(signal.SIGTERM, _on_signal)
    try:
        robot = MockRobot(config_from_args(args)).start()
    except OSError as error:
        logging.getLogger("vscbf.mock_robot").error("cannot start the mock robot: %s", error)
        return 1
    log = logging.getLogger("vscbf.mock_robot")
    log.info(
        "mock UR3 (%s, %g Hz%s) on %s: RTDE %d, secondary %d, real-time %d, dashboard %d",
        "CB3" if args.cb3 else "e-Series",
        robot.controller.version.max_frequency_hz,
        ", lockstep" if args.lockstep else "",
        args.host,
        robot.rtde_port,
        robot.secondary_port,
        robot.realtime_port,
        robot.dashboard_port,
    )
    try:
        while not stop.is_set():
            if args.lockstep:
                robot.step(50)
            else:
                stop.wait(0.5)
    finally:
        robot.stop()
    return 0
