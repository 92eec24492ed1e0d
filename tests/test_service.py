"""The service in mock-robot mode: faults, each stopped in time, published, logged and recorded.

For each fault the test checks the issue's contract: a stop reaches the robot within one
robot period of the service's detection and within 100 ms of the fault; the event is
published (telemetry) and logged with its cause; the run record is intact; the service
recovers or exits as its module docstring documents.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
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

    def poll_command(self) -> Any:
        return self.commands.pop(0) if self.commands else None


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


def test_a_camera_that_slips_on_its_mount_stops_the_arm(harness):
    h = harness.start()
    h.wait_for(lambda: moving(h), 40, "the arm moving")
    y_xi = h.service.core.y_xi.copy()
    assert np.linalg.norm(y_xi - h.service.cfg.camera.end_effector_px) > 10  # measured, not the default
    h.camera.shift_px = 8  # the view (the gripper's fiducial with it) moves 8 px
    h.wait_for(lambda: h.service.fault is not None, 2, "the end_effector_slipped fault")
    assert h.service.fault.kind == "end_effector_slipped"
    assert "moved on its mount" in h.service.fault.cause
    timing = check_stop_timing(h, "end_effector_slipped", h.camera.fault_s["shift"] - FRAME_PERIOD_S)
    assert h.service.task.phase == "failed"
    h.service.request_stop("end of test")
    h.join()
    check_record(h)
    measured = [e for e in h.events() if e["kind"] == "end_effector"]
    assert len(measured) == 1 and np.allclose(measured[0]["data"]["y_xi_px"], y_xi)
    print("camera slips:", timing)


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
