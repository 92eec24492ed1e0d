"""Telemetry over Zenoh: two sessions in this process on 127.0.0.1, multicast off, bounded waits."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from service_process import free_port, wait_for

from vscbf_service.control.core import ControlStep
from vscbf_service.control.estimator import EstimatorStatus
from vscbf_service.control.safety_filter import ConstraintReport
from vscbf_service.errors import ConfigError
from vscbf_service.telemetry import (
    CONFIG_FIELDS,
    CONSTRAINT_FIELDS,
    ESTIMATOR_FIELDS,
    EVENT_FIELDS,
    IMAGE_FIELDS,
    SCHEMA_STATE,
    STATE_FIELDS,
    STATUS_FIELDS,
    Command,
    CommandInbox,
    CycleContext,
    TelemetryConfig,
    TelemetryPublisher,
    access_control,
    event_message,
    jpeg_thumbnail,
    parse_command,
    state_message,
    zenoh_config,
    zenoh_config_dict,
)

ROOT = Path(__file__).resolve().parent.parent
WAIT_S = 10.0  # upper bound of every wait; a pass is usually milliseconds




def make_step(i: int = 0, h: float = 0.1) -> ControlStep:
    return ControlStep(
        u=np.full(6, 0.01 * i), u_nom=np.full(6, 0.02), ok=True, reason="", mode="exact",
        phase="servo", dy_px=np.array([3.0, -4.0]),
        constraints=(
            ConstraintReport("box", h, 0.01, True, 0.0, -0.2),
            ConstraintReport("cup", 0.3, 0.5, False, 0.002, -1.0),
        ),
        solver_status="solved", solve_time_s=2e-4, solver_iterations=12, scaled_by=1.0, slack=0.002,
        target=EstimatorStatus(30, 0.5, math.inf, True),
        obstacles={"box": EstimatorStatus(20, 0.3, 1e3, False), "cup": EstimatorStatus(25, 0.2, 50.0, True)},
    )


CTX = CycleContext(t_s=1.5, task_state="servo", q=np.linspace(0.0, 0.5, 6),
                   y=np.array([320.0, 240.0]), y_d=np.array([317.0, 244.0]), loop_latency_s=0.012)


def zenoh_peer(*, listen: str | None = None, connect: str | None = None, zid: str | None = None,
               mode: str = "peer") -> zenoh.Session:
    conf: dict[str, Any] = {"mode": mode, "scouting": {"multicast": {"enabled": False}}}
    if listen:
        conf["listen"] = {"endpoints": [listen]}
    if connect:
        conf["connect"] = {"endpoints": [connect]}
    if zid:
        conf["id"] = zid
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


@contextmanager
def monitor(port: int, zid: str | None = None) -> Iterator[zenoh.Session]:
    session = zenoh_peer(connect=f"tcp/127.0.0.1:{port}", zid=zid)
    try:
        yield session
    finally:
        session.close()


@contextmanager
def publisher(port: int, **overrides: Any) -> Iterator[TelemetryPublisher]:
    clock = overrides.pop("clock", time.monotonic)
    cfg = TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",), **overrides)
    pub = TelemetryPublisher(cfg, config_snapshot={"controller": {"gain": 2.0}}, clock=clock)
    pub.start()
    try:
        assert pub.wait_ready(WAIT_S), pub.error
        yield pub
    finally:
        assert pub.close(WAIT_S)


class Inbox:
    """A callback that only appends (no Zenoh calls), optionally slow."""

    def __init__(self, delay_s: float = 0.0):
        self.samples: list[tuple[str, str, bytes, bytes | None]] = []
        self.delay_s = delay_s
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        if self.delay_s:
            time.sleep(self.delay_s)
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._lock:
            self.samples.append((str(sample.key_expr), str(sample.kind), sample.payload.to_bytes(),
                                 attachment))

    def json(self, key: str) -> list[dict[str, Any]]:
        with self._lock:
            return [json.loads(p) for k, _, p, _ in self.samples if k == key]

    def count(self, key: str) -> int:
        with self._lock:
            return sum(1 for k, *_ in self.samples if k == key)


@pytest.fixture
def port() -> int:
    return free_port()


def publish_until_received(pub: TelemetryPublisher, inbox: Inbox, n: int) -> bool:
    return wait_for(lambda: pub.publish_state(make_step(), CTX) and inbox.count("vscbf/ur3/state") >= n)


def query_json(session: zenoh.Session, selector: str) -> dict[str, dict[str, Any]]:
    out = {}
    for reply in session.get(selector, timeout=WAIT_S):
        assert reply.ok is not None, reply.err
        out[str(reply.ok.key_expr)] = json.loads(reply.ok.payload.to_bytes())
    return out


# --------------------------------------------------------------------------- pure parts


def test_state_message_has_exactly_the_documented_fields():
    msg = state_message(make_step(), t_s=CTX.t_s, task_state="servo", q=CTX.q, y=CTX.y, y_d=CTX.y_d,
                        loop_latency_s=0.012, seq=7, unix_time_s=1.7e9)
    assert set(msg) == set(STATE_FIELDS)
    assert all(set(c) == set(CONSTRAINT_FIELDS) for c in msg["constraints"])
    assert set(msg["target"]) == set(ESTIMATOR_FIELDS)
    assert all(set(o) == set(ESTIMATOR_FIELDS) for o in msg["obstacles"].values())
    assert msg["schema"] == SCHEMA_STATE == "vscbf.state/1"
    json.dumps(msg, allow_nan=False)  # strict JSON


def test_state_message_values_and_units():
    msg = state_message(make_step(2), t_s=1.5, task_state="approach", q=CTX.q, y=None, y_d=None,
                        loop_latency_s=0.012)
    assert msg["seq"] == 0 and msg["unix_time_s"] is None
    assert msg["t_s"] == 1.5 and msg["task_state"] == "approach" and msg["phase"] == "servo"
    assert msg["q_rad"] == pytest.approx(list(CTX.q))
    assert msg["y_px"] is None and msg["y_d_px"] is None
    assert msg["dy_px"] == [3.0, -4.0]
    assert msg["u_rad_s"] == pytest.approx([0.02] * 6) and msg["u_nom_rad_s"] == pytest.approx([0.02] * 6)
    assert msg["filter_mode"] == "exact"
    assert msg["h_m"] == {"box": 0.1, "cup": 0.3}
    assert msg["active_constraints"] == ["box"]
    assert msg["constraints"][1] == {"name": "cup", "h_m": 0.3, "margin_m_s": 0.5, "active": False,
                                     "slack_m_s": 0.002, "bound_m_s": -1.0}
    assert msg["slack_m_s"] == 0.002 and msg["solve_time_s"] == 2e-4 and msg["solver_iterations"] == 12
    assert msg["loop_latency_s"] == 0.012
    assert msg["target"]["condition_number"] is None  # infinite: null in strict JSON
    assert msg["obstacles"]["box"] == {"samples": 20, "residual_px": 0.3, "condition_number": 1e3,
                                       "accepted": False}


def test_state_message_without_target_or_dy():
    step = make_step()._replace(dy_px=None, target=None, obstacles={}, constraints=())
    msg = state_message(step, t_s=0.0, task_state="idle", q=np.zeros(6), y=None, y_d=None,
                        loop_latency_s=math.nan)
    assert msg["dy_px"] is None and msg["target"] is None and msg["obstacles"] == {}
    assert msg["constraints"] == [] and msg["h_m"] == {} and msg["active_constraints"] == []
    assert msg["loop_latency_s"] is None


def test_event_message_fields():
    msg = event_message("fault", "camera lost", level="error", t_s=3.0, data={"v": np.float64(2.0)},
                        seq=4, unix_time_s=1.0)
    assert set(msg) == set(EVENT_FIELDS)
    assert msg["data"] == {"v": 2.0} and msg["level"] == "error"
    with pytest.raises(ValueError, match="level"):
        event_message("x", level="loud")  # type: ignore[arg-type]


def test_jpeg_thumbnail():
    import cv2

    frame = np.zeros((480, 640, 3), np.uint8)
    cv2.circle(frame, (320, 240), 40, (0, 0, 255), -1)
    jpeg = jpeg_thumbnail(frame, width_px=320)
    assert jpeg[:2] == b"\xff\xd8"
    thumb = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert thumb.shape == (240, 320, 3)
    assert thumb[120, 160, 2] > 200 and thumb[10, 10].max() < 30
    small = cv2.imdecode(np.frombuffer(jpeg_thumbnail(frame[:100, :200, 0]), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert small.shape == (100, 200)  # never scaled up
    with pytest.raises(ValueError, match="uint8"):
        jpeg_thumbnail(np.zeros((4, 4), np.float32))


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        (b"stop", Command.STOP), (b" Pause\n", Command.PAUSE), (b"resume", Command.RESUME),
        (b'{"schema": "vscbf.cmd/1", "command": "stop"}', Command.STOP),
        (b'{"command": "pause"}', Command.PAUSE),
        (b'{"schema": "vscbf.cmd/2", "command": "stop"}', None),
        (b'{"command": 1}', None), (b"{not json", None), (b"halt", None), (b"\xff\xfe", None),
        (b"stop" * 300, None),
    ],
)
def test_parse_command(payload, expected):
    assert parse_command(payload) == expected


def test_command_inbox_stop_wins_and_latches():
    inbox = CommandInbox()
    assert inbox.poll() is None
    inbox.push(Command.PAUSE)
    inbox.push(Command.RESUME)
    assert inbox.poll() is Command.RESUME
    assert inbox.poll() is None
    inbox.push(Command.PAUSE)
    inbox.push(Command.STOP)
    inbox.push(Command.RESUME)
    assert inbox.poll() is Command.STOP
    inbox.push(Command.RESUME)
    assert inbox.poll() is Command.STOP and inbox.stop_requested


# --------------------------------------------------------------------------- config


def test_config_defaults():
    cfg = TelemetryConfig()
    assert (cfg.robot, cfg.mode, cfg.listen, cfg.connect) == ("ur3", "peer", ("tcp/127.0.0.1:7447",), ())
    assert cfg.multicast_scouting is False and cfg.image_max_hz == 5.0
    assert cfg.commands_enabled is False and cfg.allowed_command_peers == ()
    assert cfg.key("state") == "vscbf/ur3/state"
    conf = zenoh_config_dict(cfg)
    assert conf == {
        "mode": "peer",
        "listen": {"endpoints": ["tcp/127.0.0.1:7447"]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
    }
    assert access_control(cfg) is None
    zenoh_config(cfg)  # zenoh accepts it


def test_config_from_mapping():
    cfg = TelemetryConfig.from_mapping({
        "robot": "ur3-lab", "listen": ["tcp/127.0.0.1:7500"], "connect": ["tcp/127.0.0.1:7501"],
        "image_max_hz": 2, "commands_enabled": True, "allowed_command_peers": ["a1b2"],
    })
    assert cfg.robot == "ur3-lab" and cfg.listen == ("tcp/127.0.0.1:7500",) and cfg.image_max_hz == 2.0
    assert cfg == TelemetryConfig.from_mapping(cfg.as_dict())


def test_config_from_a_toml_table():
    import tomllib

    doc = tomllib.loads(textwrap.dedent("""
        [telemetry]
        robot = "ur3"
        listen = ["tcp/127.0.0.1:7447"]
        connect = []
        commands_enabled = true
        allowed_command_peers = ["d45b0a1d"]
    """))
    cfg = TelemetryConfig.from_mapping(doc["telemetry"], file="service.toml")
    assert cfg.commands_enabled and cfg.allowed_command_peers == ("d45b0a1d",)
    assert zenoh_config_dict(cfg)["access_control"]["subjects"][1]["zids"] == ["d45b0a1d"]


@pytest.mark.parametrize(
    ("data", "key", "words"),
    [
        ({"listen": "tcp/127.0.0.1:7447"}, "telemetry.listen", "list of strings"),
        ({"listen": ["127.0.0.1:7447"]}, "telemetry.listen", "endpoint"),
        ({"connect": [7447]}, "telemetry.connect", "list of strings"),
        ({"mode": "router2"}, "telemetry.mode", "peer, client, router"),
        ({"mode": "client"}, "telemetry.connect", "client mode"),
        ({"listen": []}, "telemetry.listen", "listen on"),
        ({"robot": "ur3/left"}, "telemetry.robot", "chunk"),
        ({"robot": "*"}, "telemetry.robot", "chunk"),
        ({"image_max_hz": 0}, "telemetry.image_max_hz", "> 0"),
        ({"image_max_hz": True}, "telemetry.image_max_hz", "number"),
        ({"queue_size": 0}, "telemetry.queue_size", ">= 1"),
        ({"queue_size": 2.5}, "telemetry.queue_size", "integer"),
        ({"overflow": "block"}, "telemetry.overflow", "drop_oldest"),
        ({"multicast_scouting": "no"}, "telemetry.multicast_scouting", "true or false"),
        ({"commands_enabled": True}, "telemetry.allowed_command_peers", "Zenoh IDs"),
        ({"allowed_command_peers": ["0abc"]}, "telemetry.allowed_command_peers", "leading 0"),
        ({"allowed_command_peers": ["dashboard"]}, "telemetry.allowed_command_peers", "hex"),
        ({"listn": []}, "telemetry.listn", "known: robot, mode, listen"),
    ],
)
def test_config_errors_name_the_key(data, key, words):
    with pytest.raises(ConfigError) as info:
        TelemetryConfig.from_mapping(data, file="config/service.toml")
    assert info.value.key == key
    assert str(info.value).startswith(f"config/service.toml: {key}: ")
    assert words in str(info.value)


def test_config_constructor_validates():
    with pytest.raises(ConfigError, match=r"telemetry\.queue_size"):
        TelemetryConfig(queue_size=0)


def test_access_control_admits_commands_only_from_the_allowed_zids():
    cfg = TelemetryConfig(commands_enabled=True, allowed_command_peers=("a1", "b2"))
    acl = zenoh_config_dict(cfg)["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    cmd = rules["vscbf-command-ingress"]
    assert cmd == {"id": "vscbf-command-ingress", "permission": "allow", "flows": ["ingress"],
                   "messages": ["put"], "key_exprs": ["vscbf/ur3/cmd"]}
    assert "put" not in rules["vscbf-monitor-ingress"]["messages"]
    assert rules["vscbf-egress"]["flows"] == ["egress"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["vscbf-command-peers"]["zids"] == ["a1", "b2"]
    policy = next(p for p in acl["policies"] if "vscbf-command-ingress" in p["rules"])
    assert policy["subjects"] == ["vscbf-command-peers"]
    zenoh_config(cfg)  # zenoh 1.x accepts the section


# --------------------------------------------------------------------------- streams


def test_subscriber_receives_state_with_the_schema(port):
    with publisher(port) as pub, monitor(port) as mon:
        inbox = Inbox()
        sub = mon.declare_subscriber("vscbf/ur3/state", inbox)
        try:
            # Publish until the subscription has reached the publisher, then a few more.
            assert publish_until_received(pub, inbox, 3)
        finally:
            sub.undeclare()
    msgs = inbox.json("vscbf/ur3/state")
    assert all(m["schema"] == "vscbf.state/1" and set(m) == set(STATE_FIELDS) for m in msgs)
    seqs = [m["seq"] for m in msgs]
    assert seqs == sorted(seqs)
    assert msgs[-1]["q_rad"] == pytest.approx(list(CTX.q)) and msgs[-1]["h_m"] == {"box": 0.1, "cup": 0.3}
    assert msgs[-1]["unix_time_s"] == pytest.approx(time.time(), abs=60.0)


def test_publish_state_copies_the_callers_arrays():
    pub = TelemetryPublisher(TelemetryConfig())  # not started: the message stays queued
    q = np.zeros(6)
    step = make_step()
    pub.publish_state(step, CTX._replace(q=q))
    q[:] = 1.0
    step.u[:] = 9.0
    (queued_step, queued_ctx, _seq, _t), = pub._states.items
    assert not queued_ctx.q.any() and not (queued_step.u == 9.0).any()
    assert pub.close()


def test_late_joining_subscriber(port):
    with publisher(port) as pub:
        for i in range(20):
            pub.publish_state(make_step(i), CTX)
        assert wait_for(lambda: pub.counters.states_published == 20)
        with monitor(port) as mon:
            inbox = Inbox()
            sub = mon.declare_subscriber("vscbf/ur3/**", inbox)
            try:
                assert publish_until_received(pub, inbox, 3)
            finally:
                sub.undeclare()
    assert min(m["seq"] for m in inbox.json("vscbf/ur3/state")) >= 20


@pytest.mark.parametrize("overflow", ["drop_oldest", "drop_newest"])
def test_full_queue_drops_and_counts_and_never_waits(port, overflow):
    cfg = TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",), queue_size=8, overflow=overflow)
    pub = TelemetryPublisher(cfg)
    # Not started: nothing drains, so the queue is full after 8 and every later call returns at once.
    results = [pub.publish_state(make_step(i), CTX) for i in range(30)]
    assert pub.counters.states_dropped == 22 and pub.pending == 8
    if overflow == "drop_oldest":
        assert all(results)
        kept = [item[2] for item in pub._states.items]
        assert kept == list(range(22, 30))
    else:
        assert results == [True] * 8 + [False] * 22
        kept = [item[2] for item in pub._states.items]
        assert kept == list(range(8))
    pub.start()
    try:
        assert pub.wait_ready(WAIT_S)
        assert wait_for(lambda: pub.counters.states_published == 8)
        with monitor(port) as mon:
            status = query_json(mon, "vscbf/ur3/status")["vscbf/ur3/status"]
        assert status["last_state"]["seq"] == kept[-1]
        assert status["telemetry"]["states_dropped"] == 22
    finally:
        assert pub.close(WAIT_S)


def test_slow_subscriber_does_not_slow_publishing(port):
    with publisher(port, queue_size=4) as pub, monitor(port) as mon:
        slow = Inbox(delay_s=0.2)
        sub = mon.declare_subscriber("vscbf/ur3/state", slow)
        try:
            assert publish_until_received(pub, slow, 1)
            assert wait_for(lambda: pub.pending == 0)
            before = pub.counters
            n = 3000
            for i in range(n):
                pub.publish_state(make_step(i), CTX)  # each call returns, full queue or not
            after_loop = pub.counters
            # The loop outran the worker: the queue was full while the calls kept returning.
            assert after_loop.states_dropped > before.states_dropped
            # The worker is not held by the subscriber either (DROP): it empties the queue
            # while the subscriber, 0.2 s per sample, has taken only a few.
            def accounted() -> bool:
                c = pub.counters
                return (c.states_published - before.states_published) + (
                    c.states_dropped - before.states_dropped) == n
            assert wait_for(accounted)
            assert pub.pending == 0
            assert slow.count("vscbf/ur3/state") < pub.counters.states_published
        finally:
            slow.delay_s = 0.0
            sub.undeclare()


def test_events(port):
    with publisher(port) as pub, monitor(port) as mon:
        inbox = Inbox()
        sub = mon.declare_subscriber("vscbf/ur3/event", inbox)
        try:
            assert wait_for(lambda: pub.publish_event("task_state", "servo", t_s=2.0, data={"to": "servo"})
                            and inbox.count("vscbf/ur3/event") >= 1)
        finally:
            sub.undeclare()
    msg = inbox.json("vscbf/ur3/event")[-1]
    assert set(msg) == set(EVENT_FIELDS) and msg["schema"] == "vscbf.event/1"
    assert (msg["kind"], msg["message"], msg["t_s"]) == ("task_state", "servo", 2.0)
    assert msg["data"] == {"to": "servo"}


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_image_stream_is_rate_limited_by_the_injected_clock(port):
    clock = FakeClock()
    with publisher(port, clock=clock) as pub, monitor(port) as mon:
        inbox = Inbox()
        sub = mon.declare_subscriber("vscbf/ur3/image", inbox)
        try:
            # Connected first (each attempt a fake 1 s apart, so never rate limited).
            def connected() -> bool:
                clock.t += 1.0
                pub.publish_image(b"\xff\xd8probe", width_px=4, height_px=3)
                return inbox.count("vscbf/ur3/image") >= 1
            assert wait_for(connected)
            assert wait_for(lambda: pub.pending == 0)
            before = pub.counters
            clock.t += 1.0
            window_s, step_s = 3.0, 0.01
            accepted = 0
            for k in range(round(window_s / step_s)):
                clock.t += step_s if k else 0.0
                due = pub.image_due()
                took = pub.publish_image(b"\xff\xd8" + bytes([k % 256]) * 100, t_s=clock.t, width_px=4,
                                         height_px=3)
                assert took == due
                accepted += took
            after = pub.counters
            assert accepted <= 5.0 * window_s + 1
            assert accepted >= 5.0 * window_s - 1
            refused = after.images_rate_limited - before.images_rate_limited
            assert refused == round(window_s / step_s) - accepted
            assert wait_for(lambda: pub.counters.images_published - before.images_published
                            + pub.counters.images_dropped - before.images_dropped == accepted)
            assert wait_for(lambda: inbox.count("vscbf/ur3/image") >= 2)
        finally:
            sub.undeclare()
    _key, _kind, payload, attachment = inbox.samples[-1]
    assert payload.startswith(b"\xff\xd8")
    meta = json.loads(attachment or b"null")
    assert set(meta) == set(IMAGE_FIELDS) and meta["schema"] == "vscbf.image/1"
    assert meta["bytes"] == len(payload) and (meta["width_px"], meta["height_px"]) == (4, 3)


# --------------------------------------------------------------------------- queryables, liveliness


def test_queryables_answer_from_the_latest_snapshot(port):
    with publisher(port) as pub, monitor(port) as mon:
        pub.set_status(task_state="servo", healthy=True, q_rad=np.zeros(6))
        pub.publish_state(make_step(), CTX)
        assert wait_for(lambda: pub.counters.states_published == 1)
        replies: dict[str, dict[str, Any]] = {}
        assert wait_for(lambda: len(replies.update(query_json(mon, "vscbf/ur3/*")) or replies) == 2)
        status, config = replies["vscbf/ur3/status"], replies["vscbf/ur3/config"]
        assert set(status) == set(STATUS_FIELDS) and status["schema"] == "vscbf.status/1"
        assert status["service"] == {"task_state": "servo", "healthy": True, "q_rad": [0.0] * 6}
        assert status["last_state"]["seq"] == 0 and status["zid"] == pub.zid
        assert str(mon.info.zid()) in status["peers"]
        assert status["commands_enabled"] is False
        assert set(config) == set(CONFIG_FIELDS) and config["schema"] == "vscbf.config/1"
        assert config["config"] == {"controller": {"gain": 2.0}}
        assert config["telemetry"]["listen"] == [f"tcp/127.0.0.1:{port}"]
        pub.set_config({"controller": {"gain": 3.0}})
        assert query_json(mon, "vscbf/ur3/config")["vscbf/ur3/config"]["config"]["controller"]["gain"] == 3.0
        assert wait_for(lambda: pub.counters.queries_answered >= 3)  # counted just after replying


def test_liveliness_token_appears_and_disappears_on_close(port):
    cfg = TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",))
    pub = TelemetryPublisher(cfg).start()
    try:
        assert pub.wait_ready(WAIT_S)
        with monitor(port) as mon:
            inbox = Inbox()
            sub = mon.liveliness().declare_subscriber("vscbf/ur3/alive", inbox, history=True)
            try:
                assert wait_for(lambda: ("vscbf/ur3/alive", "SampleKind.PUT") in
                                [(k, kind) for k, kind, *_ in inbox.samples])
                assert pub.close(WAIT_S)
                assert wait_for(lambda: ("vscbf/ur3/alive", "SampleKind.DELETE") in
                                [(k, kind) for k, kind, *_ in inbox.samples])
            finally:
                sub.undeclare()
    finally:
        pub.close(WAIT_S)
    assert pub.closed


# --------------------------------------------------------------------------- commands


def command_counts(pub: TelemetryPublisher) -> tuple[int, int]:
    c = pub.counters
    return c.commands_received, c.commands_rejected


def _cmd_counters(session: zenoh.Session) -> dict[str, int]:
    return query_json(session, "vscbf/ur3/status")["vscbf/ur3/status"]["telemetry"]


def test_commands_are_off_by_default(port):
    with publisher(port) as pub, monitor(port) as mon:
        cmd = mon.declare_publisher("vscbf/ur3/cmd")
        state = mon.declare_subscriber("vscbf/ur3/state", Inbox())
        try:
            pub.publish_state(make_step(), CTX)
            # Nobody subscribes to cmd: the monitor's publisher never matches.
            assert wait_for(lambda: len(query_json(mon, "vscbf/ur3/status")["vscbf/ur3/status"]["peers"]) > 0)
            assert not cmd.matching_status.matching
            for word in ("stop", "pause"):
                cmd.put(word)
            # A query on the same connection is answered after the puts have been processed.
            assert _cmd_counters(mon)["commands_received"] == 0
            assert pub.poll_command() is None and not pub.stop_requested
        finally:
            state.undeclare()
            cmd.undeclare()


def test_commands_when_enabled_stop_wins_and_other_peers_are_refused(port):
    allowed, other = "a1b2c3", "d4e5f6"
    with publisher(port, commands_enabled=True, allowed_command_peers=(allowed,)) as pub:
        assert zenoh_config_dict(pub.cfg)["access_control"]["enabled"]
        # A peer that is not allowed: its puts are refused by Zenoh access control.
        with monitor(port, zid=other) as intruder:
            cmd = intruder.declare_publisher("vscbf/ur3/cmd")
            try:
                assert wait_for(lambda: cmd.matching_status.matching)  # the subscriber is visible to it
                cmd.put("stop")
                counters = _cmd_counters(intruder)  # monitors may still query
                assert counters["commands_received"] == 0 and counters["commands_rejected"] == 0
            finally:
                cmd.undeclare()
        assert pub.poll_command() is None and not pub.stop_requested

        with monitor(port, zid=allowed) as operator:
            assert str(operator.info.zid()) == allowed
            cmd = operator.declare_publisher("vscbf/ur3/cmd")
            try:
                assert wait_for(lambda: cmd.matching_status.matching)
                cmd.put("pause")
                cmd.put('{"schema": "vscbf.cmd/1", "command": "resume"}')
                assert wait_for(lambda: pub.counters.commands_received == 2)
                assert pub.poll_command() is Command.RESUME
                assert pub.poll_command() is None
                cmd.put("pause")
                cmd.put("stop")
                cmd.put("resume")
                cmd.put("launch")
                assert wait_for(lambda: command_counts(pub) == (5, 1))
                assert pub.poll_command() is Command.STOP
                cmd.put("resume")
                assert wait_for(lambda: pub.counters.commands_received == 6)
                assert pub.poll_command() is Command.STOP and pub.stop_requested
            finally:
                cmd.undeclare()


# --------------------------------------------------------------------------- failures, exit


def test_session_that_cannot_open_is_reported_and_publishing_goes_on(port):
    with publisher(port) as first:
        # Same endpoint: the listener cannot be created.
        cfg = TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",))
        second = TelemetryPublisher(cfg).start()
        try:
            assert not second.wait_ready(WAIT_S)
            assert second.error is not None
            assert second.publish_state(make_step(), CTX) is False
            assert second.publish_event("x") is False
            assert second.counters.states_dropped == 1 and second.counters.events_dropped == 1
        finally:
            assert second.close(WAIT_S)
        assert first.error is None


def test_close_is_idempotent_and_publishing_after_close_drops(port):
    pub = TelemetryPublisher(TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",))).start()
    assert pub.wait_ready(WAIT_S)
    assert pub.close(WAIT_S) and pub.close(WAIT_S)
    assert pub.publish_state(make_step(), CTX) is False
    assert pub.counters.states_dropped == 1
    never_started = TelemetryPublisher(TelemetryConfig())
    never_started.publish_event("lost")
    assert never_started.close() and never_started.closed
    assert never_started.counters.events_dropped == 1 and never_started.pending == 0
    assert never_started.start() is never_started and never_started.pending == 0  # no restart


def test_interpreter_exits_with_an_open_publisher_and_a_connected_monitor(port):
    # The child never calls close(); a monitor (here) is subscribed and sends a command.
    code = textwrap.dedent(f"""
        import sys, time
        from vscbf_service.telemetry import TelemetryConfig, TelemetryPublisher
        pub = TelemetryPublisher(TelemetryConfig(listen=("tcp/127.0.0.1:{port}",),
                                 commands_enabled=True, allowed_command_peers=("abc",))).start()
        assert pub.wait_ready(10), pub.error
        print("ready", flush=True)
        deadline = time.monotonic() + 10
        while pub.counters.commands_received == 0 and time.monotonic() < deadline:
            pub.publish_event("tick")
            time.sleep(0.01)
        print("leaving without close", pub.poll_command(), flush=True)
    """)
    child = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        with monitor(port, zid="abc") as mon:
            inbox = Inbox()
            sub = mon.declare_subscriber("vscbf/ur3/**", inbox)
            cmd = mon.declare_publisher("vscbf/ur3/cmd")
            try:
                assert wait_for(lambda: inbox.count("vscbf/ur3/event") >= 1)
                assert wait_for(lambda: cmd.matching_status.matching)
                # A put can race the child's access-control set-up; repeat it (bounded)
                # until the child has taken the command and left.
                deadline = time.monotonic() + 15
                while child.poll() is None and time.monotonic() < deadline:
                    cmd.put("stop")
                    time.sleep(0.1)
                out, err = child.communicate(timeout=30)
            finally:
                cmd.undeclare()
                sub.undeclare()
        assert child.returncode == 0, err
        assert "leaving without close stop" in out
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
