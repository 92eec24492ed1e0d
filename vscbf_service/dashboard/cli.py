"""``vscbf dashboard``: the remote Zenoh dashboard, served on localhost."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from types import FrameType

from vscbf_service.dashboard.config import DashboardConfig
from vscbf_service.dashboard.fleet import FleetLimits

__all__ = ["config_from_args", "register", "run"]

log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``dashboard`` subcommand to the ``vscbf`` parser."""
    p = subparsers.add_parser(
        "dashboard",
        help="a live web dashboard of the robots on a Zenoh network (served on localhost)",
        description="Join the robots' Zenoh network and serve a live page: camera thumbnail, h_i(t), "
                    "||dy||(t), u_nom and u per joint, solver, task state, events, staleness. "
                    "Read-only unless a service enables its command channel for this dashboard's --zid.",
    )
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint of the robot PC or a router, e.g. tcp/192.0.2.10:7447 "
                        "(repeatable; default tcp/127.0.0.1:7447)")
    p.add_argument("--port", type=int, default=8080,
                   help="HTTP port of the page (0: a free one; default 8080)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the page is served on (default 127.0.0.1; keep it local)")
    p.add_argument("--mode", choices=("client", "peer"), default=None,
                   help="Zenoh mode of the dashboard's session (default: the --zenoh-config file's, "
                        "else peer: it also discovers robots; a client needs --robot for those). "
                        "It never makes the dashboard listen: only --listen or the file's "
                        "listen/endpoints do")
    p.add_argument("--robot", action="append", default=[], metavar="NAME",
                   help="a robot to watch from the start, besides those discovered (repeatable)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", default=[],
                   help="Zenoh endpoint to listen on (peer mode; repeatable)")
    p.add_argument("--zid", help="this dashboard's Zenoh ID (lowercase hex; default: a random one). "
                                 "Not an identity: commands are admitted by the certificate's common "
                                 "name or the user name in --zenoh-config")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE",
                   help="a Zenoh json5 config to start from (e.g. zenoh-operator-NAME.json5 of "
                        "vscbf certs init, with the certificate that identifies this dashboard); "
                        "--connect, --mode, --listen and --zid override it")
    p.add_argument("--read-only", action="store_true", help="never send commands")
    p.add_argument("--stale-after", type=float, default=0.5, metavar="SECONDS",
                   help="a robot whose newest state is older than this is shown stale [s] (default 0.5)")
    p.add_argument("--history", type=int, default=8192, metavar="SAMPLES",
                   help="state samples kept at full rate per robot (default 8192)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at debug level")
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> DashboardConfig:
    """The :class:`DashboardConfig` of the parsed arguments (``ConfigError`` if invalid)."""
    try:
        limits = FleetLimits(stale_after_s=args.stale_after, history_size=args.history)
    except ValueError as error:
        from vscbf_service.errors import ConfigError

        raise ConfigError(str(error), key="dashboard") from error
    return DashboardConfig(
        connect=tuple(args.connect) if args.connect else None,
        listen=tuple(args.listen), robots=tuple(args.robot), zid=args.zid,
        mode=args.mode if args.mode is not None else (None if args.zenoh_config else "peer"),
        zenoh_config_file=args.zenoh_config,
        host=args.host, port=args.port, read_only=args.read_only, limits=limits,
    )


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT or SIGTERM; 0 on a clean stop."""
    from vscbf_service.dashboard.app import Dashboard

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    dashboard = Dashboard(config_from_args(args))
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("dashboard: signal %d, stopping", signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        dashboard.start()
        print(f"vscbf dashboard: {dashboard.url} (Zenoh {dashboard.config.mode or 'mode of the file'}, "
              f"{', '.join(dashboard.config.endpoints) or 'endpoints of ' + str(args.zenoh_config)})",
              flush=True)
        if dashboard.link.wait_open(5.0):
            print(f"vscbf dashboard: Zenoh ID {dashboard.link.zid}", flush=True)
        else:
            print("vscbf dashboard: no Zenoh connection yet; retrying (the page shows 'connecting')",
                  flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        dashboard.close()
    return 0
