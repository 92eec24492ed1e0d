"""The dashboard on the real service: `vscbf run` in mock-robot mode, `vscbf dashboard`, headless Chromium.

Four processes, all on 127.0.0.1 and free ports: the mock UR3 (``vscbf mock-robot``,
MuJoCo, started here so that the arm can be watched independently of the service, over
an RTDE connection of the test's own), the service (``vscbf run`` on config/sim.toml
with its command channel open for one dashboard Zenoh ID), ``vscbf dashboard``, and
Debian's Chromium driven by Playwright. The tests run in file order on one service:

1. the page loads and its plots advance with the service's live data, and the camera
   thumbnail keeps coming (at up to 5 Hz) while an obstacle is in view;
2. the service frozen by SIGSTOP (alive but silent, as a hung process) shows ``stale``
   within 1 s of its last state; after SIGCONT it recovers and the page is live again;
3. STOP on the page stops the arm (its joint speeds on RTDE go to zero), the service
   records the stop command and exits 0, and the page shows it.

Every wait is bounded; the fixtures SIGKILL every process they started. Screenshots go
to a pytest tmp dir, and also to tests/artifacts/ when VSCBF_ARTIFACTS is set.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import secrets
import select
import signal
import socket
import subprocess
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from browser import CHROMIUM, launch_browser, page_without_errors, screenshot_saver, text_of
from service_process import ROOT, VSCBF, ServiceProcess, SimConfig, listening, unique_name, wait_for
from zenoh_tls import OPERATOR, dashboard_zenoh_file, shared_certs

from drivers.rtde import protocol
from drivers.rtde.protocol import PacketReader, PacketType, Recipe

#: a Zenoh ID: lowercase hex without a leading zero
DASHBOARD_ZID = f"{secrets.randbits(60) | (1 << 59):x}"
#: joint speeds [rad/s]: above MOVING the arm moves, below AT_REST it stands
MOVING_RAD_S = 0.01
AT_REST_RAD_S = 0.002

pytestmark = [
    pytest.mark.skipif(not VSCBF.exists(), reason="the venv's vscbf entry point is absent"),
    pytest.mark.skipif(not CHROMIUM.exists(), reason="no /usr/bin/chromium (bash deploy/setup.sh --dev)"),
]


class ArmWatch:
    """An RTDE client of the test's own on the mock robot: ``actual_qd`` at 125 Hz, read-only."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.reader = PacketReader()
        self._queue: list[protocol.Packet] = []
        self._request(protocol.encode_request_protocol_version(), PacketType.REQUEST_PROTOCOL_VERSION)
        names = ("timestamp", "actual_qd")
        reply = protocol.decode_setup_reply(
            self._request(protocol.encode_setup_outputs(names, 125.0), PacketType.SETUP_OUTPUTS))
        assert reply.accepted, reply
        self.recipe = Recipe(reply.recipe_id, names, reply.types)
        assert protocol.decode_accepted(self._request(protocol.encode_start(), PacketType.START))
        #: (host monotonic [s], the largest |qd| [rad/s])
        self.samples: list[tuple[float, float]] = []
        #: host monotonic minus wall clock [s], to place the service's log times
        self.mono_minus_wall_s = time.monotonic() - time.time()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="arm-watch", daemon=True)
        self._thread.start()

    def _next(self) -> protocol.Packet:
        while not self._queue:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("the mock robot closed the RTDE connection")
            self._queue += self.reader.feed(data)
        return self._queue.pop(0)

    def _request(self, data: bytes, reply: PacketType) -> protocol.Packet:
        self.sock.sendall(data)
        while (packet := self._next()).type != reply:
            pass  # text messages
        return packet

    def _run(self) -> None:
        self.sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                packet = self._next()
            except TimeoutError:
                continue
            except OSError:
                return
            if packet.type == PacketType.DATA_PACKAGE:
                qd = self.recipe.decode(packet)["actual_qd"]
                assert isinstance(qd, tuple)
                with self._lock:
                    self.samples.append((time.monotonic(), max(abs(float(v)) for v in qd)))

    def speeds(self, t0_s: float, t1_s: float) -> list[float]:
        with self._lock:
            return [s for t, s in self.samples if t0_s <= t <= t1_s]

    def moving_now(self, window_s: float = 0.15) -> bool:
        now = time.monotonic()
        recent = self.speeds(now - window_s, now)
        return bool(recent) and min(recent) > MOVING_RAD_S

    def first_at_rest_after(self, t_s: float) -> float | None:
        """When the arm stood still after ``t_s`` and stayed so (as far as watched)."""
        with self._lock:
            after = [(t, s) for t, s in self.samples if t >= t_s]
        for i, (t, _) in enumerate(after):
            if all(s < AT_REST_RAD_S for _, s in after[i:]):
                return t
        return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


def _start_group(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as out:
        return subprocess.Popen(args, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT, env={**os.environ, "MUJOCO_GL": "egl"},
                                start_new_session=True)


def _kill_group(proc: subprocess.Popen[Any]) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(10.0)


@dataclass
class Dashboard:
    proc: subprocess.Popen[bytes]
    url: str
    log: Path

    def poll(self, robot: str) -> dict[str, Any]:
        with urllib.request.urlopen(f"{self.url}api/poll?robot={robot}", timeout=5.0) as resp:
            return dict(json.loads(resp.read()))


def _start_dashboard(endpoint: str, log: Path) -> Dashboard:
    proc = subprocess.Popen(
        [str(VSCBF), "dashboard", "--connect", endpoint, "--port", "0", "--zid", DASHBOARD_ZID,
         "--zenoh-config", str(dashboard_zenoh_file(shared_certs(), OPERATOR)), "--mode", "peer"],
        cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=open(log, "wb"),  # noqa: SIM115
        start_new_session=True)
    assert proc.stdout is not None
    lines: list[str] = []
    deadline = time.monotonic() + 30.0
    buffer = b""
    while len(lines) < 2 and time.monotonic() < deadline and proc.poll() is None:
        if select.select([proc.stdout], [], [], 0.2)[0]:
            chunk = os.read(proc.stdout.fileno(), 4096)
            buffer += chunk
            *done, buffer = buffer.split(b"\n")
            lines += [d.decode() for d in done]
    if len(lines) < 2:
        _kill_group(proc)
        pytest.fail(f"vscbf dashboard did not start: {lines} {log.read_text()[-2000:]}")
    # "vscbf dashboard: http://127.0.0.1:PORT/ (Zenoh peer, ...)", "vscbf dashboard: Zenoh ID <zid>"
    assert lines[0].startswith("vscbf dashboard: http://127.0.0.1:"), lines
    assert lines[1] == f"vscbf dashboard: Zenoh ID {DASHBOARD_ZID}", lines
    return Dashboard(proc, lines[0].split()[2], log)


@dataclass
class Stack:
    mock: subprocess.Popen[bytes]
    arm: ArmWatch
    service: ServiceProcess
    dashboard: Dashboard
    config: SimConfig

    @property
    def robot(self) -> str:
        return self.config.robot

    def diagnostics(self) -> str:
        kinds = [f"{e['kind']}:{e['message'][:60]}" for e in self.service.events()]
        dashboard = self.dashboard.log.read_text(errors="replace")[-1500:]
        return f"events {kinds}\n{self.service.logs(3000)}\n--- dashboard\n{dashboard}"


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("dashboard-service")
    config = SimConfig(tmp, unique_name("dash"), {
        "telemetry": {"commands_enabled": True, "operator_identities": [OPERATOR]},
    }, tls=shared_certs())
    mock = _start_group([
        str(VSCBF), "mock-robot", "--host", "127.0.0.1", "--rtde-port", str(config.rtde_port),
        "--secondary-port", str(config.secondary_port), "--dashboard-port", str(config.dashboard_port),
        "--realtime-port", "0", "--backend", "mujoco", "--scene", "paper", "--start-running",
    ], tmp / "mock-robot.log")
    started: list[Any] = [mock]
    try:
        if not wait_for(lambda: listening(config.rtde_port) or mock.poll() is not None, 30.0) \
                or mock.poll() is not None:
            pytest.fail(f"the mock robot did not start: {(tmp / 'mock-robot.log').read_text()[-2000:]}")
        arm = ArmWatch(config.rtde_port)
        started.append(arm)
        service = ServiceProcess(config, tmp / "run")
        started.append(service)
        dashboard = _start_dashboard(config.endpoint, tmp / "dashboard.log")
        started.append(dashboard)
        yield Stack(mock, arm, service, dashboard, config)
    finally:
        for thing in reversed(started):
            if isinstance(thing, ServiceProcess):
                thing.kill()
            elif isinstance(thing, ArmWatch):
                thing.close()
            elif isinstance(thing, Dashboard):
                _kill_group(thing.proc)
            else:
                _kill_group(thing)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    yield from launch_browser()


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Any:
    return screenshot_saver(tmp_path_factory, "dashboard-service")


@pytest.fixture
def page(browser: Any, stack: Stack) -> Iterator[Any]:
    yield from page_without_errors(browser, f"{stack.dashboard.url}#robot={stack.robot}")


def _badge_is(value: str) -> str:
    return f"document.getElementById('data-badge').textContent === '{value}'"


def _wait_live(page: Any, stack: Stack, timeout_s: float) -> None:
    try:
        page.wait_for_function(_badge_is("live"), timeout=timeout_s * 1e3, polling=50)
    except Exception as error:
        raise AssertionError(f"the page did not show live data: {error}\n{stack.diagnostics()}") from None


def _plot(page: Any, plot: str, key: str) -> float:
    return float(page.evaluate(f"Number(document.getElementById('{plot}').dataset.{key})"))


def test_the_page_loads_and_its_plots_advance_with_the_services_live_data(stack, page, shots):
    _wait_live(page, stack, 60.0)  # the service's start-up: MuJoCo, the camera, the robot connection
    assert page.evaluate("document.getElementById('robot-select').value") == stack.robot
    page.wait_for_function("Number(document.getElementById('plot-h').dataset.points) > 20", timeout=10_000)
    polls = "window.vscbf.stats.polls"
    points1, t1, frames1 = (_plot(page, "plot-h", k) for k in ("points", "lastT", "frames"))
    polls1 = float(page.evaluate(polls))
    wall1 = time.monotonic()
    page.wait_for_timeout(2000)
    points2, t2, frames2 = (_plot(page, "plot-h", k) for k in ("points", "lastT", "frames"))
    polls2 = float(page.evaluate(polls))
    wall = time.monotonic() - wall1
    ui_rate = float(page.evaluate("window.vscbf.stats.rateHz"))
    state_rate = text_of(page, "rate")
    # the time axis follows the service's clock, and the history grows
    assert t2 - t1 > 0.6 * wall, (t1, t2, wall)
    assert points2 > points1, (points1, points2)
    # ≥ 10 Hz is the design: the page asks every poll period (≤ 100 ms) and redraws after each
    # answer. The rate reached depends on the machine (printed below, measured in the docs), so
    # the test holds the design, not a speed: a redraw per answer, and answers keep coming.
    assert float(page.evaluate("window.vscbf.state.pollMs")) <= 100.0
    assert polls2 - polls1 >= 4, f"{polls2 - polls1:.0f} answers in {wall:.2f} s"
    assert frames2 - frames1 >= polls2 - polls1 - 1, (frames2 - frames1, polls2 - polls1)
    for plot in ("plot-u-0", "plot-u-5", "plot-solve"):
        assert _plot(page, plot, "points") > 10, plot
    assert _plot(page, "plot-dy", "frames") > 10  # its points come with the servo phases
    assert page.evaluate("window.vscbf.state.latest.schema") == "vscbf.state/1"
    assert text_of(page, "alive-badge") == "online"
    assert text_of(page, "task-state") not in ("–", "")
    # the service admits this dashboard's Zenoh ID: the buttons are shown
    page.wait_for_selector("#btn-stop", state="visible", timeout=10_000)
    shots(page, "live")
    print(f"page {ui_rate:.1f} Hz, {(frames2 - frames1) / wall:.1f} redraws/s; state rate {state_rate}; "
          f"{points2 - points1:.0f} new h samples in {wall:.2f} s; task {text_of(page, 'task-state')}")


def test_the_camera_thumbnail_keeps_coming_while_an_obstacle_is_in_view(stack, page):
    _wait_live(page, stack, 60.0)
    seen: list[tuple[int | None, bool]] = []  # (the newest thumbnail's index, an obstacle in view)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        robot = stack.dashboard.poll(stack.robot)["robot"]
        image, state = robot.get("image"), robot.get("state") or {}
        seen.append((None if image is None else int(image["index"]), bool(state.get("h_m"))))
        time.sleep(0.1)
    if sum(in_view for _, in_view in seen) < 0.9 * len(seen):
        pytest.skip("no obstacle in view for most of the window: the thumbnails cannot be judged")
    indices = [i for i, _ in seen if i is not None]
    new = indices[-1] - indices[0] if indices else 0
    assert new >= 5, f"{new} thumbnails in 3 s with an obstacle in view (at most 5 Hz expected)"
    page.wait_for_function("!document.getElementById('thumb').hidden"
                           " && document.getElementById('thumb').naturalWidth > 0", timeout=5000)


def test_a_service_that_falls_silent_shows_stale_within_one_second(stack, page, shots):
    _wait_live(page, stack, 60.0)
    page.wait_for_timeout(500)
    assert stack.service.proc.poll() is None
    silent_s = time.monotonic()
    os.kill(stack.service.pid, signal.SIGSTOP)  # alive, silent: its Zenoh session and token stay
    try:
        page.wait_for_function(_badge_is("stale"), timeout=5000, polling=10)
        seen_s = time.monotonic()
        robot = stack.dashboard.poll(stack.robot)["robot"]
        asked_s = time.monotonic()
        last_state_s = asked_s - float(robot["age_s"])  # the dashboard's clock is this host's monotonic one
        assert robot["stale"] is True
        shown_age = text_of(page, "age")
        after_silence, after_last = seen_s - silent_s, seen_s - last_state_s
        assert after_silence < 1.0, f"stale shown {after_silence:.2f} s after SIGSTOP"
        assert after_last < 1.0, f"stale shown {after_last:.2f} s after the last state"
        assert text_of(page, "alive-badge") == "online"  # silent, not gone
        shots(page, "stale")
        assert text_of(page, "data-badge") == "stale"
        print(f"stale shown {after_silence:.3f} s after SIGSTOP, {after_last:.3f} s after the last state "
              f"(page age then {shown_age})")
    finally:
        os.kill(stack.service.pid, signal.SIGCONT)
    # the service resumes on its own (it restarts the control program that its freeze starved)
    _wait_live(page, stack, 20.0)
    assert stack.service.proc.poll() is None, stack.diagnostics()


def test_the_stop_button_stops_the_arm_and_the_service(stack, page, shots):
    _wait_live(page, stack, 60.0)
    page.wait_for_selector("#btn-stop", state="visible", timeout=10_000)
    assert wait_for(stack.arm.moving_now, 30.0), f"the arm never moved\n{stack.diagnostics()}"
    before = len(stack.service.events())
    clicked_s = time.monotonic()
    page.click("#btn-stop")
    # the arm: its joint speeds go to zero and stay there
    try:
        status = stack.service.wait(10.0)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the service did not exit within 10 s of STOP\n{stack.diagnostics()}\n"
                    f"--- its threads\n{stack.service.dump_stacks()}")
    page.wait_for_timeout(1000)  # watch the arm for a while after the service has gone
    at_rest_s = stack.arm.first_at_rest_after(clicked_s)
    assert at_rest_s is not None and at_rest_s - clicked_s < 2.0, (
        f"arm at rest {None if at_rest_s is None else round(at_rest_s - clicked_s, 3)} s after STOP; "
        f"speeds {stack.arm.speeds(clicked_s, clicked_s + 1.0)[::10]}")
    assert max(stack.arm.speeds(clicked_s - 0.15, clicked_s)) > MOVING_RAD_S  # it was moving at the click
    # the service: the stop event with its cause, the task ended, exit status 0
    assert status == 0, f"exit {status}\n{stack.diagnostics()}"
    events = stack.service.events()[before:]
    kinds = [(e["kind"], e["message"]) for e in events]
    stop = [e for e in events if e["kind"] == "stop"]
    assert len(stop) == 1 and stop[0]["message"] == "stop command", kinds
    # the run record names the sender that the transport authenticated (the key's identity)
    received = [e for e in events if e["kind"] == "command"]
    assert [(e["data"]["command"], e["data"]["sender"]) for e in received] == [("stop", OPERATOR)], kinds
    assert any(k == "stopped" and "stopped by command" in m for k, m in kinds), kinds
    assert kinds[-1][0] == "exit", kinds
    summary = stack.service.summary()
    assert summary["end_reason"] == "stop command" and summary["exit_status"] == 0, summary
    assert summary["task_state"] == "stopped" and summary["failure"] == "stopped by command", summary
    # the page: the command went out, the service answered, then its session closed
    page.wait_for_function(
        f"document.getElementById('cmd-result').textContent.includes('sent stop to {stack.robot}')",
        timeout=5000)
    page.wait_for_function("document.getElementById('events').textContent.includes('received stop')",
                           timeout=5000)
    page.wait_for_function("document.getElementById('events').textContent.includes('stop command')",
                           timeout=5000)
    page.wait_for_function("document.getElementById('alive-badge').textContent === 'offline'", timeout=5000)
    assert text_of(page, "data-badge") == "stale"
    shots(page, "stopped")
    stop_logged_s = _logged_at(stack.service, "stop") + stack.arm.mono_minus_wall_s
    # the page, its server and Zenoh take part of the time on this loaded machine; the arm, little.
    # The arm may already be at rest when the stop is logged: a loop that stalls on a loaded
    # machine sends no speedj, and each one expires after rtde.speedj_time_s (fail closed);
    # from the stop on it must stay at rest.
    assert clicked_s < stop_logged_s, (clicked_s, stop_logged_s, at_rest_s)
    assert at_rest_s - stop_logged_s < 0.5, f"arm at rest {at_rest_s - stop_logged_s:.3f} s after the stop"
    print(f"arm at rest {1e3 * (at_rest_s - clicked_s):.0f} ms after the click: the service's stop "
          f"{1e3 * (stop_logged_s - clicked_s):.0f} ms after the click, the arm at rest "
          f"{1e3 * (at_rest_s - stop_logged_s):.0f} ms after that")


def _logged_at(service: ServiceProcess, kind: str) -> float:
    """The wall time [s] of the service's first JSON log line of event ``kind``."""
    for line in service.stderr_path.read_text(errors="replace").splitlines():
        if line.startswith("{") and f'"kind": "{kind}"' in line:
            return datetime.datetime.fromisoformat(json.loads(line)["t"]).timestamp()
    raise AssertionError(f"no {kind} event in the service's log")
