"""`vscbf run` under a fake systemd: the sd_notify datagrams that reach ``$NOTIFY_SOCKET``.

The service runs as a subprocess in mock-robot mode (config/sim.toml on free ports, the
mock robot started by the service) with ``NOTIFY_SOCKET`` pointing at a datagram socket
of this test, which records every datagram with its sender's pid (``SO_PASSCRED``: the
unit's ``NotifyAccess=main`` accepts only the main process). The task is cut short
(1.5 s of excitation, a grasp servo that cannot converge in 3 s) so that ``--once`` ends
in ``failed`` quickly; the documented status for that is 1.
"""

from __future__ import annotations

import itertools
import signal
import socket
import statistics
import struct
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from service_process import VSCBF, ServiceProcess, SimConfig, listening, unique_name, wait_for

#: the unit's WatchdogSec=2s: the service must ping every 1 s
WATCHDOG_USEC = 2_000_000
PING_S = WATCHDOG_USEC / 2e6
#: the longest a phase change's STATUS= may take to arrive [s] (well under PING_S)
STATUS_LAG_S = 0.2

pytestmark = pytest.mark.skipif(not VSCBF.exists(), reason="the venv's vscbf entry point is absent")


@dataclass(frozen=True)
class Datagram:
    t_s: float  # host monotonic, when received
    pid: int
    fields: tuple[tuple[str, str], ...]

    def get(self, key: str) -> str | None:
        return next((v for k, v in self.fields if k == key), None)


class FakeSystemd:
    """An AF_UNIX datagram socket that records what is sent to it, as systemd's notify socket."""

    def __init__(self, directory: Path):
        self.path = str(directory / "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.sock.settimeout(0.1)
        self.datagrams: list[Datagram] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-systemd", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        creds = struct.calcsize("3i")
        while not self._stop.is_set():
            try:
                data, ancillary, _flags, _addr = self.sock.recvmsg(4096, socket.CMSG_SPACE(creds))
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.monotonic()
            pid = -1
            for level, kind, payload in ancillary:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    pid = struct.unpack("3i", payload[:creds])[0]
            fields = tuple(tuple(line.split("=", 1)) for line in data.decode().split("\n") if "=" in line)
            with self._lock:
                self.datagrams.append(Datagram(now, pid, fields))  # type: ignore[arg-type]

    def snapshot(self) -> list[Datagram]:
        with self._lock:
            return list(self.datagrams)

    def with_key(self, key: str) -> list[Datagram]:
        return [d for d in self.snapshot() if d.get(key) is not None]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


@pytest.fixture
def systemd() -> Iterator[FakeSystemd]:
    # A short directory of its own: AF_UNIX paths are limited to 107 bytes.
    with tempfile.TemporaryDirectory(prefix="vscbf-notify-") as d:
        fake = FakeSystemd(Path(d))
        try:
            yield fake
        finally:
            fake.close()


def _short_task(tmp_path: Path) -> SimConfig:
    return SimConfig(tmp_path, unique_name("sdnotify"), {
        "loop": {"excitation_s": 1.5},
        # a goal no servo reaches: servo_grasp fails after servo_timeout_s
        "task": {"goal_px": 1e-6, "servo_timeout_s": 3.0},
    })


def _service(tmp_path: Path, systemd: FakeSystemd, *, once: bool) -> ServiceProcess:
    return ServiceProcess(_short_task(tmp_path), tmp_path / "run", once=once,
                          env={"NOTIFY_SOCKET": systemd.path, "WATCHDOG_USEC": str(WATCHDOG_USEC)})


def test_ready_watchdog_status_and_stopping_reach_the_notify_socket(tmp_path, systemd):
    with _service(tmp_path, systemd, once=True) as svc:
        try:
            status = svc.wait(60.0)
        except Exception:
            pytest.fail(f"the service did not end within 60 s\n{svc.logs()}")
    got = systemd.snapshot()
    logs = svc.logs()
    assert status == 1, f"--once of a failed task must exit 1, got {status}\n{logs}"
    assert got, f"nothing reached NOTIFY_SOCKET\n{logs}"
    # NotifyAccess=main: every datagram from the service's own pid, none from the mock robot it started
    assert {d.pid for d in got} == {svc.pid}, ({d.pid for d in got}, svc.pid)

    # READY=1 first, with the task's state
    first = got[0]
    assert first.get("READY") == "1", first
    assert first.get("STATUS") == "running: excite", first

    # STOPPING=1 last, with why; nothing (no WATCHDOG=1) after it
    stopping = [i for i, d in enumerate(got) if d.get("STOPPING") == "1"]
    assert stopping == [len(got) - 1], [d.fields for d in got[-3:]]
    last_status = got[-1].get("STATUS") or ""
    assert last_status.startswith("stopping: servo_grasp: not converged in 3 s"), last_status

    # WATCHDOG=1 at half of WATCHDOG_USEC while healthy: between READY and the task's end
    pings = [d.t_s for d in got if d.get("WATCHDOG") == "1"]
    failed_at = next(d.t_s for d in got if (d.get("STATUS") or "").startswith("failed"))
    healthy_s = failed_at - first.t_s
    gaps = [b - a for a, b in itertools.pairwise(pings)]
    print(f"watchdog: {len(pings)} pings over {healthy_s:.2f} s healthy; gaps [s]: "
          + ", ".join(f"{g:.3f}" for g in gaps))
    assert len(pings) >= int(healthy_s / PING_S) - 1 >= 3, (len(pings), healthy_s)
    assert pings[0] - first.t_s < PING_S, "the first ping comes within one interval of READY"
    assert min(gaps) >= PING_S - 0.02, f"pinged faster than every {PING_S} s: {min(gaps):.3f} s"
    assert PING_S - 0.02 <= statistics.median(gaps) <= PING_S + 0.1, gaps
    # systemd kills after WATCHDOG_USEC without a ping: a healthy run never comes near it
    assert max(gaps) < 0.8 * WATCHDOG_USEC / 1e6, f"a {max(gaps):.3f} s gap between pings"

    # STATUS= follows the task: it starts in excite and ends in failed, in order
    statuses = [d.get("STATUS") or "" for d in got if d.get("STATUS") is not None]
    assert statuses[0] == "running: excite"
    assert any(s.startswith("failed") for s in statuses), statuses
    events = {e["kind"] for e in svc.events()}
    assert {"started", "failed", "exit"} <= events, events
    if "fault" in events:  # faults (frames_stale under load) show in STATUS and clear again
        assert any(" fault: " in s for s in statuses), statuses


def test_status_follows_each_phase_change_at_once(tmp_path, systemd):
    with _service(tmp_path, systemd, once=True) as svc:
        try:
            svc.wait(60.0)
        except Exception:
            pytest.fail(f"the service did not end within 60 s\n{svc.logs()}")
    got = systemd.snapshot()
    events = svc.events()
    # service time (events' t_s) on this host's monotonic clock: READY=1 goes out with "started"
    started = next(e for e in events if e["kind"] == "started")
    offset_s = got[0].t_s - started["t_s"]
    changes = [e for e in events if e["kind"] in ("phase", "failed", "done")]
    assert [e["data"]["phase"] for e in changes][:2] == ["excite", "servo_grasp"], changes
    # A fault or a recovery also sends STATUS= (naming the phase): a change with one close by
    # cannot tell, so it is not judged.
    others = [e["t_s"] for e in events if e["kind"] in ("fault", "recovered")]
    judged = [c for c in changes[1:] if not any(c["t_s"] - 0.002 <= t <= c["t_s"] + 0.05 for t in others)]
    if not any(c["data"]["phase"] == "servo_grasp" for c in judged):
        pytest.skip("a fault came with the change to servo_grasp")
    for change in judged:
        phase, at_s = change["data"]["phase"], offset_s + change["t_s"]
        # "at once": sent in the cycle of the change, not with the next watchdog ping (PING_S
        # later). Both ends are timed by busy processes on a shared machine, and the clock offset
        # comes from READY=1's own arrival (itself late by up to that much): ±0.2 s of slack.
        naming = [d.t_s - at_s for d in got if (d.get("STATUS") or "").split(" ")[0] == phase]
        assert any(abs(lag) <= STATUS_LAG_S for lag in naming), (
            f"no STATUS= naming {phase} within {STATUS_LAG_S * 1e3:.0f} ms of the change "
            f"({at_s - got[0].t_s:.2f} s after READY); those naming it came at "
            f"{[round(lag * 1e3, 1) for lag in naming]} ms; "
            f"STATUS= lines: {[d.get('STATUS') for d in got if d.get('STATUS') is not None]}")


@pytest.mark.parametrize(("once", "expected"), [(False, 0), (True, 128 + signal.SIGTERM)])
def test_sigterm_sends_stopping_and_exits_with_the_documented_status(tmp_path, systemd, once, expected):
    with _service(tmp_path, systemd, once=once) as svc:
        assert wait_for(lambda: bool(systemd.with_key("READY")), 60.0), f"no READY=1\n{svc.logs()}"
        ready_s = systemd.with_key("READY")[0].t_s
        # healthy and pinging before the signal
        assert wait_for(lambda: len(systemd.with_key("WATCHDOG")) >= 2, 5.0), svc.logs()
        rtde_port = svc.config.rtde_port
        assert listening(rtde_port), "the mock robot that the service started"
        sent_s = time.monotonic()
        svc.signal(signal.SIGTERM)
        try:
            status = svc.wait(15.0)  # the unit's TimeoutStopSec
        except Exception:
            pytest.fail(f"no exit within 15 s of SIGTERM\n{svc.logs()}")
        exited_s = time.monotonic()
    got = systemd.snapshot()
    assert status == expected, f"{status} != {expected}\n{svc.logs()}"
    stopping = [d for d in got if d.get("STOPPING") == "1"]
    assert len(stopping) == 1 and stopping[0] is got[-1], [d.fields for d in got[-3:]]
    assert stopping[0].get("STATUS") == "stopping: signal SIGTERM", stopping[0]
    assert sent_s < stopping[0].t_s < exited_s
    assert not any(d.get("WATCHDOG") for d in got if d.t_s > stopping[0].t_s)
    assert ready_s < sent_s
    stop = [e for e in svc.events() if e["kind"] == "stop"]
    assert [e["message"] for e in stop] == ["signal SIGTERM"], stop
    assert not listening(rtde_port), "the service stopped the mock robot it started"
    print(f"SIGTERM: STOPPING=1 after {1e3 * (stopping[0].t_s - sent_s):.0f} ms, "
          f"exit {status} after {exited_s - sent_s:.2f} s")
