"""The remote Zenoh dashboard: pure parts, the Zenoh link and HTTP API on 127.0.0.1, and the
page in Debian's headless Chromium driven by Playwright, fed live by TelemetryPublishers.

Every wait is bounded; every publisher, dashboard and browser is closed by its fixture.
Screenshots go to a pytest tmp dir, and also to tests/artifacts/ when VSCBF_ARTIFACTS is set.
"""

from __future__ import annotations

import json
import math
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from browser import launch_browser, page_without_errors, screenshot_saver, text_of
from service_process import free_port, wait_for

from vscbf_service.control.core import ControlStep
from vscbf_service.control.estimator import EstimatorStatus
from vscbf_service.control.safety_filter import ConstraintReport
from vscbf_service.dashboard import (
    BucketRing,
    CommandRefusedError,
    Dashboard,
    DashboardConfig,
    Fleet,
    FleetLimits,
    RingBuffer,
    StateSample,
    UnknownRobotError,
    downsample,
    merge_samples,
    parse_event,
    parse_image_meta,
    parse_state,
    split_key,
)
from vscbf_service.dashboard.server import static_files
from vscbf_service.errors import ConfigError, ProtocolError, VscbfError
from vscbf_service.telemetry import (
    CycleContext,
    TelemetryConfig,
    TelemetryPublisher,
    event_message,
    jpeg_thumbnail,
    state_message,
)

ROOT = Path(__file__).resolve().parent.parent
WAIT_S = 10.0
DASHBOARD_ZID = "d45b0a1d"




def make_step(t: float = 0.0, h_box: float = 0.1) -> ControlStep:
    u_nom = 0.12 * np.sin(t + np.arange(6))
    return ControlStep(
        u=0.8 * u_nom, u_nom=u_nom, ok=True, reason="", mode="exact", phase="servo",
        dy_px=np.array([30.0 * math.exp(-t / 4.0), 5.0]),
        constraints=(ConstraintReport("box", h_box, 0.01, h_box < 0.05, 0.0, -0.2),
                     ConstraintReport("cup", 0.3, 0.5, False, 0.0, -1.0)),
        solver_status="solved", solve_time_s=2e-4, solver_iterations=12, scaled_by=1.0, slack=0.0,
        target=EstimatorStatus(30, 0.5, 40.0, True), obstacles={"box": EstimatorStatus(20, 0.3, 1e3, False)},
    )


def ctx(t: float, task_state: str = "servo") -> CycleContext:
    return CycleContext(t_s=t, task_state=task_state, q=np.zeros(6), y=np.array([320.0, 240.0]),
                        y_d=np.array([300.0, 235.0]), loop_latency_s=0.012)


def state_payload(t: float, seq: int = 0, h_box: float = 0.1, **extra: Any) -> bytes:
    step = make_step(t, h_box)
    msg = state_message(step, t_s=t, task_state="servo", q=np.zeros(6), y=None, y_d=None,
                        loop_latency_s=0.01, seq=seq, unix_time_s=1.7e9 + t)
    msg.update(extra)
    return json.dumps(msg).encode()


class FakeClock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


class LiveRobot:
    """A TelemetryPublisher fed from a thread at ``rate_hz``: states, a 5 Hz thumbnail, events."""

    def __init__(self, robot: str = "ur3", *, rate_hz: float = 100.0, task_state: str = "servo",
                 commands: bool = False, port: int | None = None):
        self.port = port or free_port()
        cfg = TelemetryConfig(robot=robot, listen=(f"tcp/127.0.0.1:{self.port}",), commands_enabled=commands,
                              allowed_command_peers=(DASHBOARD_ZID,) if commands else ())
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.pub = TelemetryPublisher(cfg, config_snapshot={"robot": robot})
        self.period_s = 1.0 / rate_hz
        self.task_state = task_state
        self.silent = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.published = 0

    def __enter__(self) -> LiveRobot:
        self.pub.start()
        assert self.pub.wait_ready(WAIT_S), self.pub.error
        self.pub.publish_event("task_state", f"task state {self.task_state}", data={"state": self.task_state})
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(WAIT_S)
        assert self.pub.close(WAIT_S)

    def _run(self) -> None:
        import cv2

        t0 = time.monotonic()
        next_event_s = t0
        frame = np.zeros((240, 320, 3), np.uint8)
        deadline = t0 + 120.0  # bounded, whatever the test does
        while not self._stop.is_set() and time.monotonic() < deadline:
            if self.silent.is_set():
                time.sleep(0.01)
                continue
            t = time.monotonic() - t0
            task = "stopped" if self.pub.stop_requested else self.task_state
            self.pub.publish_state(make_step(t, 0.1 + 0.07 * math.sin(2.0 * t)), ctx(t, task))
            self.published += 1
            if time.monotonic() >= next_event_s:  # events are not retained: repeat for late monitors
                next_event_s += 0.5
                self.pub.publish_event("task_state", f"task state {task}", t_s=t, data={"state": task})
            if self.pub.image_due():
                frame[:] = 35
                cv2.circle(frame, (int(160 + 60 * math.sin(t)), 120), 18, (0, 0, 255), -1)
                self.pub.publish_image(jpeg_thumbnail(frame), t_s=t, width_px=320, height_px=240)
            time.sleep(self.period_s)


@contextmanager
def dashboard(*endpoints: str, **overrides: Any) -> Iterator[Dashboard]:
    cfg = DashboardConfig(connect=tuple(endpoints), port=0, **overrides)
    dash = Dashboard(cfg).start()
    try:
        assert dash.link.wait_open(WAIT_S), dash.link.status()
        yield dash
    finally:
        assert dash.close(WAIT_S)


def http(url: str, body: Any = None, headers: dict[str, str] | None = None) -> tuple[int, bytes, Any]:
    data = None if body is None else (body if isinstance(body, bytes) else json.dumps(body).encode())
    hdrs = {"Content-Type": "application/json"} if body is not None else {}
    hdrs.update(headers or {})
    req = urllib.request.Request(url, data=data, headers=hdrs, method="POST" if body is not None else "GET")
    try:
        with urllib.request.urlopen(req, timeout=WAIT_S) as resp:
            return resp.status, resp.read(), resp.headers
    except urllib.error.HTTPError as error:
        return error.code, error.read(), error.headers


def poll(dash: Dashboard, robot: str | None = None, **params: Any) -> dict[str, Any]:
    query = "" if robot is None else f"?robot={robot}" + "".join(f"&{k}={v}" for k, v in params.items())
    status, body, _ = http(dash.url + "api/poll" + query)
    assert status == 200, body
    return dict(json.loads(body))


# --------------------------------------------------------------------------- pure parts


def test_ring_buffer_is_bounded_and_reads_since_an_index():
    ring: RingBuffer[int] = RingBuffer(5)
    assert ring.latest() is None and ring.since(-1) == [] and ring.first_index == 0
    for i in range(12):
        assert ring.append(i * 10) == i
    assert len(ring) == 5 and ring.capacity == 5 and list(ring) == [70, 80, 90, 100, 110]
    assert ring.first_index == 7 and ring.next_index == 12 and ring.latest() == 110
    assert ring.since(9) == [(10, 100), (11, 110)]
    assert ring.since(2) == [(7, 70), (8, 80), (9, 90), (10, 100), (11, 110)]  # fell behind: what is left
    assert ring.since(-1, limit=2) == [(10, 100), (11, 110)]
    assert ring.since(11) == []
    ring.clear()
    assert len(ring) == 0 and ring.append(1) == 12  # indices go on
    with pytest.raises(ValueError, match="capacity"):
        RingBuffer(0)


def test_bucket_ring_folds_each_period_and_is_bounded():
    ring: BucketRing[float] = BucketRing(1.0, 3, lambda xs: min(xs))
    for k in range(100):  # 10 s at 10 Hz
        ring.add(k * 0.1, 5.0 - (k % 10) * 0.1)
    items = ring.items()
    assert len(ring) == 4 and len(items) == 4  # 3 closed + the open one
    assert items == pytest.approx([4.1, 4.1, 4.1, 4.1])
    for _ in range(10_000):  # a time axis that stands still costs no memory
        ring.add(9.95, 0.0)
    assert len(ring) == 4 and ring.items()[-1] == 0.0
    ring.clear()
    assert ring.items() == []
    with pytest.raises(ValueError, match="period"):
        BucketRing(0.0, 3, min)


def test_split_key():
    assert split_key("vscbf/ur3/state") == ("ur3", "state")
    assert split_key("vscbf/cell-2.a/alive") == ("cell-2.a", "alive")
    for key in ("vscbf/ur3/cmd", "vscbf/ur3", "other/ur3/state", "vscbf/ur3/state/x", "vscbf/*/state"):
        assert split_key(key) is None


def test_parse_state_reads_the_plotted_numbers():
    sample, msg = parse_state(state_payload(1.5, seq=7, h_box=0.02))
    assert msg["schema"] == "vscbf.state/1" and msg["task_state"] == "servo"
    assert sample.t_s == 1.5 and sample.seq == 7
    assert sample.dy_norm_px == pytest.approx(math.hypot(30 * math.exp(-1.5 / 4), 5.0))
    assert dict(sample.h_m) == {"box": 0.02, "cup": 0.3}
    assert len(sample.u_rad_s) == 6 and len(sample.u_nom_rad_s) == 6
    assert sample.solve_time_s == 2e-4 and sample.slack_m_s == 0.0
    no_target, _ = parse_state(state_payload(2.0, dy_px=None, h_m={}, slack_m_s=None))
    assert no_target.dy_norm_px is None and no_target.h_m == () and no_target.slack_m_s is None
    assert no_target.as_json()["h_m"] == {}


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"{not json", "not JSON"),
        (b"[1, 2]", "JSON object"),
        (json.dumps({"schema": "vscbf.state/2", "t_s": 1.0}).encode(), "schema"),
        (json.dumps({"schema": "vscbf.state/1", "t_s": None}).encode(), "t_s"),
        (b" " * (2 << 20), "too large"),
    ],
)
def test_parse_state_refuses_what_is_not_a_state(payload, match):
    with pytest.raises(ProtocolError, match=match):
        parse_state(payload)


def test_parse_event_and_image_meta():
    ev = parse_event(json.dumps(event_message("fault", "camera lost", level="error", t_s=3.0,
                                              data={"x": 1}, unix_time_s=5.0)).encode(), 9.0)
    assert (ev.kind, ev.level, ev.message, ev.t_s, ev.unix_time_s, ev.source) == (
        "fault", "error", "camera lost", 3.0, 5.0, "robot")
    assert ev.as_json()["data"] == {"x": 1}
    odd = parse_event(json.dumps({"schema": "vscbf.event/1", "level": "loud"}).encode(), 9.0)
    assert odd.level == "info" and odd.unix_time_s == 9.0  # unknown level, missing time
    meta = parse_image_meta(json.dumps({"schema": "vscbf.image/1", "seq": 4, "t_s": 1.0, "width_px": 320,
                                        "height_px": 240, "bytes": 10}).encode())
    assert (meta.seq, meta.width_px, meta.height_px, meta.t_s) == (4, 320, 240, 1.0)
    assert parse_image_meta(None).seq == -1 and parse_image_meta(b"junk").width_px is None


def test_merge_and_downsample_keep_the_worst():
    a = StateSample(1.0, 1, 10.0, (("box", 0.2), ("cup", 0.5)), (0.1,) * 6, (0.1,) * 6, 0.0, 1e-4)
    b = StateSample(2.0, 2, 30.0, (("box", -0.01),), (0.2,) * 6, (0.0,) * 6, 0.3, 5e-4)
    c = StateSample(3.0, 3, None, (("box", 0.1), ("cup", None)), (0.3,) * 6, (0.3,) * 6, None, None)
    m = merge_samples([a, b, c])
    assert m.t_s == 3.0 and m.seq == 3 and m.u_rad_s == (0.3,) * 6
    assert dict(m.h_m) == {"box": -0.01, "cup": 0.5} and m.dy_norm_px == 30.0
    assert m.slack_m_s == 0.3 and m.solve_time_s == 5e-4
    assert merge_samples([merge_samples([a, b]), c]) == m  # associative: buckets fold as they fill
    samples = [a._replace(t_s=k * 0.01, h_m=(("box", 0.5 - (k == 777) * 0.6),)) for k in range(2000)]
    down = downsample(samples, 0.0, 20.0, 100)
    assert 90 <= len(down) <= 101
    assert min(dict(s.h_m)["box"] for s in down) == pytest.approx(-0.1)  # the dip survives
    assert downsample(samples[:50], 0.0, 20.0, 100) == samples[:50]
    with pytest.raises(ValueError):
        merge_samples([])


def test_fleet_staleness_follows_the_dashboards_clock():
    clock = FakeClock()
    fleet = Fleet(FleetLimits(stale_after_s=0.5), clock=clock)
    fleet.add("ur3")
    [summary] = fleet.summaries()
    assert summary["robot"] == "ur3" and summary["age_s"] is None and summary["stale"] is True
    assert fleet.on_sample("vscbf/ur3/state", state_payload(1.0, seq=0))
    clock.t += 0.3
    assert fleet.summaries()[0]["age_s"] == pytest.approx(0.3) and not fleet.summaries()[0]["stale"]
    clock.t += 0.25
    assert fleet.summaries()[0]["stale"] is True
    fleet.on_sample("vscbf/ur3/state", state_payload(1.01, seq=1))
    out = fleet.poll("ur3")
    assert out["stale"] is False and out["age_s"] == 0.0 and out["cursor"] == 1
    assert [s["t_s"] for s in out["samples"]] == [1.0, 1.01] and out["state"]["seq"] == 1


def test_fleet_discovers_by_liveliness_and_by_prefix_and_ignores_other_keys():
    fleet = Fleet(clock=FakeClock())
    assert fleet.on_liveliness("vscbf/arm-a/alive", True)
    assert fleet.on_sample("vscbf/arm-b/event", json.dumps(event_message("hello")).encode())
    assert not fleet.on_sample("vscbf/arm-c/cmd", b"stop")
    assert not fleet.on_sample("other/arm-d/state", state_payload(0.0))
    assert not fleet.on_liveliness("vscbf/arm-e/state", True)
    assert fleet.names() == ["arm-a", "arm-b"]
    by_name = {s["robot"]: s for s in fleet.summaries()}
    assert by_name["arm-a"]["alive"] is True and by_name["arm-b"]["alive"] is None
    fleet.on_liveliness("vscbf/arm-a/alive", False)
    kinds = [e["kind"] for e in fleet.poll("arm-a")["events"]]
    assert kinds == ["discovered", "online", "offline"]
    with pytest.raises(UnknownRobotError, match="arm-a, arm-b"):
        fleet.poll("nobody")
    assert isinstance(UnknownRobotError("x", []), VscbfError)


def test_fleet_counts_gaps_bad_messages_and_restarts():
    fleet = Fleet(clock=FakeClock())
    fleet.on_sample("vscbf/ur3/state", state_payload(1.0, seq=0))
    fleet.on_sample("vscbf/ur3/state", state_payload(1.1, seq=5))
    fleet.on_sample("vscbf/ur3/state", b"{broken")
    out = fleet.poll("ur3")
    assert out["seq_gaps"] == 4 and out["bad_messages"] == 1 and len(out["samples"]) == 2
    fleet.on_sample("vscbf/ur3/state", state_payload(0.0, seq=0))  # the service restarted
    out = fleet.poll("ur3")
    assert [s["t_s"] for s in out["samples"]] == [0.0]
    assert out["events"][-1]["kind"] == "restart" and out["events"][-1]["level"] == "warning"


def test_fleet_memory_is_bounded_over_hours():
    clock = FakeClock()
    limits = FleetLimits(history_size=200, bucket_s=1.0, bucket_count=100, event_count=20, max_robots=3)
    fleet = Fleet(limits, clock=clock)
    for k in range(6000):  # 1200 s of service time at 5 Hz, with an event every 2 s
        fleet.on_sample("vscbf/ur3/state", state_payload(k * 0.2, seq=k))
        if k % 10 == 0:
            fleet.on_sample("vscbf/ur3/event", json.dumps(event_message("tick")).encode())
        clock.t += 0.2
    out = fleet.poll("ur3", max_samples=10_000)
    assert len(out["samples"]) == 200 and len(out["events"]) == 20 and out["missed"] is False
    hist = fleet.history("ur3", window_s=3600.0, max_points=5000)
    assert len(hist["samples"]) <= 100 + 1 + 200  # buckets + open bucket + full-rate ring
    assert hist["samples"][0]["t_s"] >= 1200 - 102  # older buckets are gone
    assert len(fleet.history("ur3", window_s=3600.0, max_points=50)["samples"]) <= 51
    assert len(fleet.history("ur3", window_s=5.0)["samples"]) == 26
    for name in ("a", "b", "c", "d"):
        fleet.add(name)
    assert len(fleet.names()) == 3  # the robot silent longest is forgotten


def test_commands_are_refused_unless_the_service_enables_them_for_this_zid():
    fleet = Fleet(clock=FakeClock())
    fleet.add("ur3")
    with pytest.raises(CommandRefusedError, match="no status reply"):
        fleet.check_command("ur3", "stop", DASHBOARD_ZID)
    status = {"schema": "vscbf.status/1", "robot": "ur3", "commands_enabled": False}
    fleet.on_status("ur3", json.dumps(status).encode())
    with pytest.raises(CommandRefusedError, match="command channel is off") as refused:
        fleet.check_command("ur3", "stop", DASHBOARD_ZID)
    assert refused.value.reason.startswith("the service's command channel is off")
    assert isinstance(refused.value, VscbfError)
    fleet.on_status("ur3", json.dumps({**status, "commands_enabled": True}).encode())
    assert fleet.check_command("ur3", "stop", DASHBOARD_ZID).value == "stop"
    config = {"schema": "vscbf.config/1", "robot": "ur3", "telemetry": {"allowed_command_peers": ["a1b2"]}}
    fleet.on_config("ur3", json.dumps(config).encode())
    with pytest.raises(CommandRefusedError, match="d45b0a1d is not in the service's"):
        fleet.check_command("ur3", "pause", DASHBOARD_ZID)
    assert fleet.check_command("ur3", "pause", "a1b2").value == "pause"
    with pytest.raises(CommandRefusedError, match="read-only"):
        fleet.check_command("ur3", "stop", "a1b2", read_only=True)
    with pytest.raises(CommandRefusedError, match="unknown command; known: pause, resume, stop"):
        fleet.check_command("ur3", "halt", "a1b2")
    with pytest.raises(UnknownRobotError):
        fleet.check_command("ur9", "stop", "a1b2")


def test_dashboard_config_validates_and_builds_the_zenoh_config(tmp_path):
    cfg = DashboardConfig(zid=DASHBOARD_ZID)
    assert cfg.mode == "peer" and cfg.endpoints == ("tcp/127.0.0.1:7447",)
    over = cfg.zenoh_overrides()
    assert over["id"] == DASHBOARD_ZID and over["listen/endpoints"] == [] and over["mode"] == "peer"
    assert over["scouting/multicast/enabled"] is False
    client = DashboardConfig(mode="client", connect=("tcp/127.0.0.1:1",), open_timeout_s=0.5)
    client = client.zenoh_overrides()
    assert client["connect/timeout_ms"] == 500 and "listen/endpoints" not in client
    conf = tmp_path / "z.json5"
    conf.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7448"] } }')
    from_file = DashboardConfig(zenoh_config_file=conf, mode="client")
    assert from_file.endpoints == () and "connect/endpoints" not in from_file.zenoh_overrides()
    assert json.loads(from_file.zenoh_config().get_json("connect/endpoints")) == ["tcp/127.0.0.1:7448"]
    assert DashboardConfig(zenoh_config_file=ROOT / "deploy" / "zenoh-dashboard.json5",
                           mode="client").zenoh_config() is not None
    for kwargs, key in [
        ({"zid": "0abc"}, "dashboard.zid"), ({"zid": "XYZ"}, "dashboard.zid"),
        ({"connect": ("localhost:7447",)}, "dashboard.connect"), ({"port": 70000}, "dashboard.port"),
        ({"mode": "client", "listen": ("tcp/127.0.0.1:1",)}, "dashboard.listen"),
        ({"poll_period_s": 0.2}, "dashboard.poll_period_s"), ({"robots": ("a/b",)}, "dashboard.robots"),
        ({"zenoh_config_file": tmp_path / "none.json5"}, "dashboard.zenoh_config_file"),
    ]:
        with pytest.raises(ConfigError, match=key):
            DashboardConfig(**kwargs)


def test_cli_registers_the_dashboard_subcommand():
    from vscbf_service.cli import build_parser
    from vscbf_service.dashboard.cli import config_from_args

    args = build_parser().parse_args(["dashboard", "--connect", "tcp/192.0.2.1:7447", "--port", "9000",
                                      "--zid", DASHBOARD_ZID, "--robot", "ur3", "--stale-after", "0.3"])
    cfg = config_from_args(args)
    assert cfg.endpoints == ("tcp/192.0.2.1:7447",) and cfg.port == 9000 and cfg.zid == DASHBOARD_ZID
    assert cfg.robots == ("ur3",) and cfg.limits.stale_after_s == 0.3 and cfg.mode == "peer"
    default = config_from_args(build_parser().parse_args(["dashboard"]))
    assert default.endpoints == ("tcp/127.0.0.1:7447",) and default.port == 8080
    with pytest.raises(ConfigError, match="stale_after_s"):
        config_from_args(build_parser().parse_args(["dashboard", "--stale-after", "0"]))


def test_static_files_ship_with_the_package_without_third_party_scripts():
    files = static_files()
    assert {"index.html", "dashboard.js", "plot.js", "dashboard.css"} <= set(files)
    html = files["index.html"][0].decode()
    assert 'src="/static/dashboard.js"' in html and "http://" not in html and "https://" not in html
    for name in ("dashboard.js", "plot.js", "dashboard.css"):
        assert b"https://" not in files[name][0] and b"http://" not in files[name][0]  # no CDN


# --------------------------------------------------------------------------- Zenoh + HTTP


def test_http_api_serves_live_data_from_zenoh():
    with LiveRobot("ur3") as robot, dashboard(robot.endpoint) as dash:
        assert wait_for(lambda: poll(dash)["robots"] and poll(dash)["robots"][0]["age_s"] is not None)
        out = poll(dash)
        assert out["link"]["state"] == "connected" and out["link"]["watched"] == ["ur3"]
        assert [r["robot"] for r in out["robots"]] == ["ur3"]
        assert wait_for(lambda: poll(dash, "ur3")["robot"]["image"] is not None
                        and poll(dash, "ur3")["robot"]["status"] is not None)
        first = poll(dash, "ur3")["robot"]
        assert first["alive"] is True and first["stale"] is False and first["state"]["task_state"] == "servo"
        assert first["status"]["commands_enabled"] is False
        assert first["commands"] == {"enabled": False, "reason": first["commands"]["reason"]}
        assert "command channel is off" in first["commands"]["reason"]
        assert wait_for(lambda: any(e["kind"] == "task_state" and e["source"] == "robot"
                                    for e in poll(dash, "ur3")["robot"]["events"]))
        time.sleep(0.2)
        later = poll(dash, "ur3", since=first["cursor"], events_since=first["event_cursor"])["robot"]
        assert later["cursor"] > first["cursor"]
        assert len(later["samples"]) == later["cursor"] - first["cursor"]
        assert later["samples"][0]["t_s"] > first["samples"][-1]["t_s"]
        assert all(e["kind"] == "task_state" for e in later["events"])
        assert wait_for(lambda: poll(dash, "ur3")["robot"]["rate_hz"] is not None)
        assert 30 < poll(dash, "ur3")["robot"]["rate_hz"] < 200

        status, body, headers = http(dash.url + "api/image?robot=ur3")
        assert status == 200 and body[:2] == b"\xff\xd8" and headers["Content-Type"] == "image/jpeg"
        status, body, _ = http(dash.url + "api/history?robot=ur3&window_s=0.5&max_points=10")
        hist = json.loads(body)
        assert status == 200 and 1 <= len(hist["samples"]) <= 11
        status, body, headers = http(dash.url)
        assert status == 200 and b"<canvas" in body and headers["Content-Type"].startswith("text/html")
        assert http(dash.url + "static/plot.js")[0] == 200
        assert http(dash.url + "api/config")[0] == 200
        for path, code in [("static/../cli.py", 404), ("static/nope.js", 404), ("api/poll?robot=ur9", 404),
                           ("api/poll?robot=a%2Fb", 400), ("api/history?robot=ur3&window_s=-1", 400),
                           ("api/poll?robot=ur3&since=x", 400), ("nothing", 404), ("favicon.ico", 204)]:
            assert http(dash.url + path)[0] == code, path
        # DNS rebinding: a foreign Host is refused.
        assert http(dash.url + "api/poll", headers={"Host": "evil.example:80"})[0] == 403
        # The read-only robot refuses commands, as do malformed or foreign posts.
        status, body, _ = http(dash.url + "api/command", {"robot": "ur3", "command": "stop"})
        assert status == 409 and "command channel is off" in json.loads(body)["error"]
        assert http(dash.url + "api/command", b"stop", {"Content-Type": "text/plain"})[0] == 415
        assert http(dash.url + "api/command", {"robot": "ur3", "command": "stop"},
                    {"Origin": "http://evil.example"})[0] == 403
        assert http(dash.url + "api/command", {"robot": "ur3"})[0] == 400
        assert http(dash.url + "api/command", {"robot": "ur9", "command": "stop"})[0] == 404
        assert http(dash.url + "api/elsewhere", {"robot": "ur3"})[0] == 404
        assert robot.pub.counters.commands_received == 0


def test_command_reaches_the_service_through_its_access_control():
    with LiveRobot("ur3", commands=True) as robot, dashboard(robot.endpoint, zid=DASHBOARD_ZID) as dash:
        assert wait_for(lambda: "ur3" in dash.fleet.names()
                        and dash.fleet.commands("ur3", dash.link.zid).enabled)
        status, body, _ = http(dash.url + "api/command", {"robot": "ur3", "command": "pause"})
        assert status == 202 and json.loads(body) == {"robot": "ur3", "command": "pause", "sent": True}
        assert wait_for(lambda: robot.pub.counters.commands_received == 1)
        assert robot.pub.poll_command() is not None
        kinds = [e["kind"] for e in poll(dash, "ur3")["robot"]["events"]]
        assert "command_sent" in kinds
        assert wait_for(lambda: any(e["kind"] == "command" for e in poll(dash, "ur3")["robot"]["events"]))


def test_a_dashboard_with_another_zid_is_refused_and_the_acl_would_drop_it_anyway():
    with LiveRobot("ur3", commands=True) as robot, dashboard(robot.endpoint, zid="abc123") as dash:
        # both replies in: the config (its allowed peers) and the status (commands enabled)
        assert wait_for(lambda: "ur3" in dash.fleet.names() and dash.fleet.needs_config("ur3") is False
                        and "no status reply" not in dash.fleet.commands("ur3", dash.link.zid).reason)
        reason = dash.fleet.commands("ur3", dash.link.zid).reason
        assert "abc123 is not in the service's telemetry.allowed_command_peers (d45b0a1d)" in reason
        assert http(dash.url + "api/command", {"robot": "ur3", "command": "stop"})[0] == 409
        from vscbf_service.telemetry import Command

        dash.link.send_command("ur3", Command.STOP)  # straight onto Zenoh, past the dashboard's check
        time.sleep(0.3)
        assert robot.pub.counters.commands_received == 0 and not robot.pub.stop_requested


def test_a_client_waits_for_a_late_robot_and_finds_one_with_access_control_by_name():
    port = free_port()
    cfg = DashboardConfig(connect=(f"tcp/127.0.0.1:{port}",), port=0, mode="client", robots=("ur3",),
                          open_timeout_s=0.2)
    dash = Dashboard(cfg).start()
    try:
        # A client cannot open its session before the robot is up: the link keeps retrying.
        assert wait_for(lambda: dash.link.status().attempts >= 2, 5.0)
        assert dash.link.status().state == "connecting" and dash.link.zid is None
        assert poll(dash)["robots"][0]["robot"] == "ur3"
        with LiveRobot("ur3", commands=True, port=port):
            # Access control admits only vscbf/ur3/**: the client sees it because it is named.
            assert wait_for(lambda: poll(dash, "ur3")["robot"]["age_s"] is not None)
            assert wait_for(lambda: poll(dash, "ur3")["robot"]["alive"] is True)
            assert poll(dash)["link"]["state"] == "connected"
            status, _, _ = http(dash.url + "api/watch", {"robot": "ur4"})
            assert status == 202 and wait_for(lambda: "ur4" in poll(dash)["link"]["watched"])
            assert http(dash.url + "api/watch", {"robot": "a/b"})[0] == 400
    finally:
        assert dash.close(WAIT_S)


def test_vscbf_dashboard_command_serves_until_sigterm():
    import signal
    import subprocess
    import sys

    with LiveRobot("ur3") as robot:
        proc = subprocess.Popen(
            [sys.executable, "-c", "import sys; from vscbf_service.cli import main; sys.exit(main())",
             "dashboard", "--connect", robot.endpoint, "--port", "0", "--zid", DASHBOARD_ZID],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None
            first = proc.stdout.readline()  # "vscbf dashboard: http://127.0.0.1:PORT/ (Zenoh peer, ...)"
            assert first.startswith("vscbf dashboard: http://127.0.0.1:"), first
            url = first.split()[2]
            assert proc.stdout.readline().strip() == f"vscbf dashboard: Zenoh ID {DASHBOARD_ZID}"

            def robots() -> list[dict[str, Any]]:
                return list(json.loads(http(url + "api/poll")[1])["robots"])

            assert wait_for(lambda: bool(robots()) and robots()[0]["age_s"] is not None)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(WAIT_S) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(WAIT_S)


# --------------------------------------------------------------------------- the browser


@pytest.fixture(scope="module")
def browser():
    yield from launch_browser()


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    return screenshot_saver(tmp_path_factory, "dashboard")


@pytest.fixture
def page(browser):
    yield from page_without_errors(browser)


def test_page_loads_and_its_plots_advance_with_live_data(browser, page, shots):
    with LiveRobot("ur3") as robot, dashboard(robot.endpoint) as dash:
        page.goto(dash.url)
        page.wait_for_function("document.getElementById('data-badge').textContent === 'live'",
                               timeout=10_000)
        page.wait_for_function("Number(document.getElementById('plot-h').dataset.points) > 20",
                               timeout=10_000)
        t1 = float(page.evaluate("document.getElementById('plot-h').dataset.lastT"))
        frames1 = int(page.evaluate("document.getElementById('plot-h').dataset.frames"))
        page.wait_for_timeout(1500)
        t2 = float(page.evaluate("document.getElementById('plot-h').dataset.lastT"))
        frames2 = int(page.evaluate("document.getElementById('plot-h').dataset.frames"))
        assert t2 - t1 > 1.0  # the time axis follows the service's clock
        assert frames2 - frames1 >= 15  # >= 10 Hz redraws over 1.5 s
        rate = page.evaluate("window.vscbf.stats.rateHz")
        assert rate >= 10.0, f"page updates at {rate:.1f} Hz"
        for plot in ("plot-dy", "plot-u-0", "plot-u-5", "plot-solve"):
            assert float(page.evaluate(f"document.getElementById('{plot}').dataset.points")) > 10, plot
        page.wait_for_function("!document.getElementById('thumb').hidden", timeout=5000)
        # the <img> shows once its source is set; its size is known once a JPEG is decoded, and
        # is 0 again while the next one loads: wait for a decoded one of the published width
        page.wait_for_function("document.getElementById('thumb').naturalWidth === 320", timeout=5000)
        assert text_of(page, "task-state") == "servo"
        assert text_of(page, "v-solver") == "solved"
        assert "read-only" in text_of(page, "cmd-readonly")
        assert page.evaluate("document.getElementById('cmd-buttons').hidden") is True
        shots(page, "live")
        print(f"page update rate {rate:.1f} Hz; robot published {robot.published} states")


def test_a_robot_that_falls_silent_shows_stale_within_one_second(browser, page, shots):
    robot = LiveRobot("ur3").__enter__()
    closed = False
    try:
        with dashboard(robot.endpoint, limits=FleetLimits(stale_after_s=0.5)) as dash:
            page.goto(dash.url)
            page.wait_for_function("document.getElementById('data-badge').textContent === 'live'",
                                   timeout=10_000)
            page.wait_for_timeout(300)
            robot.silent.set()
            t0 = time.monotonic()
            page.wait_for_function("document.getElementById('data-badge').textContent === 'stale'",
                                   timeout=5000)
            elapsed = time.monotonic() - t0
            assert elapsed < 1.0, f"stale shown after {elapsed:.2f} s"
            assert text_of(page, "alive-badge") == "online"  # silent, not gone: the token is still there
            shots(page, "stale")
            print(f"stale shown {elapsed:.2f} s after the robot fell silent")
            robot.silent.clear()
            page.wait_for_function("document.getElementById('data-badge').textContent === 'live'",
                                   timeout=5000)
            robot.__exit__(None, None, None)  # the robot's session closes: its token goes away
            closed = True
            page.wait_for_function("document.getElementById('alive-badge').textContent === 'offline'",
                                   timeout=5000)
            page.wait_for_function("document.getElementById('data-badge').textContent === 'stale'",
                                   timeout=2000)
    finally:
        if not closed:
            robot.__exit__(None, None, None)


def test_the_robot_selector_switches_between_two_robots(browser, page, shots):
    with LiveRobot("cell-a", task_state="servo") as a, LiveRobot("cell-b", task_state="grasp") as b, \
            dashboard(a.endpoint, b.endpoint) as dash:
        page.goto(dash.url + "#robot=cell-b")
        page.wait_for_function("document.getElementById('robot-select').options.length === 2",
                               timeout=10_000)
        page.wait_for_function("document.getElementById('task-state').textContent === 'grasp'",
                               timeout=10_000)
        assert page.evaluate("document.getElementById('robot-select').value") == "cell-b"
        page.select_option("#robot-select", "cell-a")
        page.wait_for_function("document.getElementById('task-state').textContent === 'servo'", timeout=5000)
        page.wait_for_function("Number(document.getElementById('plot-h').dataset.points) > 20", timeout=5000)
        assert page.evaluate("location.hash") == "#robot=cell-a"
        names = page.evaluate("Array.from(document.getElementById('robot-select').options).map(o => o.value)")
        assert names == ["cell-a", "cell-b"]
        shots(page, "two-robots")


def test_the_stop_button_stops_the_robot(browser, page, shots):
    with LiveRobot("ur3", commands=True) as robot, dashboard(robot.endpoint, zid=DASHBOARD_ZID) as dash:
        page.goto(dash.url)
        page.wait_for_selector("#btn-stop", state="visible", timeout=10_000)
        assert not robot.pub.stop_requested
        page.click("#btn-stop")
        assert wait_for(lambda: robot.pub.stop_requested, 5.0)
        page.wait_for_function("document.getElementById('task-state').textContent === 'stopped'",
                               timeout=5000)
        page.wait_for_function("document.getElementById('events').textContent.includes('received stop')",
                               timeout=5000)
        # the button's own report comes when the page's request returns (it may trail the robot)
        page.wait_for_function(
            "document.getElementById('cmd-result').textContent.includes('sent stop to ur3')", timeout=5000)
        shots(page, "stopped")
