"""The robots the dashboard has seen, each with bounded histories, and their staleness.

:class:`Fleet` is the meeting point of two threads kinds: the Zenoh worker writes
(:meth:`Fleet.on_sample`, :meth:`Fleet.on_liveliness`, :meth:`Fleet.on_status`, ...)
and the HTTP handlers read (:meth:`Fleet.poll`, :meth:`Fleet.history`, ...). One lock
guards everything; every call holds it for the time of a copy, never of I/O.

Time. Plots use the service's time ``t_s`` (the cycle's own clock). Staleness uses
the dashboard's monotonic clock: the age of the newest state message is the time since
it *arrived*, so it needs no synchronised clocks between the laptop and the robot PC.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from vscbf_service.dashboard.errors import CommandRefusedError, UnknownRobotError
from vscbf_service.dashboard.messages import (
    EventRecord,
    ImageMeta,
    StateSample,
    merge_samples,
    parse_config,
    parse_event,
    parse_image_meta,
    parse_state,
    parse_status,
    split_key,
    valid_robot_name,
)
from vscbf_service.dashboard.ring import BucketRing, RingBuffer
from vscbf_service.errors import ProtocolError
from vscbf_service.telemetry import Command

log = logging.getLogger(__name__)

__all__ = ["CommandAvailability", "Fleet", "FleetLimits", "downsample"]

#: the fields of the status reply that the page shows
_STATUS_KEYS = ("zid", "uptime_s", "commands_enabled", "service", "telemetry")


@dataclass(frozen=True)
class FleetLimits:
    """How much the dashboard keeps per robot, and when a robot counts as stale."""

    #: a robot whose newest state arrived longer ago than this is stale [s]
    stale_after_s: float = 0.5
    #: state samples kept at full rate per robot (8192: 65 s at 125 Hz) [samples]
    history_size: int = 8192
    #: period of the downsampled history, one worst-case sample each [s]
    bucket_s: float = 1.0
    #: buckets kept per robot (14400 at 1 s: 4 h) [buckets]
    bucket_count: int = 14_400
    #: events kept per robot [events]
    event_count: int = 500
    #: robots kept; beyond, the one silent for longest (and not alive) is forgotten
    max_robots: int = 32

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stale_after_s) and self.stale_after_s > 0):
            raise ValueError(f"stale_after_s must be finite and > 0 s, got {self.stale_after_s}")
        for name in ("history_size", "bucket_count", "event_count", "max_robots"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.bucket_s) and self.bucket_s > 0):
            raise ValueError(f"bucket_s must be finite and > 0 s, got {self.bucket_s}")


class CommandAvailability(NamedTuple):
    """Whether this dashboard may send commands to a robot, and if not, why."""

    enabled: bool
    reason: str = ""


def downsample(samples: Sequence[StateSample], t0_s: float, window_s: float,
               max_points: int) -> list[StateSample]:
    """At most ``max_points`` samples over ``[t0_s, t0_s + window_s]``: the worst of each time bin.

    Bins are ``window_s / max_points`` wide [s]; see :func:`merge_samples` for "worst".
    """
    if len(samples) <= max_points:
        return list(samples)
    width = window_s / max_points
    out: list[StateSample] = []
    run: list[StateSample] = []
    current: int | None = None
    for s in samples:
        b = math.floor((s.t_s - t0_s) / width)
        if current is not None and b != current:
            out.append(merge_samples(run))
            run = []
        current = b
        run.append(s)
    if run:
        out.append(merge_samples(run))
    return out


class _Robot:
    """One robot's histories and latest messages (guarded by the fleet's lock)."""

    def __init__(self, name: str, limits: FleetLimits, now_s: float):
        self.name = name
        self.states: RingBuffer[StateSample] = RingBuffer(limits.history_size)
        self.buckets: BucketRing[StateSample] = BucketRing(limits.bucket_s, limits.bucket_count,
                                                           merge_samples)
        self.events: RingBuffer[EventRecord] = RingBuffer(limits.event_count)
        self.arrivals: deque[float] = deque(maxlen=512)  # monotonic arrival times of states [s]
        self.first_seen_s = now_s
        self.last_activity_s = now_s
        self.last_state: dict[str, Any] | None = None
        self.last_state_rx_s: float | None = None
        self.last_delay_s: float | None = None
        self.seq_gaps = 0
        self.bad_messages = 0
        self.image: bytes | None = None
        self.image_meta = ImageMeta()
        self.image_index = -1
        self.image_rx_s: float | None = None
        self.alive: bool | None = None
        self.status: dict[str, Any] | None = None
        self.status_rx_s: float | None = None
        #: the service's public configuration (its config reply), once received
        self.config: dict[str, Any] | None = None

    def note(self, unix_s: float, kind: str, message: str, level: str = "info") -> None:
        self.events.append(EventRecord(unix_s, level, kind, message, source="dashboard"))

    def add_state(self, sample: StateSample, msg: dict[str, Any], now_s: float, unix_s: float) -> None:
        last = self.states.latest()
        if last is not None and (sample.t_s < last.t_s or 0 <= sample.seq < last.seq):
            # The service restarted (its clock or its counter went back): a new run.
            self.states.clear()
            self.buckets.clear()
            self.arrivals.clear()
            self.note(unix_s, "restart", f"{self.name}: service time went back from {last.t_s:.3f} s "
                      f"to {sample.t_s:.3f} s; history cleared", level="warning")
        elif last is not None and last.seq >= 0 and sample.seq > last.seq + 1:
            self.seq_gaps += sample.seq - last.seq - 1
        self.states.append(sample)
        self.buckets.add(sample.t_s, sample)
        self.arrivals.append(now_s)
        self.last_state = msg
        self.last_state_rx_s = now_s
        sent = msg.get("unix_time_s")
        self.last_delay_s = unix_s - sent if isinstance(sent, int | float) else None

    def rate_hz(self, now_s: float) -> float | None:
        """State messages per second over the last 2 s, None with fewer than two."""
        recent = [t for t in self.arrivals if now_s - t <= 2.0]
        if len(recent) < 2 or recent[-1] <= recent[0]:
            return None
        return (len(recent) - 1) / (recent[-1] - recent[0])

    def age_s(self, now_s: float) -> float | None:
        return None if self.last_state_rx_s is None else max(0.0, now_s - self.last_state_rx_s)

    def commands(self, own_zid: str | None, read_only: bool) -> CommandAvailability:
        if read_only:
            return CommandAvailability(False, "the dashboard runs read-only (--read-only)")
        if self.status is None:
            return CommandAvailability(False, "no status reply from the service yet")
        if self.status.get("commands_enabled") is not True:
            return CommandAvailability(False, "the service's command channel is off "
                                              "(telemetry.commands_enabled = false)")
        if own_zid is None:
            return CommandAvailability(False, "the dashboard's Zenoh session is not open")
        # Who may command is the service's access control's business (operator identities,
        # never served): a command from a viewer's certificate is dropped there.
        return CommandAvailability(True)


class Fleet:
    """Every robot seen on ``vscbf/*/...``, found by liveliness token or by any message.

    ``clock`` [s, monotonic] times arrivals and staleness; ``wall_clock`` [s since 1970]
    stamps the dashboard's own notes.
    """

    def __init__(self, limits: FleetLimits | None = None, *, clock: Callable[[], float] = time.monotonic,
                 wall_clock: Callable[[], float] = time.time):
        self.limits = limits or FleetLimits()
        self._clock = clock
        self._wall_clock = wall_clock
        self._lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}
        self._ignored = 0
        self._logged: set[str] = set()

    # -- the Zenoh side -------------------------------------------------------------------

    def _robot_locked(self, name: str) -> _Robot:
        robot = self._robots.get(name)
        now_s = self._clock()
        if robot is None:
            if len(self._robots) >= self.limits.max_robots:
                self._evict_locked()
            robot = self._robots[name] = _Robot(name, self.limits, now_s)
            robot.note(self._wall_clock(), "discovered", f"watching {name}")
        robot.last_activity_s = now_s
        return robot

    def _evict_locked(self) -> None:
        gone = [r for r in self._robots.values() if r.alive is not True] or list(self._robots.values())
        oldest = min(gone, key=lambda r: r.last_activity_s)
        del self._robots[oldest.name]
        log.info("dashboard forgets robot %s (more than %d robots)", oldest.name, self.limits.max_robots)

    def _bad_locked(self, robot: _Robot, what: str, error: Exception) -> None:
        robot.bad_messages += 1
        key = f"{robot.name}/{what}"
        log.log(logging.DEBUG if key in self._logged else logging.WARNING,
                "dashboard: unreadable %s from %s: %s", what, robot.name, error)
        self._logged.add(key)

    def on_sample(self, key: str, payload: bytes, attachment: bytes | None = None) -> bool:
        """Take a sample of ``vscbf/<robot>/{state,image,event}``; False if the key is not one."""
        parts = split_key(key)
        if parts is None or parts[1] not in ("state", "image", "event"):
            with self._lock:
                self._ignored += 1
            return False
        name, leaf = parts
        now_s, unix_s = self._clock(), self._wall_clock()
        # Parse outside the lock: the HTTP side never waits for JSON decoding.
        parsed: Any
        try:
            if leaf == "state":
                parsed = parse_state(payload)
            elif leaf == "event":
                parsed = parse_event(payload, unix_s)
            else:
                parsed = parse_image_meta(attachment)
        except ProtocolError as error:
            with self._lock:
                self._bad_locked(self._robot_locked(name), leaf, error)
            return True
        with self._lock:
            robot = self._robot_locked(name)
            if leaf == "state":
                robot.add_state(parsed[0], parsed[1], now_s, unix_s)
            elif leaf == "event":
                robot.events.append(parsed)
            else:
                robot.image = bytes(payload)
                robot.image_meta = parsed
                robot.image_index += 1
                robot.image_rx_s = now_s
        return True

    def on_liveliness(self, key: str, alive: bool) -> bool:
        """A liveliness token ``vscbf/<robot>/alive`` appeared (True) or went away; False if not one."""
        parts = split_key(key)
        if parts is None or parts[1] != "alive":
            return False
        with self._lock:
            robot = self._robot_locked(parts[0])
            if robot.alive is not alive:
                robot.note(self._wall_clock(), "online" if alive else "offline",
                           f"{robot.name}'s liveliness token {'appeared' if alive else 'went away'}",
                           level="info" if alive else "warning")
                if alive:  # a (re)started service may have another configuration
                    robot.config = None
            robot.alive = alive
        return True

    def on_status(self, name: str, payload: bytes) -> None:
        """A reply of ``vscbf/<robot>/status``."""
        try:
            status = parse_status(payload)
        except ProtocolError as error:
            with self._lock:
                self._bad_locked(self._robot_locked(name), "status", error)
            return
        with self._lock:
            robot = self._robot_locked(name)
            robot.status = status
            robot.status_rx_s = self._clock()

    def on_config(self, name: str, payload: bytes) -> None:
        """A reply of ``vscbf/<robot>/config``: the service's public configuration."""
        try:
            config = parse_config(payload)
        except ProtocolError as error:
            with self._lock:
                self._bad_locked(self._robot_locked(name), "config", error)
            return
        with self._lock:
            self._robot_locked(name).config = dict(config)

    def add(self, name: str) -> None:
        """Know ``name`` before it has sent anything (a robot to watch by name)."""
        if not valid_robot_name(name):
            raise ValueError(f"not a robot name: {name!r}")
        with self._lock:
            self._robot_locked(name)

    def note(self, name: str, kind: str, message: str, level: str = "info") -> None:
        """Add the dashboard's own entry to a robot's event log (e.g. a command it sent)."""
        with self._lock:
            self._robot_locked(name).note(self._wall_clock(), kind, message, level)

    # -- the HTTP side --------------------------------------------------------------------

    def names(self) -> list[str]:
        """The robots seen, sorted."""
        with self._lock:
            return sorted(self._robots)

    def _get_locked(self, name: str) -> _Robot:
        robot = self._robots.get(name)
        if robot is None:
            raise UnknownRobotError(name, sorted(self._robots))
        return robot

    def _summary_locked(self, robot: _Robot, now_s: float, own_zid: str | None,
                        read_only: bool) -> dict[str, Any]:
        age = robot.age_s(now_s)
        cmds = robot.commands(own_zid, read_only)
        state = robot.last_state or {}
        return {
            "robot": robot.name,
            "alive": robot.alive,
            "age_s": age,
            "stale": age is None or age > self.limits.stale_after_s,
            "rate_hz": robot.rate_hz(now_s),
            "task_state": state.get("task_state"),
            "commands": cmds._asdict(),
        }

    def summaries(self, own_zid: str | None = None, read_only: bool = False) -> list[dict[str, Any]]:
        """One line per robot: liveliness, age of the newest state [s], staleness, rate [Hz]."""
        now_s = self._clock()
        with self._lock:
            return [self._summary_locked(self._robots[n], now_s, own_zid, read_only)
                    for n in sorted(self._robots)]

    def commands(self, name: str, own_zid: str | None, read_only: bool = False) -> CommandAvailability:
        """Whether commands may be sent to ``name`` (:class:`UnknownRobotError` if never seen)."""
        with self._lock:
            return self._get_locked(name).commands(own_zid, read_only)

    def check_command(self, name: str, command: str, own_zid: str | None, read_only: bool = False) -> Command:
        """The command to send, or :class:`CommandRefusedError` saying why not."""
        try:
            cmd = Command(command)
        except ValueError:
            raise CommandRefusedError(name, command, "unknown command; known: "
                                      + ", ".join(c.value for c in Command)) from None
        availability = self.commands(name, own_zid, read_only)
        if not availability.enabled:
            raise CommandRefusedError(name, cmd.value, availability.reason)
        return cmd

    def poll(self, name: str, *, since: int = -1, events_since: int = -1, own_zid: str | None = None,
             read_only: bool = False, max_samples: int = 2000) -> dict[str, Any]:
        """What is new for ``name``: samples after index ``since``, events after ``events_since``.

        Also the latest state message, the thumbnail's index and metadata, staleness
        and whether commands may be sent. ``missed`` is true when samples after
        ``since`` had already left the ring (or were beyond ``max_samples``).
        """
        now_s = self._clock()
        with self._lock:
            robot = self._get_locked(name)
            rows = robot.states.since(since, max_samples)
            events = robot.events.since(events_since)
            out = self._summary_locked(robot, now_s, own_zid, read_only)
            image = None
            if robot.image is not None and robot.image_rx_s is not None:
                image = {"index": robot.image_index, "age_s": now_s - robot.image_rx_s,
                         "bytes": len(robot.image), **robot.image_meta._asdict()}
            status = robot.status
            out.update({
                "stale_after_s": self.limits.stale_after_s,
                "cursor": robot.states.next_index - 1,
                "missed": bool(rows) and rows[0][0] > since + 1 and since >= 0,
                "samples": [s.as_json() for _, s in rows],
                "event_cursor": robot.events.next_index - 1,
                "events": [e.as_json() for _, e in events],
                "state": robot.last_state,
                "delay_s": robot.last_delay_s,
                "seq_gaps": robot.seq_gaps,
                "bad_messages": robot.bad_messages,
                "image": image,
                "status": None if status is None else {k: status.get(k) for k in _STATUS_KEYS},
                "status_age_s": None if robot.status_rx_s is None else now_s - robot.status_rx_s,
            })
        return out

    def history(self, name: str, window_s: float, max_points: int = 1500) -> dict[str, Any]:
        """The last ``window_s`` [s] of service time, at most ``max_points`` worst-case samples.

        Full-rate samples where the ring still has them, the 1-s buckets before that.
        """
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s must be finite and > 0 s, got {window_s}")
        max_points = max(10, min(int(max_points), 20_000))
        with self._lock:
            robot = self._get_locked(name)
            cursor = robot.states.next_index - 1
            latest = robot.states.latest()
            if latest is None:
                return {"robot": name, "cursor": cursor, "window_s": window_s, "samples": []}
            t0 = latest.t_s - window_s
            fast = [s for s in robot.states if s.t_s >= t0]
            oldest_fast = fast[0].t_s if fast else latest.t_s
            older = ([b for b in robot.buckets.items() if t0 <= b.t_s < oldest_fast]
                     if t0 < oldest_fast else [])
        rows = downsample(older + fast, t0, window_s, max_points)
        return {"robot": name, "cursor": cursor, "window_s": window_s,
                "samples": [s.as_json() for s in rows]}

    def image(self, name: str) -> tuple[bytes, ImageMeta, int] | None:
        """The newest thumbnail (JPEG), its metadata and its index, or None."""
        with self._lock:
            robot = self._get_locked(name)
            if robot.image is None:
                return None
            return robot.image, robot.image_meta, robot.image_index

    def needs_config(self, name: str) -> bool:
        """Whether ``name``'s configuration is still unknown."""
        with self._lock:
            robot = self._robots.get(name)
            return robot is not None and robot.config is None

    @staticmethod
    def valid_name(name: str) -> bool:
        """Whether ``name`` can be a robot name."""
        return valid_robot_name(name)
