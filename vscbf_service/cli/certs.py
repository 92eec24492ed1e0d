"""``vscbf certs init DIR``: a CA and certificates for the service, operators and viewers."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``certs`` subcommand to the ``vscbf`` parser."""
    p = subparsers.add_parser(
        "certs", help="certificates for mutual TLS on the robot's Zenoh network",
        description="Make the certificates that identify the peers of the robot's Zenoh network: "
                    "the service (common name vscbf-service), operators (operator-<name>, may "
                    "command when listed in telemetry.operator_identities) and read-only viewers "
                    "(viewer-<name>). See deploy/README.md, 'Security'.",
    )
    sub = p.add_subparsers(dest="certs_command", required=True)
    init = sub.add_parser("init", help="a CA (kept if DIR has one), the service's certificate, "
                                       "operators' and viewers'; and a dashboard Zenoh config for each")
    init.add_argument("dir", type=Path, metavar="DIR", help="where to write them (keys mode 0600)")
    init.add_argument("--operator", action="append", metavar="NAME",
                      help="an operator's certificate operator-NAME (repeatable; default: one, 'operator')")
    init.add_argument("--viewer", action="append", metavar="NAME",
                      help="a viewer's certificate viewer-NAME (repeatable; default: one, 'viewer')")
    init.add_argument("--san", action="append", default=[], metavar="ADDRESS",
                      help="an address or host name of the robot PC that dashboards connect to: the "
                           "service's certificate is valid for it (repeatable; localhost and "
                           "127.0.0.1 always)")
    init.add_argument("--connect", action="append", metavar="ENDPOINT",
                      help="the service's endpoint in the dashboards' configs (default "
                           "tls/<first --san or localhost>:7447)")
    init.set_defaults(func=_cmd_init)


def _cmd_init(args: argparse.Namespace) -> int:
    from vscbf_service.telemetry.certs import init_certs

    operators = args.operator or ["operator"]
    viewers = args.viewer or ["viewer"]
    for name in (*operators, *viewers):
        if not name or not all(c.isalnum() or c in "_.-" for c in name):
            print(f"vscbf certs init: a name is letters, digits, _ . -; got {name!r}", file=sys.stderr)
            return 2
    connect = args.connect or [f"tls/{args.san[0] if args.san else 'localhost'}:7447"]
    try:
        files = init_certs(args.dir, operators=operators, viewers=viewers, sans=args.san, connect=connect)
    except (OSError, ValueError) as error:
        print(f"vscbf certs init: {error}", file=sys.stderr)
        return 1
    for role, path in files.items():
        print(f"{role}: {path}")
    print(f"keep {args.dir / 'ca.key'} off the robot PC; give each operator and viewer their own "
          ".pem, .key, ca.pem and zenoh-*.json5 (see deploy/README.md, 'Security')")
    return 0
