"""The ``vscbf`` command: one parser, a module per family of subcommands.

:mod:`~vscbf_service.cli.app` builds the parser and dispatches; the subcommands'
front-ends are :mod:`~vscbf_service.cli.experiment` (``experiment``, ``bench sim``),
:mod:`~vscbf_service.cli.recordings` (``record``, ``replay``) and
:mod:`~vscbf_service.cli.report` (``report``); ``run`` comes from
:mod:`vscbf_service.runtime.run_cli`, ``mock-robot`` from :mod:`sim.mock_robot.cli` and
``dashboard`` from :mod:`vscbf_service.dashboard.cli`.
"""

from vscbf_service.cli.app import build_parser, main

__all__ = ["build_parser", "main"]
