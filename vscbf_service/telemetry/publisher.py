"""The service's Zenoh face: bounded queues, and one thread that owns the session.

Threading. The control loop only calls :meth:`TelemetryPublisher.publish_state`,
:meth:`~TelemetryPublisher.publish_event`, :meth:`~TelemetryPublisher.publish_image`,
:meth:`~TelemetryPublisher.set_status` and :meth:`~TelemetryPublisher.poll_command`:
each takes one lock for a few microseconds and never waits for the network. Messages
go into bounded queues (overflow drops the oldest or the newest, and is counted). A
background thread owns the Zenoh session: it opens it, declares everything, encodes
and puts with ``CongestionControl.DROP``, answers the queryables from the latest
snapshot, and on :meth:`~TelemetryPublisher.close` undeclares in reverse order and
closes the session. A monitor that joins late, reads slowly or never reads changes
nothing in the loop; a session that cannot open is logged and reported, and
publishing then only counts drops.
"""

from __future__ import annotations

import atexit
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from vscbf_service.config.telemetry import TelemetryConfig
from vscbf_service.telemetry.access import zenoh_config
from vscbf_service.telemetry.commands import Command, CommandInbox, parse_command
from vscbf_service.telemetry.messages import (
    SCHEMA_CONFIG,
    SCHEMA_IMAGE,
    SCHEMA_STATUS,
    CycleContext,
    event_message,
    finite_or_none,
    state_message,
    strict_jsonable,
)

if TYPE_CHECKING:
    import zenoh

    from vscbf_service.control.core import ControlStep

log = logging.getLogger(__name__)

__all__ = ["TelemetryCounters", "TelemetryPublisher"]

class TelemetryCounters(NamedTuple):
    """What the publisher did since it started (each a count)."""

    states_published: int = 0
    states_dropped: int = 0
    events_published: int = 0
    events_dropped: int = 0
    images_published: int = 0
    images_dropped: int = 0
    images_rate_limited: int = 0
    send_errors: int = 0
    queries_answered: int = 0
    commands_received: int = 0
    commands_rejected: int = 0


class _Lane:
    """A bounded FIFO that drops on overflow; guarded by the publisher's lock."""

    def __init__(self, capacity: int, drop_oldest: bool):
        self.items: deque[Any] = deque()
        self.capacity = capacity
        self.drop_oldest = drop_oldest
        self.dropped = 0

    def offer(self, item: Any) -> bool:
        """Append; True if ``item`` was queued (with drop-oldest, an older one made room)."""
        if len(self.items) >= self.capacity:
            self.dropped += 1
            if not self.drop_oldest:
                return False
            self.items.popleft()
        self.items.append(item)
        return True

    def take(self) -> list[Any]:
        out = list(self.items)
        self.items.clear()
        return out


_POLL_S = 0.02  # how often the worker looks at the queryables when nothing is published [s]
_IMAGE_QUEUE = 2


class TelemetryPublisher:
    """The service's Zenoh face; see the module docstring for the threading rules.

    ``config_snapshot``: the service configuration served by the ``config`` queryable
    (any JSON-able value, dataclasses included). ``clock`` [s, monotonic] paces the
    image stream and the uptime; ``wall_clock`` [s since 1970] stamps messages.
    Nothing touches the network before :meth:`start`.
    """

    def __init__(
        self,
        cfg: TelemetryConfig,
        *,
        config_snapshot: Any = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ):
        self.cfg = cfg
        self._clock = clock
        self._wall_clock = wall_clock
        self._cv = threading.Condition(threading.Lock())
        drop_oldest = cfg.overflow == "drop_oldest"
        self._states = _Lane(cfg.queue_size, drop_oldest)
        self._events = _Lane(cfg.queue_size, drop_oldest)
        self._images = _Lane(_IMAGE_QUEUE, True)
        self._state_seq = 0
        self._event_seq = 0
        self._image_seq = 0
        self._image_period_s = 1.0 / cfg.image_max_hz
        self._last_image_s = -math.inf
        self._n = dict.fromkeys(TelemetryCounters._fields, 0)
        self._config_snapshot = strict_jsonable(config_snapshot)
        self._service_status: dict[str, Any] = {}
        self._last_state: dict[str, Any] | None = None
        self._commands = CommandInbox()
        self._in_flight = 0
        self._closing = False
        self._closed = False
        self._failed = False
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._zid: str | None = None
        self._opened_s = math.nan
        self._logged: set[str] = set()

    # -- life cycle -----------------------------------------------------------------------

    def start(self) -> TelemetryPublisher:
        """Start the worker, which opens the session (returns at once; see :meth:`wait_ready`)."""
        with self._cv:
            if self._thread is not None or self._closing:
                return self
            self._thread = threading.Thread(target=self._run, name=f"vscbf-telemetry-{self.cfg.robot}",
                                            daemon=True)
        # Daemon, and closed at exit: a Zenoh session must not keep the interpreter alive.
        atexit.register(self._close_at_exit)
        self._thread.start()
        return self

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` [s] for the session; True if it is open and declared."""
        return self._ready.wait(timeout_s) and self._error is None

    def close(self, timeout_s: float | None = None) -> bool:
        """Flush what is queued, undeclare everything, close the session (idempotent).

        Waits at most ``timeout_s`` [s] (default ``close_timeout_s``); False if the worker
        had not finished by then (it is a daemon thread and cannot block the exit).
        """
        with self._cv:
            self._closing = True
            self._cv.notify_all()
            thread = self._thread
            if thread is None:  # never started: what is queued will never be sent
                self._drop_queued_locked()
        if thread is None or thread is threading.current_thread():
            self._closed = True
            return True
        thread.join(self.cfg.close_timeout_s if timeout_s is None else timeout_s)
        if thread.is_alive():
            log.warning("telemetry session of %s did not close within %.1f s", self.cfg.robot,
                        self.cfg.close_timeout_s if timeout_s is None else timeout_s)
            return False
        self._closed = True
        atexit.unregister(self._close_at_exit)
        return True

    def _drop_queued_locked(self) -> None:
        for lane, key in ((self._states, "states_dropped"), (self._events, "events_dropped"),
                          (self._images, "images_dropped")):
            self._n[key] += len(lane.take())

    def _close_at_exit(self) -> None:
        self.close(min(self.cfg.close_timeout_s, 1.0))

    def __enter__(self) -> TelemetryPublisher:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- properties -----------------------------------------------------------------------

    @property
    def error(self) -> BaseException | None:
        """Why the session could not be opened or declared, or None."""
        return self._error

    @property
    def zid(self) -> str | None:
        """The session's Zenoh ID (hex), once open."""
        return self._zid

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has completed."""
        return self._closed

    @property
    def counters(self) -> TelemetryCounters:
        """A consistent snapshot of the counters."""
        with self._cv:
            return self._counters_locked()

    def _counters_locked(self) -> TelemetryCounters:
        n = dict(self._n)
        n["states_dropped"] += self._states.dropped
        n["events_dropped"] += self._events.dropped
        n["images_dropped"] += self._images.dropped
        return TelemetryCounters(**n)

    @property
    def pending(self) -> int:
        """Messages queued or being sent: 0 once everything published so far is counted."""
        with self._cv:
            queued = len(self._states.items) + len(self._events.items) + len(self._images.items)
            return self._in_flight + queued

    # -- the control loop's side (never blocks) -------------------------------------------

    def _offer(self, lane: _Lane, item: Any, dropped_key: str) -> bool:
        # Called with self._cv held.
        if self._closing or self._failed:
            self._n[dropped_key] += 1
            return False
        ok = lane.offer(item)
        self._cv.notify()
        return ok

    def publish_state(self, step: ControlStep, extra: CycleContext) -> bool:
        """Queue the cycle's ``vscbf.state/1`` message (built and encoded by the worker).

        Arrays are copied here, so the caller may reuse its buffers. Returns False if
        the message was dropped (full queue with drop-newest, closing, no session).
        """
        step = step._replace(
            u=np.array(step.u, dtype=float),
            u_nom=np.array(step.u_nom, dtype=float),
            dy_px=None if step.dy_px is None else np.array(step.dy_px, dtype=float),
            obstacles=dict(step.obstacles),
        )
        extra = extra._replace(
            q=np.array(extra.q, dtype=float),
            y=None if extra.y is None else np.array(extra.y, dtype=float),
            y_d=None if extra.y_d is None else np.array(extra.y_d, dtype=float),
        )
        unix_time_s = self._wall_clock()
        with self._cv:
            seq = self._state_seq
            self._state_seq += 1
            return self._offer(self._states, (step, extra, seq, unix_time_s), "states_dropped")

    def publish_event(
        self,
        kind: str,
        message: str = "",
        *,
        level: str = "info",
        t_s: float | None = None,
        data: Mapping[str, Any] | None = None,
    ) -> bool:
        """Queue a ``vscbf.event/1`` message (see :func:`event_message`). False if dropped."""
        unix_time_s = self._wall_clock()
        with self._cv:
            seq = self._event_seq
            self._event_seq += 1
        msg = event_message(kind, message, level=level, t_s=t_s, data=data, seq=seq,
                            unix_time_s=unix_time_s)
        with self._cv:
            return self._offer(self._events, msg, "events_dropped")

    def image_due(self) -> bool:
        """Whether :meth:`publish_image` would take an image now (skip drawing it otherwise)."""
        return self._clock() - self._last_image_s >= self._image_period_s

    def publish_image(
        self,
        jpeg: bytes,
        *,
        t_s: float | None = None,
        width_px: int | None = None,
        height_px: int | None = None,
    ) -> bool:
        """Queue a JPEG thumbnail, at most ``image_max_hz``; False if rate-limited or dropped.

        The image queue holds the two newest images: a stalled worker never piles up frames.
        """
        now = self._clock()
        with self._cv:
            if now - self._last_image_s < self._image_period_s:
                self._n["images_rate_limited"] += 1
                return False
            self._last_image_s = now
            seq = self._image_seq
            self._image_seq += 1
            meta = {
                "schema": SCHEMA_IMAGE,
                "seq": seq,
                "t_s": None if t_s is None else finite_or_none(t_s),
                "unix_time_s": finite_or_none(self._wall_clock()),
                "width_px": width_px,
                "height_px": height_px,
                "bytes": len(jpeg),
            }
            return self._offer(self._images, (bytes(jpeg), meta), "images_dropped")

    def set_status(self, **fields: Any) -> None:
        """Update the service's fields of the ``status`` reply (merged; JSON-able values)."""
        clean = {k: strict_jsonable(v) for k, v in fields.items()}
        with self._cv:
            self._service_status.update(clean)

    def set_config(self, config_snapshot: Any) -> None:
        """Replace the configuration served by the ``config`` queryable."""
        clean = strict_jsonable(config_snapshot)
        with self._cv:
            self._config_snapshot = clean

    def poll_command(self) -> Command | None:
        """The command to act on now (stop always wins), or None; see :class:`CommandInbox`."""
        return self._commands.poll()

    @property
    def stop_requested(self) -> bool:
        """Whether a ``stop`` command has been received."""
        return self._commands.stop_requested

    # -- replies --------------------------------------------------------------------------

    def status_message(self, peers: Sequence[str] = ()) -> dict[str, Any]:
        """The ``vscbf.status/1`` reply from the latest snapshot (see :data:`STATUS_FIELDS`)."""
        with self._cv:
            service = dict(self._service_status)
            last_state = self._last_state
            counters = self._counters_locked()
        return {
            "schema": SCHEMA_STATUS,
            "robot": self.cfg.robot,
            "unix_time_s": finite_or_none(self._wall_clock()),
            "uptime_s": (finite_or_none(self._clock() - self._opened_s)
                         if math.isfinite(self._opened_s) else None),
            "zid": self._zid,
            "peers": list(peers),
            "commands_enabled": self.cfg.commands_enabled,
            "service": service,
            "telemetry": counters._asdict(),
            "last_state": last_state,
        }

    def config_message(self) -> dict[str, Any]:
        """The ``vscbf.config/1`` reply (see :data:`CONFIG_FIELDS`)."""
        with self._cv:
            config = self._config_snapshot
        return {"schema": SCHEMA_CONFIG, "robot": self.cfg.robot, "config": config,
                "telemetry": self.cfg.as_dict()}

    # -- the worker -----------------------------------------------------------------------

    def _log_once(self, what: str, error: BaseException) -> None:
        level = logging.DEBUG if what in self._logged else logging.WARNING
        self._logged.add(what)
        log.log(level, "telemetry %s failed: %s", what, error)

    def _on_command(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: decode and queue only (no Zenoh calls, no waiting).
        command = parse_command(sample.payload.to_bytes())
        if command is not None:
            self._commands.push(command)  # before it is counted: a counted command can be polled
        with self._cv:
            self._n["commands_received" if command is not None else "commands_rejected"] += 1
        if command is None:
            self.publish_event("command_rejected", "not a command (pause, resume, stop)", level="warning")
        else:
            self.publish_event("command", f"received {command.value}", data={"command": command.value})

    def _run(self) -> None:
        import zenoh

        declared: list[Any] = []
        session: zenoh.Session | None = None
        try:
            session = zenoh.open(zenoh_config(self.cfg))
            self._zid = str(session.info.zid())
            self._opened_s = self._clock()
            json_enc = zenoh.Encoding.APPLICATION_JSON
            drop = zenoh.CongestionControl.DROP
            pubs = {}
            for leaf, encoding, priority in (
                ("state", json_enc, zenoh.Priority.DATA),
                ("event", json_enc, zenoh.Priority.DATA_HIGH),
                ("image", zenoh.Encoding("image/jpeg"), zenoh.Priority.DATA_LOW),
            ):
                pubs[leaf] = session.declare_publisher(
                    self.cfg.key(leaf), encoding=encoding, congestion_control=drop, priority=priority)
                declared.append(pubs[leaf])
            declared.append(session.liveliness().declare_token(self.cfg.key("alive")))
            # Channels, not callbacks: this thread answers, so no Zenoh call runs in a callback.
            status_q = session.declare_queryable(self.cfg.key("status"), zenoh.handlers.RingChannel(16))
            declared.append(status_q)
            config_q = session.declare_queryable(self.cfg.key("config"), zenoh.handlers.RingChannel(16))
            declared.append(config_q)
            if self.cfg.commands_enabled:
                # A callback, for latency: it only parses and queues (see _on_command).
                declared.append(session.declare_subscriber(self.cfg.key("cmd"), self._on_command))
        except Exception as error:  # a Zenoh failure must never reach the control loop
            self._error = error
            log.error("telemetry for %s is off: cannot open the Zenoh session: %s", self.cfg.robot, error)
            with self._cv:
                self._failed = True
                self._drop_queued_locked()
            self._ready.set()
            self._shutdown(session, declared)
            return
        self._ready.set()
        try:
            self._serve(session, pubs, status_q, config_q)
        except Exception as error:  # pragma: no cover - defensive: keep the loop unaffected
            self._error = error
            log.exception("telemetry worker for %s stopped", self.cfg.robot)
            with self._cv:
                self._failed = True
        finally:
            self._shutdown(session, declared)

    def _serve(self, session: zenoh.Session, pubs: Mapping[str, zenoh.Publisher],
               status_q: zenoh.Queryable[Any], config_q: zenoh.Queryable[Any]) -> None:
        while True:
            with self._cv:
                if not (self._closing or self._states.items or self._events.items or self._images.items):
                    self._cv.wait(_POLL_S)
                events = self._events.take()
                states = self._states.take()
                images = self._images.take()
                self._in_flight = len(events) + len(states) + len(images)
                closing = self._closing
            for msg in events:
                self._put(pubs["event"], json.dumps(msg, separators=(",", ":"), allow_nan=False),
                          "events_published")
            for step, extra, seq, unix_time_s in states:
                try:
                    msg = state_message(step, t_s=extra.t_s, task_state=extra.task_state, q=extra.q,
                                        y=extra.y, y_d=extra.y_d, loop_latency_s=extra.loop_latency_s,
                                        seq=seq, unix_time_s=unix_time_s)
                    payload = json.dumps(msg, separators=(",", ":"), allow_nan=False)
                except Exception as error:
                    self._log_once("state encoding", error)
                    with self._cv:
                        self._n["send_errors"] += 1
                    continue
                with self._cv:
                    self._last_state = msg
                self._put(pubs["state"], payload, "states_published")
            for jpeg, meta in images:
                self._put(pubs["image"], jpeg, "images_published",
                          attachment=json.dumps(meta, separators=(",", ":")))
            with self._cv:
                self._in_flight = 0
            self._answer(session, status_q, config_q)
            if closing:
                return

    def _put(self, pub: zenoh.Publisher, payload: str | bytes, counter: str,
             attachment: str | None = None) -> None:
        try:
            if attachment is None:
                pub.put(payload)
            else:
                pub.put(payload, attachment=attachment)
        except Exception as error:
            self._log_once(f"put on {pub.key_expr}", error)
            with self._cv:
                self._n["send_errors"] += 1
            return
        with self._cv:
            self._n[counter] += 1

    def _answer(self, session: zenoh.Session, status_q: zenoh.Queryable[Any],
                config_q: zenoh.Queryable[Any]) -> None:
        import zenoh

        for queryable, key, build in (
            (status_q, self.cfg.key("status"),
             lambda: self.status_message([str(z) for z in session.info.peers_zid()])),
            (config_q, self.cfg.key("config"), self.config_message),
        ):
            while (query := queryable.try_recv()) is not None:
                try:
                    with query:  # leaving the block finalises the query (no more replies)
                        payload = json.dumps(build(), separators=(",", ":"), allow_nan=False)
                        query.reply(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)
                except Exception as error:
                    self._log_once(f"reply on {key}", error)
                    with self._cv:
                        self._n["send_errors"] += 1
                    continue
                with self._cv:
                    self._n["queries_answered"] += 1

    def _shutdown(self, session: zenoh.Session | None, declared: list[Any]) -> None:
        # Reverse order of declaration: the command subscriber first, the publishers last.
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except Exception as error:
                self._log_once("undeclare", error)
        if session is not None:
            try:
                session.close()
            except Exception as error:
                self._log_once("session close", error)
