"""``vscbf bench rtde``: the project's RTDE client beside SDU's ur_rtde, against the mock.

The mock robot (``python -m sim.mock_robot``, the MuJoCo UR3, real time) runs in its own
process. ur_rtde connects to the standard ports only, so the mock and every client run
in a private network namespace (:mod:`vscbf_service.bench.netns`) when one can be made
(root); otherwise the mock runs on free ports of 127.0.0.1 and the ur_rtde figures are
``null``, with the reason in ``ur_rtde_skipped``.

Two phases, each client in a process of its own (its CPU time is its own):

1. ``seconds`` (60) of 500 Hz streaming to both at once, side by side: the project's
   :class:`~drivers.rtde.client.RTDEClient` (no program uploaded: streaming only) and
   ur_rtde's ``RTDEReceiveInterface`` (its default variables).
   ``received``: data packages our client decoded; ``missed``: the controller steps
   between its first and last package that it did not get (goal 0); ``controller_s``:
   the controller time those packages span (below ``seconds`` when the mock's loop fell
   behind real time); ``client_error``: why our client's stream ended early, if it did;
   ``client_cpu_s_per_s`` / ``ur_rtde_cpu_s_per_s``: CPU seconds per wall second of
   each client process; ``cpu_ratio_vs_ur_rtde``: ours over ur_rtde's (goal ≤ 2).
2. ``servo_seconds`` (10) of ur_rtde's ``RTDEControlInterface.servoJ`` at 500 Hz (a sine
   on the base joint): its control script runs in the mock's URScript interpreter.

From the mock's own timing (``--stats-file``): ``mock_jitter_p99_ms``, how late the
99th-percentile tick of its 500 Hz loop started, over both phases (goal ≤ 0.5), and
``urscript_step_us_p99``, the interpreter's cost per controller step while ur_rtde's
script runs, as CPU time of the mock's loop thread (goal ≤ 200 µs; its wall time,
preemption by other processes included, is ``urscript_step_wall_us_p99``).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from vscbf_service.bench import netns

HOST = "127.0.0.1"
RATE_HZ = 500.0
_PR_SET_PDEATHSIG = 1
_GOALS = {"missed": 0, "cpu_ratio_vs_ur_rtde": 2.0, "mock_jitter_p99_ms": 0.5, "urscript_step_us_p99": 200.0}


def _die_with_parent() -> None:
    ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def _wait_for_ports(proc: subprocess.Popen[bytes], ports: list[int], log: Path,
                    timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    for port in ports:
        while True:
            try:
                socket.create_connection((HOST, port), timeout=0.2).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    proc.kill()
                    raise RuntimeError(f"the mock robot did not start: {log.read_text()[-2000:]}") from None
                time.sleep(0.05)


def _child(role: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "vscbf_service.bench.rtde", role, *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_die_with_parent,
    )


def _result(proc: subprocess.Popen[str], timeout_s: float) -> dict[str, Any]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise RuntimeError(f"benchmark client timed out: {err[-2000:]}") from None
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark client failed ({proc.returncode}): {err[-2000:]}")
    return dict(json.loads(out.strip().splitlines()[-1]))


@contextlib.contextmanager
def _mock(net: netns.PrivateNetwork | None, workdir: Path, backend: str) -> Iterator[tuple[int, Path]]:
    stats = workdir / "mock_stats.json"
    log = workdir / "mock.log"
    rtde_port = 30004 if net is not None else _free_port()
    ports = [] if net is not None else [
        "--rtde-port", str(rtde_port), "--secondary-port", str(_free_port()),
        "--realtime-port", str(_free_port()), "--dashboard-port", str(_free_port()),
    ]
    inside = net.inside() if net is not None else contextlib.nullcontext()
    with inside, log.open("wb") as log_file:
        proc = subprocess.Popen(
            [sys.executable, "-m", "sim.mock_robot", "--start-running", "--backend", backend,
             "--stats-file", str(stats), *ports],
            stdout=subprocess.DEVNULL, stderr=log_file, preexec_fn=_die_with_parent,
        )
        try:
            _wait_for_ports(proc, [rtde_port, 29999 if net is not None else rtde_port], log)
            yield rtde_port, stats
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def bench_rtde(seconds: float = 60.0, servo_seconds: float = 10.0, backend: str = "mujoco") -> dict[str, Any]:
    """Run both phases; return the figures (see the module docstring)."""
    if seconds <= 0 or servo_seconds < 0:
        raise ValueError(f"seconds must be > 0 and servo_seconds >= 0, got {seconds}, {servo_seconds}")
    why_not = netns.available()
    net = netns.PrivateNetwork() if not why_not else None
    try:
        import rtde_receive  # noqa: F401
    except ImportError as error:
        why_not = why_not or f"ur_rtde is not installed ({error})"
    result: dict[str, Any] = {"seconds": seconds, "servo_seconds": servo_seconds, "rate_hz": RATE_HZ,
                              "backend": backend}
    with tempfile.TemporaryDirectory(prefix="vscbf-bench-rtde-") as tmp:
        with _mock(net, Path(tmp), backend) as (port, stats_path):
            with net.inside() if net is not None else contextlib.nullcontext():
                ours = _child("ours", HOST, str(port), str(seconds))
                theirs = _child("ur_rtde_receive", HOST, str(seconds)) if not why_not else None
            ours_r = _result(ours, seconds + 60)
            theirs_r = _result(theirs, seconds + 60) if theirs is not None else None
            servo_r = None
            if not why_not and servo_seconds > 0:
                with net.inside() if net is not None else contextlib.nullcontext():
                    servo = _child("ur_rtde_servo", HOST, str(servo_seconds))
                servo_r = _result(servo, servo_seconds + 60)
        stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    if net is not None:
        net.close()
    result.update(
        received=ours_r["received"],
        missed=ours_r["missed"],
        # the controller time the stream covered (less than ``seconds`` when the mock's loop
        # fell behind real time), and why our client's stream ended early, if it did
        controller_s=ours_r["controller_s"],
        client_error=ours_r["error"],
        client_cpu_s_per_s=ours_r["cpu_s_per_s"],
        ur_rtde_cpu_s_per_s=theirs_r["cpu_s_per_s"] if theirs_r else None,
        cpu_ratio_vs_ur_rtde=(ours_r["cpu_s_per_s"] / theirs_r["cpu_s_per_s"]
                              if theirs_r and theirs_r["cpu_s_per_s"] > 0 else None),
        mock_jitter_p50_ms=stats.get("tick_lateness_ms", {}).get("p50"),
        mock_jitter_p99_ms=stats.get("tick_lateness_ms", {}).get("p99"),
        mock_late_ticks=stats.get("late_ticks"),
        urscript_step_us_p50=stats.get("urscript_step_us", {}).get("p50"),
        urscript_step_us_p99=stats.get("urscript_step_us", {}).get("p99"),
        urscript_steps=stats.get("urscript_step_us", {}).get("n"),
        urscript_step_wall_us_p99=stats.get("urscript_step_wall_us", {}).get("p99"),
        servo_cycles=servo_r["cycles"] if servo_r else None,
        goals=_GOALS,
        cpu_count=os.cpu_count(),
        load_average_1min=os.getloadavg()[0],
    )
    if why_not:
        result["ur_rtde_skipped"] = why_not
    return result


# --------------------------------------------------------------------------- the client processes


def _run_ours(host: str, port: int, seconds: float) -> dict[str, Any]:
    from drivers.rtde.client import RTDEClient, RTDEClientConfig

    client = RTDEClient(RTDEClientConfig(host=host, port=port, upload_program=False))
    client.connect()
    try:
        def sample() -> tuple[int, float]:
            while True:  # the count and the newest state of one moment
                n = client.packages_received
                state = client.latest_state()
                if state is not None and client.packages_received == n:
                    return n, state.timestamp_s

        n0, ts0 = sample()
        wall0, cpu0 = time.monotonic(), time.process_time()
        time.sleep(seconds)
        n1, ts1 = sample()
        wall1, cpu1 = time.monotonic(), time.process_time()
        period = 1.0 / (client.frequency_hz or RATE_HZ)
        steps = round((ts1 - ts0) / period)
        received = n1 - n0
        error = client.connection_error
        return {"received": received, "missed": max(0, steps - received),
                "cpu_s_per_s": (cpu1 - cpu0) / (wall1 - wall0),
                "controller_s": ts1 - ts0, "error": str(error) if error is not None else None}
    finally:
        client.close()


def _run_ur_rtde_receive(host: str, seconds: float) -> dict[str, Any]:
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(host)
    try:
        ts0 = r.getTimestamp()
        wall0, cpu0 = time.monotonic(), time.process_time()
        time.sleep(seconds)
        wall1, cpu1 = time.monotonic(), time.process_time()
        return {"controller_s": r.getTimestamp() - ts0, "cpu_s_per_s": (cpu1 - cpu0) / (wall1 - wall0)}
    finally:
        r.disconnect()


def _run_ur_rtde_servo(host: str, seconds: float) -> dict[str, Any]:
    import rtde_control

    c = rtde_control.RTDEControlInterface(host)
    try:
        q0 = [0.0, -1.3, 1.4, -1.6, -1.57, 0.0]
        c.moveJ(q0, 1.0, 1.4)
        cycles = int(seconds * RATE_HZ)
        for i in range(cycles):
            t_start = c.initPeriod()
            q = list(q0)
            q[0] += 0.15 * math.sin(2 * math.pi * 0.5 * i / RATE_HZ)
            c.servoJ(q, 0.0, 0.0, 1.0 / RATE_HZ, 0.1, 300)
            c.waitPeriod(t_start)
        c.servoStop(5.0)
        c.stopScript()
        return {"cycles": cycles}
    finally:
        c.disconnect()


def _child_main(argv: list[str]) -> int:
    role, *args = argv
    if role == "ours":
        out = _run_ours(args[0], int(args[1]), float(args[2]))
    elif role == "ur_rtde_receive":
        out = _run_ur_rtde_receive(args[0], float(args[1]))
    elif role == "ur_rtde_servo":
        out = _run_ur_rtde_servo(args[0], float(args[1]))
    else:
        raise SystemExit(f"unknown benchmark client role {role!r}")
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(_child_main(sys.argv[1:]))
