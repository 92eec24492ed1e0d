"""The dashboard as one object: the fleet, its Zenoh link and its HTTP server."""

from __future__ import annotations

import logging
from typing import Any

from vscbf_service.dashboard.config import DashboardConfig
from vscbf_service.dashboard.fleet import Fleet
from vscbf_service.dashboard.link import ZenohLink
from vscbf_service.dashboard.server import DashboardServer

log = logging.getLogger(__name__)

__all__ = ["Dashboard"]


class Dashboard:
    """``vscbf dashboard``: join Zenoh, keep bounded histories per robot, serve the page.

    Nothing runs before :meth:`start`; :meth:`close` stops the HTTP server first (no
    request sees a closing session), then the Zenoh session.
    """

    def __init__(self, config: DashboardConfig):
        self.config = config
        self.fleet = Fleet(config.limits)
        self.link = ZenohLink(config, self.fleet)
        self.server = DashboardServer(config, self.fleet, self.link)  # binds the port now

    @property
    def url(self) -> str:
        """The page's address."""
        return self.server.url

    def start(self) -> Dashboard:
        """Start the Zenoh link and the HTTP server (both in threads; returns at once)."""
        self.link.start()
        self.server.start()
        log.info("dashboard on %s", self.url)
        return self

    def close(self, timeout_s: float = 5.0) -> bool:
        """Stop serving and close the session; False if the session took longer than ``timeout_s`` [s]."""
        self.server.close(timeout_s)
        return self.link.close(timeout_s)

    def __enter__(self) -> Dashboard:
        return self.start()

    def __exit__(self, *_exc: Any) -> None:
        self.close()
