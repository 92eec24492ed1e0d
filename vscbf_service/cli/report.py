"""The ``vscbf report RUN_DIR`` subcommand: a self-contained HTML report of a run or a campaign."""

from __future__ import annotations

import argparse
from typing import Any


def _cmd_report(args: argparse.Namespace) -> int:
    from vscbf_service.report import write_report

    report = write_report(args.run_dir, args.out)
    print(report.path)
    return 0


def register(subparsers: Any) -> None:
    """Add ``report`` to an argparse subparsers object."""
    rep = subparsers.add_parser(
        "report",
        help="a self-contained HTML report (and its PNGs) of a run record or a campaign",
        description="Write RUN_DIR/report.html (or --out FILE), with the plots embedded, and the "
        "PNGs into <report>_plots/ beside it; print the report's path.",
    )
    rep.add_argument("run_dir", metavar="RUN_DIR", help="a run's directory (record.jsonl) or a campaign's")
    rep.add_argument("--out", metavar="FILE", help="the HTML file to write (default RUN_DIR/report.html)")
    rep.set_defaults(func=_cmd_report)
