"""The dashboard's Zenoh session, owned by one thread: discovery, subscriptions, queries, commands.

Discovery. A robot is found by its liveliness token (``vscbf/*/alive``), by any state
message (``vscbf/*/state``), or by name (``DashboardConfig.robots``,
:meth:`ZenohLink.watch`). A robot whose command channel is on runs Zenoh access
control, which admits subscriptions and queries only within its own
``vscbf/<robot>/**``: wildcards across robots do not reach it (a peer still learns
its liveliness token; a client does not). So the wildcards serve only to discover;
each robot found gets subscriptions of its own, ``vscbf/<robot>/state``, ``image``,
``event`` and the token ``vscbf/<robot>/alive``, and its status and config
queryables are asked separately.

Threads. Zenoh calls the callbacks on its own threads; they only copy the payload into
a bounded queue (a full queue drops and counts). The link's thread declares, parses,
feeds the :class:`~vscbf_service.dashboard.fleet.Fleet`, asks for status every
``status_period_s`` and, if the session cannot be opened (a client whose robot is not
up yet), retries every ``open_timeout_s`` until :meth:`ZenohLink.close`.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

from vscbf_service.config.telemetry import valid_identity
from vscbf_service.dashboard.config import DashboardConfig
from vscbf_service.dashboard.errors import DashboardError
from vscbf_service.dashboard.fleet import Fleet
from vscbf_service.dashboard.messages import split_key, valid_robot_name
from vscbf_service.telemetry import SCHEMA_CMD, Command

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

__all__ = ["LinkStatus", "ZenohLink"]

_QUEUE_SIZE = 4096  # samples between the Zenoh callbacks and the link's thread
_QUERY_TIMEOUT_S = 1.0
_CONFIG_PERIOD_S = 10.0
#: a client with no connection for this long reopens its session (Zenoh retries first) [s]
_REOPEN_AFTER_S = 10.0


class LinkStatus(NamedTuple):
    """The session as the page shows it."""

    #: connecting (no session yet), connected (a peer or router is reachable),
    #: disconnected (session open, nobody reachable), closed
    state: str
    mode: str
    endpoints: tuple[str, ...]
    zid: str | None
    peers: tuple[str, ...]
    routers: tuple[str, ...]
    #: why the last open failed, or ""
    error: str
    #: samples dropped because the link's queue was full
    dropped: int
    #: open attempts so far
    attempts: int
    #: robots with subscriptions of their own
    watched: tuple[str, ...]


class ZenohLink:
    """Joins the robots' Zenoh network and feeds ``fleet``; see the module docstring."""

    def __init__(self, config: DashboardConfig, fleet: Fleet, *, clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.fleet = fleet
        self._clock = clock
        self._queue: queue.Queue[tuple[Any, ...]] = queue.Queue(_QUEUE_SIZE)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session: zenoh.Session | None = None
        self._zid: str | None = None
        self._peers: tuple[str, ...] = ()
        self._routers: tuple[str, ...] = ()
        self._error = ""
        #: this dashboard's identity (certificate common name or user name): its commands go
        #: on vscbf/<robot>/cmd/<identity>, which the service admits only from that identity
        self._identity = config.identity()
        self._dropped = 0
        self._attempts = 0
        self._closed = False
        # Robots to watch, in order of discovery; read by callbacks without the lock
        # (a frozenset is replaced whole, never changed).
        self._names: list[str] = []
        self._known: frozenset[str] = frozenset()
        for robot in config.robots:
            self._add_name(robot)

    # -- life cycle -----------------------------------------------------------------------

    def start(self) -> ZenohLink:
        """Start the link's thread (returns at once)."""
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="vscbf-dashboard-zenoh", daemon=True)
                self._thread.start()
        return self

    def wait_open(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` [s] for the session to be open; True if it is."""
        deadline = self._clock() + timeout_s
        while self._clock() < deadline:
            if self.zid is not None:
                return True
            self._stop.wait(0.01)
        return self.zid is not None

    def close(self, timeout_s: float = 5.0) -> bool:
        """Undeclare everything and close the session; False if that took longer than ``timeout_s`` [s]."""
        self._stop.set()
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                log.warning("dashboard's Zenoh session did not close within %.1f s", timeout_s)
                return False
        self._closed = True
        return True

    @property
    def zid(self) -> str | None:
        """The session's Zenoh ID (hex) while it is open."""
        with self._lock:
            return self._zid

    def status(self) -> LinkStatus:
        """The session's state, peers and counters."""
        with self._lock:
            if self._closed:
                state = "closed"
            elif self._session is None:
                state = "connecting"
            else:
                state = "connected" if (self._peers or self._routers) else "disconnected"
            return LinkStatus(state, self.config.mode or "of the file", self.config.endpoints, self._zid,
                              self._peers,
                              self._routers, self._error, self._dropped, self._attempts,
                              tuple(self._names))

    # -- any thread -----------------------------------------------------------------------

    def watch(self, robot: str) -> None:
        """Subscribe to ``vscbf/<robot>/...`` (a robot that discovery cannot see, e.g. a client's)."""
        if not valid_robot_name(robot):
            raise DashboardError(f"not a robot name: {robot!r}")
        self.fleet.add(robot)
        self._offer(("discover", robot))

    def send_command(self, robot: str, command: Command) -> None:
        """Put ``command`` on ``vscbf/<robot>/cmd/<identity>`` as ``vscbf.cmd/1``.

        :class:`DashboardError` if not sent (no session, or no identity to send as).
        Whether the service may act on it is checked before (``Fleet.check_command``) and
        enforced by the service's access control, which admits a put on that key only
        from the peer whose certificate (or user name) is that identity.
        """
        import zenoh

        if not valid_identity(self._identity):
            raise DashboardError(
                f"{command.value} not sent to {robot}: this dashboard has no identity to send as "
                f"({'got ' + repr(self._identity) if self._identity else 'none'}); commands go on "
                f"vscbf/{robot}/cmd/<identity>, from a --zenoh-config with an operator's certificate "
                "(transport/link/tls/connect_certificate) or user name (transport/auth/usrpwd/user)")
        with self._lock:
            session = self._session
        if session is None:
            raise DashboardError(f"{command.value} not sent to {robot}: the Zenoh session is not open")
        payload = json.dumps({"schema": SCHEMA_CMD, "command": command.value})
        try:
            session.put(f"vscbf/{robot}/cmd/{self._identity}", payload,
                        encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
        except Exception as error:  # zenoh's own error type
            raise DashboardError(f"{command.value} not sent to {robot}: {error}") from error

    # -- Zenoh callbacks (Zenoh's threads: copy and queue only) ---------------------------

    def _offer(self, item: tuple[Any, ...]) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            with self._lock:
                self._dropped += 1

    def _on_sample(self, sample: zenoh.Sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        self._offer(("sample", str(sample.key_expr), sample.payload.to_bytes(), attachment))

    def _on_any_state(self, sample: zenoh.Sample) -> None:
        # Discovery only: a watched robot's samples come through its own subscriber.
        parts = split_key(str(sample.key_expr))
        if parts is not None and parts[0] not in self._known:
            self._offer(("discover", parts[0]))

    def _on_token(self, sample: zenoh.Sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        self._offer(("alive", key, sample.kind == zenoh.SampleKind.PUT))
        parts = split_key(key)
        if parts is not None and parts[0] not in self._known:
            self._offer(("discover", parts[0]))

    def _on_reply(self, leaf: str, robot: str) -> Callable[[zenoh.Reply], None]:
        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                self._offer((leaf, robot, reply.ok.payload.to_bytes()))

        return on_reply

    # -- the link's thread ----------------------------------------------------------------

    def _add_name(self, robot: str) -> bool:
        if robot in self._known:
            return False
        if len(self._names) >= self.fleet.limits.max_robots:
            log.warning("dashboard watches %d robots already; not %s", len(self._names), robot)
            return False
        with self._lock:
            self._names.append(robot)
        self._known = frozenset(self._names)
        self.fleet.add(robot)
        return True

    def _declare_robot(self, session: zenoh.Session, robot: str, declared: list[Any]) -> None:
        for leaf in ("state", "image", "event"):
            declared.append(session.declare_subscriber(f"vscbf/{robot}/{leaf}", self._on_sample))
        declared.append(session.liveliness().declare_subscriber(
            f"vscbf/{robot}/alive", self._on_token, history=True))
        log.info("dashboard watches %s", robot)

    def _run(self) -> None:
        import zenoh

        while not self._stop.is_set():
            with self._lock:
                self._attempts += 1
            try:
                session = zenoh.open(self.config.zenoh_config())
            except Exception as error:  # not reachable yet: retry until closed
                with self._lock:
                    self._error = str(error)
                log.debug("dashboard: cannot open the Zenoh session yet: %s", error)
                self._stop.wait(self.config.open_timeout_s)
                continue
            declared: list[Any] = []
            try:
                with self._lock:
                    self._error = ""
                    self._zid = str(session.info.zid())
                declared.append(session.declare_subscriber("vscbf/*/state", self._on_any_state))
                declared.append(session.liveliness().declare_subscriber(
                    "vscbf/*/alive", self._on_token, history=True))
                for robot in list(self._names):
                    self._declare_robot(session, robot, declared)
                with self._lock:
                    self._session = session
                log.info("dashboard joined Zenoh as %s (%s, %s)", self._zid, self.config.mode,
                         ", ".join(self.config.endpoints) or "endpoints of the config file")
                self._serve(session, declared)
            except Exception as error:  # pragma: no cover - defensive: keep retrying
                with self._lock:
                    self._error = str(error)
                log.exception("dashboard's Zenoh session failed")
                self._stop.wait(self.config.open_timeout_s)
            finally:
                with self._lock:
                    self._session = None
                    self._zid = None
                    self._peers = ()
                    self._routers = ()
                for entity in reversed(declared):
                    try:
                        entity.undeclare()
                    except Exception as error:
                        log.debug("undeclare failed: %s", error)
                try:
                    session.close()
                except Exception as error:
                    log.debug("session close failed: %s", error)

    def _serve(self, session: zenoh.Session, declared: list[Any]) -> None:
        """Feed the fleet until closed (or, for a client, until the connection is lost for good)."""
        next_status_s = self._clock()
        next_config_s = next_status_s
        alone_since_s: float | None = None
        while not self._stop.is_set():
            try:
                item: tuple[Any, ...] | None = self._queue.get(timeout=0.02)
            except queue.Empty:
                item = None
            budget = 2000  # bounded drain, then look at the clock again
            while item is not None and budget > 0:
                if item[0] == "discover":
                    if self._add_name(item[1]):
                        self._declare_robot(session, item[1], declared)
                        next_status_s = self._clock()  # ask the newcomer for its status now
                else:
                    self._handle(item)
                budget -= 1
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    item = None
            now_s = self._clock()
            if now_s >= next_status_s:
                next_status_s = now_s + self.config.status_period_s
                peers = tuple(str(z) for z in session.info.peers_zid())
                routers = tuple(str(z) for z in session.info.routers_zid())
                with self._lock:
                    self._peers, self._routers = peers, routers
                config_due = now_s >= next_config_s
                if config_due:
                    next_config_s = now_s + _CONFIG_PERIOD_S
                for robot in list(self._names):
                    self._query(session, robot, "status")
                    if config_due or self.fleet.needs_config(robot):
                        self._query(session, robot, "config")
                if peers or routers:
                    alone_since_s = None
                elif alone_since_s is None:
                    alone_since_s = now_s
                elif self.config.mode == "client" and now_s - alone_since_s > _REOPEN_AFTER_S:
                    log.info("dashboard lost its Zenoh connection; reopening the session")
                    return

    def _query(self, session: zenoh.Session, robot: str, leaf: str) -> None:
        try:
            session.get(f"vscbf/{robot}/{leaf}", self._on_reply(leaf, robot), timeout=_QUERY_TIMEOUT_S)
        except Exception as error:
            log.debug("query vscbf/%s/%s failed: %s", robot, leaf, error)

    def _handle(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind == "sample":
            self.fleet.on_sample(item[1], item[2], item[3])
        elif kind == "alive":
            self.fleet.on_liveliness(item[1], item[2])
        elif kind == "status":
            self.fleet.on_status(item[1], item[2])
        elif kind == "config":
            self.fleet.on_config(item[1], item[2])
