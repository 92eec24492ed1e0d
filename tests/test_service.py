"""The service in mock-robot mode: faults, each stopped in time, published, logged and recorded.

For each fault the test checks the issue's contract: a stop reaches the robot within one
robot period of the service's detection and within 100 ms of the fault; the event is
published (telemetry) and logged with its cause; the run record is intact; the service
recovers or exits as its module docstring documents.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from service_harness import Harness, free_port

from vscbf_service.record.run_record import load_run_record
from vscbf_service.runtime.camera_thread import FrameSlot
from vscbf_service.runtime.service import EXIT_PROTECTIVE_STOP, EXIT_ROBOT_LOST

FRAME_PERIOD_S = 1.0 / 30.0
#: the mock's e-Series period [s]
ROBOT_PERIOD_S = 0.002


class RecordingTelemetry:
    """Stands in for the TelemetryPublisher: keeps what the service publishes."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, dict[str, Any]]] = []
        self.states = 0
        self.commands: list[Any] = []
        self.audit: list[dict[str, Any]] = []

    def publish_event(self, kind: str, message: str = "", **kw: Any) -> bool:
        self.events.append((kind, message, kw))
        return True

    def publish_state(self, step: Any, extra: Any) -> bool:
        self.states += 1
        return True

    def image_due(self) -> bool:
        return False

    def publish_image(self, *a: Any, **k: Any) -> bool:
        return True

    def set_status(self, **fields: Any) -> None:
        pass

    def set_config(self, cfg: Any) -> None:
        pass

    def take_audit(self) -> list[dict[str, Any]]:
        out, self.audit = self.audit, []
        return out

    def poll_command(self) -> Any:
        return self.commands.pop(0) if self.commands else None

    def take_clear_memory(self) -> bool:
        asked, self.clear_memory = getattr(self, "clear_memory", False), False
        return asked


@pytest.fixture
def harness(tmp_path):
    h = Harness(tmp_path)
    h.telemetry = RecordingTelemetry()
    h.service.telemetry = h.telemetry  # type: ignore[assignment]
    yield h
    h.close()


def moving(h: Harness) -> bool:
    return h.service.stats.cycles > 15 and h.service._moving and h.service.fault is None


def fault_event(h: Harness, kind: str, after_s: float = -math.inf) -> dict[str, Any]:
    """The first published fault event of ``kind`` detected after host time ``after_s``.

    The service sets its fault, then publishes the event: waited for (at most 1 s).
    """
    t0 = h.service._t0
    deadline = time.monotonic() + 1.0
    while True:
        published = [kw for k, _m, kw in list(h.telemetry.events) if k == "fault"
                     and kw["data"].get("fault") == kind and t0 + kw["data"]["detected_s"] >= after_s]
        if published or time.monotonic() > deadline:
            break
        time.sleep(0.002)
    assert published, f"no published fault event {kind}: {[e[:2] for e in h.telemetry.events]}"
    return published[0]["data"]


def check_stop_timing(h: Harness, kind: str, fault_s: float) -> dict[str, float]:
    """A stop was sent ≤ 1 robot period after detection and reached the robot ≤ 100 ms after the fault."""
    data = fault_event(h, kind, after_s=fault_s - FRAME_PERIOD_S)
    t0 = h.service._t0
    detected = t0 + data["detected_s"]
    # the service sets its fault after sending the stop; the mock's receiver thread may not
    # have read it yet, so wait (bounded) for its arrival, whose time is what is asserted
    deadline = time.monotonic() + 1.0
    while (stop := h.stops.first_after(detected - 1e-6)) is None and time.monotonic() < deadline:
        time.sleep(0.002)
    assert stop is not None, f"no stop reached the robot within 1 s of the {kind} detection"
    from_fault = stop[0] - fault_s  # until the robot has it
    from_detection = data["stop_sent_s"] - data["detected_s"]  # until the service sent it
    assert from_fault <= 0.100, f"{kind}: stop reached the robot {from_fault * 1e3:.1f} ms after the fault"
    assert from_detection <= ROBOT_PERIOD_S, f"{kind}: sent {from_detection * 1e3:.2f} ms after detection"
    assert from_fault >= 0.0
    return {"fault_to_robot_ms": from_fault * 1e3, "detection_to_sent_ms": from_detection * 1e3,
            "detection_to_robot_ms": (stop[0] - detected) * 1e3}


def check_record(h: Harness) -> None:
    rec = load_run_record(h.run_dir)
    assert rec.t_s.size == h.service.stats.cycles > 0
    assert np.all(np.diff(rec.t_s) > 0)
    events = h.events()
    assert events[-1]["kind"] == "exit"


# ----------------------------------------------------------------------------- unit


def test_the_frame_slot_keeps_the_newest_frame_and_counts_the_ones_never_taken():
    slot = FrameSlot()
    assert slot.take(0.01) is None
    slot.put("a", 1.0)  # type: ignore[arg-type]
    slot.put("b", 2.0, (0.1,) * 6)  # type: ignore[arg-type]
    assert slot.take(0.01) == ("b", 2.0, (0.1,) * 6)
    assert slot.dropped == 1 and slot.received == 2
    assert slot.take(0.01) is None
    slot.wake()
    assert slot.take(1.0) is None  # woken without a frame


# ----------------------------------------------------------------------------- faults


def test_frames_that_stop_stop_the_arm_and_the_loop_resumes_when_they_return(harness, caplog):
    h = harness.start()
    h.wait_for(lambda: moving(h), 40, "the arm moving in the excitation")
    with caplog.at_level(logging.INFO, logger="vscbf.service"):
        h.camera.freeze.set()
        h.wait_for(lambda: h.service.fault is not None, 2, "the frames_stale fault")
        assert h.service.fault.kind == "frames_stale"
        due = h.camera.last_frame_s + FRAME_PERIOD_S  # the first frame that did not come
        timing = check_stop_timing(h, "frames_stale", due)
        time.sleep(0.3)
        h.camera.freeze.clear()
        h.wait_for(lambda: moving(h), 10, "the loop moving again")
    assert any(r.getMessage().startswith("fault: no frame for") for r in caplog.records)
    assert any(k == "recovered" for k, _m, _kw in h.telemetry.events)
    h.service.request_stop("end of test")
    h.join()
    check_record(h)
    print("frames stop:", timing)


def test_markers_leaving_the_image_stop_the_arm_in_a_servo_phase(harness):
    h = harness.start()
    h.wait_for(lambda: h.service.task.phase == "servo_grasp" and moving(h), 40, "the grasp servo")
    h.camera.blank = True
    h.wait_for(lambda: h.service.fault is not None, 2, "the target_lost fault")
    assert h.service.fault.kind == "target_lost"
    timing = check_stop_timing(h, "target_lost", h.camera.fault_s["blank"] - FRAME_PERIOD_S)
    cause = fault_event(h, "target_lost")
    assert "target not measured (lost)" in [m for k, m, _ in h.telemetry.events if k == "fault"][-1]
    assert cause["task_state"] == "servo_grasp"
    h.camera.blank = False
    h.wait_for(lambda: moving(h), 10, "the servo moving again")
    h.service.request_stop("end of test")
    h.join()
    check_record(h)
    rec = load_run_record(h.run_dir)
    stopped = [i for i, r in enumerate(rec.reason) if "target not measured" in r]
    assert stopped and np.all(rec.u[stopped] == 0.0)  # those cycles commanded nothing
    print("markers leave:", timing)


def test_invalid_depth_over_an_obstacle_stops_the_arm(harness):
    h = harness.start()
    # an obstacle in view: wait for a cycle that measured one
    h.wait_for(lambda: moving(h) and h.service.stats.min_h < math.inf, 40, "an obstacle in view")
    seen = h.service.core.obstacles
    assert seen, "no obstacle seen"
    name = next(iter(seen))
    marker = next(i for i, n in h.service.obstacle_names.items() if n == name)
    h.camera.nan_depth_over = marker
    h.wait_for(lambda: h.service.fault is not None, 2, "the invalid_depth fault")
    assert h.service.fault.kind == "invalid_depth"
    assert name in h.service.fault.cause
    timing = check_stop_timing(h, "invalid_depth", h.camera.fault_s["nan_depth"] - FRAME_PERIOD_S)
    h.camera.nan_depth_over = None
    h.wait_for(lambda: moving(h), 10, "moving again with valid depth")
    h.service.request_stop("end of test")
    h.join()
    check_record(h)
    print("invalid depth:", timing)


def test_the_periodic_whole_frame_marker_searches_run_off_the_control_path(harness):
    # service.marker_search = background (the default): the loop tracks markers in their
    # regions and searches a whole frame only when a tracked one is not found there; the
    # obstacles entering the view are found by the worker, and measured by the loop
    h = harness.start()
    assert h.service.marker_search is not None
    h.wait_for(lambda: h.service.stats.cycles > 90 and h.service.stats.min_h < math.inf, 60,
               "90 cycles with an obstacle measured")
    cycles = h.service.stats.cycles
    in_loop = h.service.perception.whole_frame_searches
    background = h.service.marker_search.searches
    print(f"{cycles} cycles: {in_loop} whole-frame searches in the loop, {background} in the background")
    assert background >= cycles // 3 - 5  # every search_every-th frame (a few superseded at most)
    assert in_loop <= 1 + cycles // 10, "inline would search every third frame in the loop"
    assert h.service.marker_search.error == ""
    h.service.request_stop("test over")
    assert h.join() == (1 if h.service.once else 0)  # stopped before the task was done
    assert not h.service.marker_search._thread.is_alive()
    summary = json.loads((h.run_dir / "summary.json").read_text())
    assert summary["background_searches"] >= background
    assert summary["loop_whole_frame_searches"] >= in_loop


def test_a_dropped_rtde_connection_stops_the_arm_out_of_band_and_exits_3(harness):
    h = harness.start()
    h.wait_for(lambda: moving(h), 40, "the arm moving")
    t_fault = time.monotonic()
    assert h.mock.rtde.drop_clients("test: cable pulled") == 1
    status = h.join()
    assert status == EXIT_ROBOT_LOST
    lost = [kw["data"] for k, _m, kw in h.telemetry.events if k == "robot_lost"]
    assert lost and lost[0]["stop"] == "secondary interface"
    stop = h.stops.first_after(t_fault)
    assert stop is not None and stop[1] == "stop_program"
    assert stop[0] - t_fault <= 0.100
    detected = h.service._t0 + lost[0]["stop_sent_s"] - lost[0]["detection_to_stop_ms"] / 1e3
    assert stop[0] - detected <= 5 * ROBOT_PERIOD_S  # a new TCP connection to 30002 and the program
    assert h.mock.controller.stop_programs == 1
    check_record(h)
    print("rtde drop:", {"from_fault_ms": (stop[0] - t_fault) * 1e3})


def test_a_protective_stop_stops_the_task_and_once_exits_4(harness):
    h = harness.start()
    h.wait_for(lambda: moving(h), 40, "the arm moving")
    t_fault = time.monotonic()
    h.mock.controller.trigger_protective_stop("test: collision detected")
    status = h.join()
    assert status == EXIT_PROTECTIVE_STOP
    assert h.service.task.phase == "failed" and "protective stop" in h.service.task.failure
    timing = check_stop_timing(h, "protective_stop", t_fault)
    check_record(h)
    print("protective stop:", timing)


def test_pause_and_resume_commands_hold_the_arm_and_stop_always_wins(harness):
    from vscbf_service.telemetry import Command

    h = harness.start()
    h.wait_for(lambda: moving(h), 40, "the arm moving")
    h.telemetry.commands.append(Command.PAUSE)
    h.wait_for(lambda: h.service.paused, 2, "paused")
    n = len(h.stops.times)
    h.wait_for(lambda: len(h.stops.times) >= n, 1, "a stop")
    assert not h.service._moving
    h.telemetry.commands.append(Command.RESUME)
    h.wait_for(lambda: moving(h), 5, "moving after resume")
    h.telemetry.commands += [Command.PAUSE, Command.STOP, Command.RESUME]
    status = h.join()
    assert status == 1  # --once and the task was not done
    assert h.service.task.phase == "stopped" and h.service.task.failure == "stopped by command"


UNAUTHENTICATED = "unauthenticated: commands go on vscbf/ur3/cmd/<identity>"
NOT_A_COMMAND = "not pause, resume, stop, start or clear_memory"


def test_every_command_and_its_sender_is_in_the_run_record_and_the_journal(harness, caplog):
    from vscbf_service.telemetry import Command

    h = harness.start()
    h.wait_for(lambda: moving(h), 10, "moving")
    with caplog.at_level(logging.INFO, logger="vscbf.service"):
        h.telemetry.audit += [{"command": "pause", "sender": "operator-alice", "accepted": True},
                              {"count": 37, "senders": {"operator-alice": 7}, "accepted": False,
                               "reasons": {UNAUTHENTICATED: 30, NOT_A_COMMAND: 7}}]
        h.telemetry.commands.append(Command.PAUSE)
        h.wait_for(lambda: h.service.paused, 2, "paused")
        h.telemetry.commands.append(Command.STOP)
        h.join()
    events = h.events()
    cmd = next(e for e in events if e["kind"] == "command")
    assert cmd["data"]["sender"] == "operator-alice" and cmd["data"]["command"] == "pause"
    refused = next(e for e in events if e["kind"] == "commands_refused")
    assert refused["data"]["count"] == 37 and refused["level"] == "warning"
    assert refused["data"]["reasons"][UNAUTHENTICATED] == 30
    assert refused["data"]["senders"] == {"operator-alice": 7}
    assert refused["message"] == \
        f"37 command(s) refused: 30 {UNAUTHENTICATED}; 7 not pause, resume, stop, start or clear_memory"
    assert any("received pause from operator-alice" in r.getMessage() for r in caplog.records)
    # Not published again: the publisher has put it on telemetry already.
    assert not [k for k, _, _ in h.telemetry.events if k in ("command", "commands_refused")]


def _in_the_loop(tmp_path: Path, probe: Any, **service: Any) -> tuple[Any, list[str]]:
    """``probe()`` called on the loop's thread in its first cycle; with the realtime events."""
    h = Harness(tmp_path, **service)
    h.telemetry = RecordingTelemetry()
    h.service.telemetry = h.telemetry  # type: ignore[assignment]
    seen: list[Any] = []
    cycle = h.service._cycle

    def spy(*args: Any) -> None:
        if not seen:
            seen.append(probe())
        cycle(*args)

    h.service._cycle = spy  # type: ignore[method-assign]
    try:
        h.start()
        h.wait_for(lambda: bool(seen), 30, "a cycle")
        return seen[0], [m for k, m, _ in h.telemetry.events if k == "realtime"]
    finally:
        h.close()


def test_the_loop_thread_asks_for_real_time_priority_and_reports_the_outcome(tmp_path):
    policy, rt = _in_the_loop(tmp_path, lambda: os.sched_getscheduler(0), realtime_priority=5)
    assert len(rt) == 1
    if rt[0].startswith("control loop at SCHED_FIFO priority 5"):
        assert policy == os.SCHED_FIFO  # the loop's thread
        assert os.sched_getscheduler(0) != os.SCHED_FIFO  # not this (the test's) thread
    else:  # no CAP_SYS_NICE / RLIMIT_RTPRIO here: refused, and said so
        assert "refused" in rt[0] and policy != os.SCHED_FIFO


def test_the_loop_thread_is_pinned_to_its_cpus(tmp_path):
    cpu = min(os.sched_getaffinity(0))
    before = os.sched_getaffinity(0)
    affinity, rt = _in_the_loop(tmp_path, lambda: os.sched_getaffinity(0), loop_cpus=(cpu,))
    assert affinity == {cpu}  # the loop's thread
    assert os.sched_getaffinity(0) == before  # not this (the test's) thread
    assert [m for m in rt if "CPU" in m] == [f"control loop pinned to CPUs [{cpu}]"]


def test_a_cpu_list_that_is_not_a_set_of_cpu_numbers_is_refused():
    from vscbf_service.config import config_from_mapping
    from vscbf_service.errors import ConfigError

    for cpus in ([1, 1], [-1]):
        with pytest.raises(ConfigError, match=r"service\.loop_cpus"):
            config_from_mapping({"service": {"loop_cpus": cpus}})
    assert config_from_mapping({"service": {"loop_cpus": [0, 2]}}).service.loop_cpus == (0, 2)


# ----------------------------------------------------------------------------- the process


def _service_config(tmp: Path, mock: Any, **extra: str) -> Path:
    repo = Path(__file__).resolve().parent.parent
    text = (
        f'extends = "{repo / "config" / "sim.toml"}"\n'
        f"[rtde]\nrtde_port = {mock.rtde_port}\nsecondary_port = {mock.secondary_port}\n"
        f"dashboard_port = {mock.dashboard_port}\n"
        f'[service]\nstart_mock_robot = false\nrun_dir = "{tmp}"\n'
        f'[telemetry]\nrobot = "t{os.getpid()}"\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
    )
    for section, body in extra.items():
        if f"[{section}]\n" in text:  # a table given once: its keys go under the existing header
            text = text.replace(f"[{section}]\n", f"[{section}]\n{body}\n", 1)
        else:
            text += f"[{section}]\n{body}\n"
    path = tmp / "service.toml"
    path.write_text(text)
    return path


@pytest.fixture
def mock_robot():
    from service_harness import RegisterMap, StopLog

    from sim.mock_robot.kinematic import KinematicBackend
    from sim.mock_robot.server import MockRobot, MockRobotConfig

    mock = MockRobot(MockRobotConfig(rtde_port=0, secondary_port=0, realtime_port=0, dashboard_port=0,
                                     start_running=True), KinematicBackend).start()
    mock.stop_log = StopLog(mock, RegisterMap(24))
    yield mock
    mock.stop()


def _start_service(config: Path, run_dir: Path, *args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.Popen(
        [sys.executable, "-m", "vscbf_service.cli", "run", "--config", str(config), "--run-dir", str(run_dir),
         *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )


def _wait_for_event(run_dir: Path, kind: str, proc: subprocess.Popen[str], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        path = run_dir / "events.jsonl"
        if path.exists() and any(json.loads(line)["kind"] == kind
                                 for line in path.read_text().splitlines() if line.endswith("}")):
            return
        if proc.poll() is not None:
            tail = proc.stderr.read()[-3000:] if proc.stderr else ""
            raise AssertionError(f"service exited {proc.returncode} before {kind}: {tail}")
        time.sleep(0.05)
    raise AssertionError(f"no {kind} event within {timeout_s} s")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_stop_the_arm_and_exit_cleanly(tmp_path, mock_robot, sig):
    run_dir = tmp_path / "run"
    proc = _start_service(_service_config(tmp_path, mock_robot), run_dir)
    try:
        _wait_for_event(run_dir, "phase", proc, 60)
        time.sleep(1.0)  # in the excitation, moving
        t_sig = time.monotonic()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    stop = mock_robot.stop_log.first_after(t_sig)
    assert stop is not None and stop[0] - t_sig <= 0.100, stop
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    stops = [e for e in events if e["kind"] == "stop"]
    assert stops and stops[0]["message"] == f"signal {sig.name}"
    assert events[-1]["kind"] == "exit"
    assert any(f"signal {sig.name}" in line for line in err.splitlines())  # logged with its cause
    assert (run_dir / "summary.json").exists() and load_run_record(run_dir).t_s.size > 0
    assert "vscbf run:" in out  # the short summary


def test_a_bad_config_is_refused_before_anything_moves(tmp_path, mock_robot):
    path = _service_config(tmp_path, mock_robot, filter='mode = "fast"')
    proc = _start_service(path, tmp_path / "run", "--once")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "filter.mode" in err and "'exact', 'paper', 'off'" in err
    assert mock_robot.rtde.streaming_clients == 0 and not mock_robot.stop_log.times
    bad_toml = tmp_path / "broken.toml"
    bad_toml.write_text("[loop\nrate_hz = 30\n")
    proc = _start_service(bad_toml, tmp_path / "run2", "--once")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "not valid TOML" in err


def test_a_killed_service_loses_at_most_the_last_second_of_its_run_record(tmp_path, mock_robot):
    import datetime as dt

    run_dir = tmp_path / "run"
    proc = _start_service(_service_config(tmp_path, mock_robot), run_dir)
    try:
        _wait_for_event(run_dir, "phase", proc, 60)
        time.sleep(3.0)
        killed_wall = time.time()
        proc.kill()  # SIGKILL: no handler, no flush, no summary
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert not (run_dir / "summary.json").exists()
    started = next(json.loads(line) for line in err.splitlines()
                   if line.startswith("{") and json.loads(line).get("kind") == "started")
    started_wall = dt.datetime.fromisoformat(started["t"]).timestamp()
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()
              if line.endswith("}")]
    started_t_s = next(e["t_s"] for e in events if e["kind"] == "started")  # service time [s]
    rec = load_run_record(run_dir)  # a line cut short by the kill is skipped
    assert rec.t_s.size > 30
    killed_t_s = started_t_s + (killed_wall - started_wall)  # the kill, in service time
    assert rec.t_s[-1] >= killed_t_s - 1.0, (rec.t_s[-1], killed_t_s)


def test_the_obstacle_memory_publishes_its_events(harness):
    core = harness.service.core
    core.cfg = dataclasses.replace(core.cfg, workspace=dataclasses.replace(core.cfg.workspace,
                                                                           remember_obstacles=True))
    h = harness.start()

    def remembered() -> list[Any]:
        return [kw for k, _m, kw in list(h.telemetry.events) if k == "obstacle_remembered"]

    h.wait_for(lambda: bool(remembered()), 40, "an obstacle remembered")
    names = {kw["data"]["obstacle"] for kw in remembered()}
    assert names <= set(h.service.obstacle_names.values()) and names
    assert names <= {r.name for r in core.memory.remembered}
    # the operator's clear_memory command forgets them, with an event each
    h.telemetry.clear_memory = True

    def cleared() -> set[str]:
        return {kw["data"]["obstacle"] for k, _m, kw in list(h.telemetry.events) if k == "obstacle_cleared"}

    h.wait_for(lambda: bool(cleared()), 5, "the memory cleared")
    h.service.request_stop("end of test")
    h.join()
    assert names <= cleared()
    kinds = {e["kind"] for e in h.events()}  # in the run record too
    assert {"obstacle_remembered", "obstacle_cleared"} <= kinds


# ----------------------------------------------------------------------------- no motion without an operator


def _write_run(root: Path, name: str, *events: dict[str, Any]) -> Path:
    run = root / name
    run.mkdir(parents=True)
    (run / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    return run


def test_a_service_after_an_abnormal_exit_comes_up_held_and_once_never_does(tmp_path):
    from vscbf_service.config import config_dir, load_config
    from vscbf_service.runtime.run_cli import hold_reason

    cfg = load_config(config_dir() / "sim.toml")
    current = tmp_path / "c-now"
    assert hold_reason(cfg, current, once=False) is None  # the first run
    _write_run(tmp_path, "a-killed", {"kind": "started"}, {"kind": "phase"})  # SIGKILL: no exit event
    why = hold_reason(cfg, current, once=False)
    assert why is not None and "a-killed" in why and "without an exit event" in why
    assert hold_reason(cfg, current, once=True) is None  # --once: the operator at the prompt
    import os as _os
    import time as _time
    _write_run(tmp_path, "b-lost", {"kind": "exit", "data": {"exit_status": 3, "clean": False}})
    _os.utime(tmp_path / "b-lost" / "events.jsonl", (_time.time() + 5, _time.time() + 5))
    why = hold_reason(cfg, current, once=False)
    assert why is not None and "status 3" in why
    _write_run(tmp_path, "d-clean", {"kind": "exit", "data": {"exit_status": 0, "clean": True}})
    _os.utime(tmp_path / "d-clean" / "events.jsonl", (_time.time() + 10, _time.time() + 10))
    assert hold_reason(cfg, current, once=False) is None  # a clean stop: the next run may go
    import dataclasses
    held_cfg = dataclasses.replace(cfg, service=dataclasses.replace(cfg.service, start_held=True))
    assert "start_held" in (hold_reason(held_cfg, current, once=False) or "")


def test_a_service_restarted_after_sigkill_holds_the_arm_until_vscbf_start(tmp_path, mock_robot):
    path = _service_config(tmp_path, mock_robot)
    first = _start_service(path, tmp_path / "run1")
    try:
        _wait_for_event(tmp_path / "run1", "phase", first, 60)
        first.kill()  # SIGKILL, as systemd's watchdog or an OOM kill would
        first.communicate(timeout=30)
    finally:
        if first.poll() is None:
            first.kill()
    run2 = tmp_path / "run2"
    second = _start_service(path, run2)
    try:
        _wait_for_event(run2, "held", second, 60)
        t_held = time.monotonic()
        time.sleep(0.5)
        while time.monotonic() - t_held < 3.0 and load_run_record(run2).t_s.size < 20:
            time.sleep(0.1)
        rec = load_run_record(run2)
        assert rec.t_s.size >= 10  # the loop runs: perception, telemetry, the record
        assert np.all(rec.u == 0.0)  # but nothing moves
        events = [json.loads(line) for line in (run2 / "events.jsonl").read_text().splitlines()]
        held = next(e for e in events if e["kind"] == "held")
        assert "run1" in held["message"] and "without an exit event" in held["message"]
        assert not [e for e in events if e["kind"] == "phase"]  # the task did not begin
        out = subprocess.run([sys.executable, "-m", "vscbf_service.cli", "start", "--config", str(path)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        _wait_for_event(run2, "phase", second, 30)  # excite begins once the operator started it
        events = [json.loads(line) for line in (run2 / "events.jsonl").read_text().splitlines()]
        assert any(e["kind"] == "start" and "vscbf start" in e["message"] for e in events)
        second.send_signal(signal.SIGTERM)
        second.communicate(timeout=30)
        assert second.returncode == 0
        last = json.loads((run2 / "events.jsonl").read_text().splitlines()[-1])
        assert last["kind"] == "exit" and last["data"]["clean"] is True
    finally:
        if second.poll() is None:
            second.kill()


# ----------------------------------------------------------------------- checked before anything connects


def _bad_scene(tmp: Path) -> str:
    from sim.scene import scenes_dir

    text = (scenes_dir() / "paper.toml").read_text()
    text = text.replace("size_m = [0.025, 0.07]", "size_m = [-1.0, 0.07]", 1)  # obstacle_a's radius
    path = tmp / "bad-scene.toml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("case", ["missing_scene", "bad_scene", "missing_recording", "missing_certificate",
                                  "unwritable_runs"])
def test_a_bad_file_or_runs_directory_exits_2_before_anything_connects(tmp_path, mock_robot, case):
    run_dir = tmp_path / "runs" / "run"
    extra: dict[str, str] = {}
    if case == "missing_scene":
        extra, key, words = {"service": 'scene = "missing-scene.toml"'}, "service.scene", "missing-scene.toml"
    elif case == "bad_scene":
        extra = {"service": f'scene = "{_bad_scene(tmp_path)}"'}
        key, words = "service.scene", "bad-scene.toml"
    elif case == "missing_recording":
        extra = {"service": 'camera = "replay"\nrecording = "no-such.bag"'}
        key, words = "service.recording", "no-such.bag"
    elif case == "missing_certificate":
        extra = {"telemetry": f'tls_root_ca = "{tmp_path}/ca.pem"\n'
                              f'tls_certificate = "{tmp_path}/s.pem"\ntls_private_key = "{tmp_path}/s.key"'}
        key, words = "telemetry.tls_root_ca", "ca.pem"
    else:
        (tmp_path / "runs").write_text("a file, not a directory")
        key, words = "service.run_dir", "not writable"
    path = _service_config(tmp_path, mock_robot, **extra)
    if case == "missing_certificate":
        path.write_text(path.read_text().replace('listen = ["tcp/', 'listen = ["tls/'))
    proc = _start_service(path, run_dir)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err[-2000:]
    assert key in err and words in err and str(path) in err, err[-2000:]
    # Nothing connected: no RTDE client, no stop ever sent, no run directory.
    assert mock_robot.rtde.streaming_clients == 0 and not mock_robot.stop_log.times
    assert not run_dir.exists()


def test_the_mock_robot_child_dies_with_a_sigkilled_parent(tmp_path):
    ports = [free_port() for _ in range(3)]
    code = textwrap.dedent(f"""
        import dataclasses, sys, time
        from vscbf_service.config import config_dir, load_config
        from vscbf_service.runtime.run_cli import launch_mock_robot
        cfg = load_config(config_dir() / "sim.toml")
        cfg = dataclasses.replace(cfg, rtde=dataclasses.replace(
            cfg.rtde, rtde_port={ports[0]}, secondary_port={ports[1]}, dashboard_port={ports[2]}))
        proc = launch_mock_robot(cfg, "kinematic", "paper", 60.0, quiet=True)
        print(proc.pid, flush=True)
        time.sleep(120)
    """)
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    child_pid = None
    try:
        assert parent.stdout is not None
        child_pid = int(parent.stdout.readline())
        os.kill(child_pid, 0)  # alive
        parent.kill()  # SIGKILL: no atexit, no finally
        parent.wait(30)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                os.kill(child_pid, 0)
            except ProcessLookupError:
                break
            # reaped by init (or still a zombie of ours: a zombie has state Z)
            stat = Path(f"/proc/{child_pid}/stat")
            if stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z":
                break
            time.sleep(0.1)
        else:
            raise AssertionError(f"the mock robot {child_pid} outlived its SIGKILLed parent")
    finally:
        if parent.poll() is None:
            parent.kill()
        if child_pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(child_pid, signal.SIGKILL)


def test_an_unfiltered_run_must_be_meant_and_says_so_every_period(tmp_path, monkeypatch):
    import dataclasses

    from vscbf_service.config import config_dir, load_config
    from vscbf_service.errors import ConfigError
    from vscbf_service.runtime import service as service_module

    path = tmp_path / "off.toml"
    path.write_text(f'extends = "{config_dir() / "sim.toml"}"\n[filter]\nmode = "off"\n')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == "filter.allow_unfiltered"
    path.write_text(path.read_text() + "allow_unfiltered = true\n")
    assert load_config(path).filter.mode == "off"

    monkeypatch.setattr(service_module, "UNFILTERED_WARNING_PERIOD_S", 0.5)
    h = Harness(tmp_path)
    h.service.cfg = dataclasses.replace(h.service.cfg, filter=dataclasses.replace(
        h.service.cfg.filter, mode="off", allow_unfiltered=True))
    h.start()
    try:
        def warnings() -> int:
            if not (h.run_dir / "events.jsonl").exists():
                return 0
            return sum(e["kind"] == "unfiltered" for e in h.events())

        h.wait_for(lambda: warnings() >= 3, 10, "three warnings")
        warned = [e for e in h.events() if e["kind"] == "unfiltered"]
        assert all(e["level"] == "warning" for e in warned)
        gaps = np.diff([e["t_s"] for e in warned])
        assert np.all(gaps >= 0.5 - 0.05) and np.all(gaps < 2.0), gaps
    finally:
        h.service.request_stop("test over")
        h.join()
        h.close()


def test_a_run_record_that_cannot_be_written_stops_the_arm_and_exits_5(harness, caplog):
    from vscbf_service.runtime.service import EXIT_RECORD_FAILED

    h = harness.start()
    h.wait_for(lambda: moving(h), 10, "moving")
    # Every later line goes to /dev/full: the writer's next flush fails with ENOSPC, for real.
    writer = h.service.writer

    def full(name: str) -> Any:
        if name not in writer._files:
            writer._files[name] = open("/dev/full", "a", encoding="utf-8")  # noqa: SIM115 - the writer closes it
        return writer._files[name]

    writer._file = full  # type: ignore[method-assign]
    writer._files = {name: open("/dev/full", "a", encoding="utf-8")  # noqa: SIM115
                     for name in list(writer._files)}
    t_fault = time.monotonic()
    with caplog.at_level(logging.ERROR, logger="vscbf.service"):
        status = h.join()
    assert status == EXIT_RECORD_FAILED == 5
    assert isinstance(writer.error, OSError)
    stop = h.stops.first_after(t_fault)
    assert stop is not None  # the arm was stopped
    assert not h.service._moving
    assert any("run record cannot be written" in r.getMessage() for r in caplog.records)
    assert ("record_failed" in [k for k, _, _ in h.telemetry.events])


def test_a_held_service_moves_only_after_an_operators_start_command(harness):
    from vscbf_service.telemetry import Command

    h = harness
    h.service.held = "the previous run r0 ended without an exit event (killed or crashed)"
    h.start()
    h.wait_for(lambda: (h.run_dir / "events.jsonl").exists()
               and any(e["kind"] == "held" for e in h.events()), 10, "the held event")
    time.sleep(1.5)
    assert not h.service._moving and not moving(h)  # nothing moved
    assert not [e for e in h.events() if e["kind"] == "phase"]
    h.telemetry.commands.append(Command.RESUME)  # not a start: still held
    time.sleep(0.5)
    assert h.service.held is not None and not h.service._moving
    h.telemetry.commands.append(Command.START)
    h.wait_for(lambda: moving(h), 10, "moving after start")
    h.wait_for(lambda: any(e["kind"] == "start" for e in h.events()), 5, "the start event")
    started = next(e for e in h.events() if e["kind"] == "start")
    assert "killed or crashed" in started["message"]
    h.telemetry.commands.append(Command.STOP)
    h.join()
