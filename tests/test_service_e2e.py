"""End to end: the mock robot server and the service as separate processes, a Zenoh monitor here.

The mock (``vscbf mock-robot``, MuJoCo physics, real time) and the service
(``vscbf run --once``, the simulated set-up of config/sim.toml on free ports) talk RTDE;
the test subscribes to the service's Zenoh streams like a remote monitor and checks that
``state`` arrives at the loop's rate, that the task ends with the ``done`` event, that
it completed with every h_i >= 0, and that the process exited 0.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from service_process import free_port
from service_process import listening as _listening


@pytest.fixture
def mock_process(tmp_path):
    ports = {"rtde": free_port(), "secondary": free_port(), "dashboard": free_port()}
    vscbf = Path(sys.executable).parent / "vscbf"
    proc = subprocess.Popen(
        [str(vscbf), "mock-robot", "--rtde-port", str(ports["rtde"]),
         "--secondary-port", str(ports["secondary"]), "--dashboard-port", str(ports["dashboard"]),
         "--realtime-port", "0", "--backend", "mujoco", "--scene", "paper", "--start-running"],
        stdout=subprocess.DEVNULL, stderr=open(tmp_path / "mock.log", "w"),  # noqa: SIM115
        env={**os.environ, "MUJOCO_GL": "egl"},
    )
    deadline = time.monotonic() + 30
    while not _listening(ports["rtde"]):
        assert proc.poll() is None and time.monotonic() < deadline, "the mock robot did not start"
        time.sleep(0.1)
    yield ports
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.mark.xfail(strict=True, reason=(
    "issue 13, not done: with the camera tilted towards the gripper the carried object fills "
    "the image over y_d2 and the place marker is not seen after the lift (servo_place: target "
    "out of sight); README 'Not achieved in the new geometry'"))
def test_the_service_completes_the_task_against_the_mock_robot_with_a_zenoh_monitor(tmp_path, mock_process):
    repo = Path(__file__).resolve().parent.parent
    zport = free_port()
    robot = f"e2e{os.getpid()}"
    config = tmp_path / "e2e.toml"
    config.write_text(
        f'extends = "{repo / "config" / "sim.toml"}"\n'
        f"[rtde]\nrtde_port = {mock_process['rtde']}\nsecondary_port = {mock_process['secondary']}\n"
        f"dashboard_port = {mock_process['dashboard']}\n"
        f'[service]\nstart_mock_robot = false\nrun_dir = "{tmp_path}"\n'
        f'[telemetry]\nrobot = "{robot}"\nlisten = ["tcp/127.0.0.1:{zport}"]\n'
    )
    run_dir = tmp_path / "run"
    vscbf = Path(sys.executable).parent / "vscbf"
    service = subprocess.Popen(
        [str(vscbf), "run", "--config", str(config), "--once", "--run-dir", str(run_dir)],
        stdout=subprocess.PIPE, stderr=open(tmp_path / "service.log", "w"), text=True,  # noqa: SIM115
        env={**os.environ, "MUJOCO_GL": "egl"},
    )
    states: list[tuple[float, dict]] = []
    events: list[dict] = []
    lock = threading.Lock()

    def on_state(sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with lock:
            states.append((time.monotonic(), msg))

    def on_event(sample: zenoh.Sample) -> None:
        with lock:
            events.append(json.loads(sample.payload.to_bytes()))

    conf = {"mode": "peer", "scouting": {"multicast": {"enabled": False}},
            "connect": {"endpoints": [f"tcp/127.0.0.1:{zport}"]}}
    session = None
    try:
        deadline = time.monotonic() + 30
        while not _listening(zport):  # the service's Zenoh endpoint is up
            assert service.poll() is None, (tmp_path / "service.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "the service's Zenoh endpoint did not come up"
            time.sleep(0.05)
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        subs = [session.declare_subscriber(f"vscbf/{robot}/state", on_state),
                session.declare_subscriber(f"vscbf/{robot}/event", on_event)]
        try:
            out, _ = service.communicate(timeout=240)
        finally:
            for s in subs:
                s.undeclare()
    finally:
        if service.poll() is None:
            service.kill()
        if session is not None:
            session.close()
    log = (tmp_path / "service.log").read_text()
    assert service.returncode == 0, f"{out}\n{log[-4000:]}"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["completed"] and summary["task_state"] == "done"
    assert summary["min_h"] is not None and summary["min_h"] >= 0.0
    # the monitor saw the done event and the stream at the loop's rate
    kinds = [e["kind"] for e in events]
    assert "done" in kinds, kinds
    with lock:
        received = list(states)
    by_phase = {m["task_state"] for _t, m in received}
    assert {"excite", "servo_grasp", "approach", "grasp", "lift", "servo_place", "lower", "release",
            "retreat"} <= by_phase
    # every cycle publishes (a refused one too); the loop runs on every 30 Hz frame
    rates = {}
    for phase in ("excite", "servo_grasp", "servo_place"):
        times = [t for t, m in received if m["task_state"] == phase]
        rates[phase] = (len(times) - 1) / (times[-1] - times[0])
    assert all(r > 0.8 * 30.0 for r in rates.values()), rates
    seqs = [m["seq"] for _t, m in received]
    assert seqs == sorted(seqs)
    assert all(m["schema"] == "vscbf.state/1" for _t, m in states[:5])
    assert "vscbf run: done" in out  # the short summary at the end
    print(f"e2e: {len(received)} states, rates {rates} Hz, min h {summary['min_h']:.4f} m,"
          f" latency p50 {summary['latency_p50_ms']:.2f} ms p99 {summary['latency_p99_ms']:.2f} ms")
