"""SDU's ur_rtde (PyPI ``ur-rtde``) against the mock: control, receive, IO, dashboard.

ur_rtde connects to the standard ports (30004, 30003, 29999) and lets none be chosen,
so the mock (``python -m sim.mock_robot``, the MuJoCo UR3) runs in a private network
namespace with its own loopback (``tests/netns.py``), and every test runs its ur_rtde
clients inside that namespace: nothing on the machine's standard ports is touched.
The mock runs in its own process, as a controller does (ur_rtde's Python bindings
keep the interpreter lock while they wait for the controller).
"""

from __future__ import annotations

import ctypes
import math
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import IO

import netns
import numpy as np
import pytest

_NO_NETNS = netns.available()
pytestmark = pytest.mark.skipif(bool(_NO_NETNS), reason=f"no private network namespace: {_NO_NETNS}")

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")
rtde_io = pytest.importorskip("rtde_io")
dashboard_client = pytest.importorskip("dashboard_client")

HOST = "127.0.0.1"
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    # the mock gets SIGTERM when the test process dies (a crash in ur_rtde's C++ included)
    ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _start_mock(net: netns.PrivateNetwork, log: IO[bytes], *extra: str) -> subprocess.Popen[bytes]:
    # the log goes to a file: a pipe nobody reads would fill and stall the mock's loop
    with net.inside():
        proc = subprocess.Popen(
            [sys.executable, "-m", "sim.mock_robot", "--start-running", *extra],
            stdout=subprocess.DEVNULL,
            stderr=log,
            preexec_fn=_die_with_parent,
        )
        deadline = time.monotonic() + 60.0
        while True:
            try:
                socket.create_connection((HOST, 30004), timeout=0.2).close()
                socket.create_connection((HOST, 29999), timeout=0.2).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    proc.kill()
                    log.seek(0)
                    raise RuntimeError(f"the mock did not start: {log.read().decode()[-2000:]}") from None
                time.sleep(0.05)
    return proc


@pytest.fixture(scope="module")
def net(tmp_path_factory: pytest.TempPathFactory) -> Iterator[netns.PrivateNetwork]:
    network = netns.PrivateNetwork()
    log = (tmp_path_factory.mktemp("mock") / "mock.log").open("w+b")
    proc = _start_mock(network, log)
    yield network
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    log.close()
    network.close()


@pytest.fixture(autouse=True)
def inside(net: netns.PrivateNetwork) -> Iterator[None]:
    with net.inside():
        yield


@pytest.fixture(scope="module")
def rtde_c(net: netns.PrivateNetwork) -> Iterator[object]:
    with net.inside():
        c = rtde_control.RTDEControlInterface(HOST)
    yield c
    with net.inside():
        c.stopScript()
        c.disconnect()


@pytest.fixture(scope="module")
def rtde_r(net: netns.PrivateNetwork) -> Iterator[object]:
    with net.inside():
        r = rtde_receive.RTDEReceiveInterface(HOST)
    yield r
    with net.inside():
        r.disconnect()


def _home(c: object) -> list[float]:
    q = [0.0, -1.3, 1.4, -1.6, -1.57, 0.0]
    assert c.moveJ(q, 1.0, 1.4)  # type: ignore[attr-defined]
    return q


def _settled(r: object, seconds: float = 0.2) -> None:
    time.sleep(seconds)
    assert max(abs(v) for v in r.getActualQd()) < 0.01  # type: ignore[attr-defined]


def test_control_interface_runs_its_script_through_the_interpreter(rtde_c, rtde_r):
    assert rtde_c.isConnected()
    assert rtde_c.isProgramRunning()
    assert rtde_r.getRuntimeState() == 2  # PLAYING
    assert rtde_r.getRobotStatus() & 0b10  # program running bit


def test_movej_arrives_within_1e_3_rad(rtde_c, rtde_r):
    q0 = _home(rtde_c)
    target = list(q0)
    target[0] += 0.4
    target[2] -= 0.3
    t0 = time.monotonic()
    assert rtde_c.moveJ(target, 0.8, 1.2)
    took = time.monotonic() - t0
    # a trapezoid of 0.4 rad at 0.8 rad/s, 1.2 rad/s²: 0.5 + 0.67 s
    assert 0.9 < took < 3.0
    _settled(rtde_r)
    assert np.max(np.abs(np.array(rtde_r.getActualQ()) - target)) < 1e-3


def test_movel_puts_the_tcp_within_1_mm(rtde_c, rtde_r):
    _home(rtde_c)
    _settled(rtde_r)
    pose = list(rtde_r.getActualTCPPose())
    target = list(pose)
    target[0] += 0.05
    target[2] -= 0.04
    assert rtde_c.moveL(target, 0.1, 0.5)
    _settled(rtde_r)
    reached = np.array(rtde_r.getActualTCPPose())
    assert np.linalg.norm(reached[:3] - target[:3]) < 1e-3
    assert np.linalg.norm(reached[3:] - target[3:]) < 5e-3


def test_async_movej_reports_progress_while_it_runs(rtde_c, rtde_r):
    q0 = _home(rtde_c)
    target = list(q0)
    target[0] -= 0.6
    assert rtde_c.moveJ(target, 0.5, 1.0, True)  # asynchronous: returns at once
    seen_running = False
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        progress = rtde_c.getAsyncOperationProgress()
        if progress >= 0:
            seen_running = True
        elif seen_running:
            break
        time.sleep(0.01)
    assert seen_running
    assert rtde_c.getAsyncOperationProgress() < 0
    _settled(rtde_r)
    assert np.max(np.abs(np.array(rtde_r.getActualQ()) - target)) < 1e-3


def test_speedj_then_speed_stop(rtde_c, rtde_r):
    _home(rtde_c)
    assert rtde_c.speedJ([0.2, 0, 0, 0, 0, -0.1], 1.0, 0.0)
    time.sleep(0.6)
    qd = rtde_r.getActualQd()
    assert qd[0] == pytest.approx(0.2, abs=0.01) and qd[5] == pytest.approx(-0.1, abs=0.01)
    assert rtde_c.speedStop(2.0)
    time.sleep(0.4)
    assert max(abs(v) for v in rtde_r.getActualQd()) < 0.01


def test_servoj_stream_at_500_hz_tracks_a_sine_for_2_s(rtde_c, rtde_r):
    q0 = np.array(_home(rtde_c))
    _settled(rtde_r)
    amplitude, freq = 0.15, 0.5
    commanded, actual = [], []
    for i in range(1000):
        t_start = rtde_c.initPeriod()
        q = q0.copy()
        q[0] += amplitude * math.sin(2 * math.pi * freq * i * 0.002)
        assert rtde_c.servoJ(q.tolist(), 0.0, 0.0, 0.002, 0.1, 300)
        commanded.append(q[0])
        actual.append(rtde_r.getActualQ()[0])
        rtde_c.waitPeriod(t_start)
    assert rtde_c.servoStop(5.0)
    commanded_a, actual_a = np.array(commanded), np.array(actual)
    # the arm follows the command some periods behind (the RTDE round trip, the arm's
    # response); on a loaded machine a late tick of the mock's loop adds a short burst of
    # error, so the typical and the 90th-percentile error at the best lag are asserted
    lags = range(40)
    errors = [np.abs(actual_a[k + 100 :] - commanded_a[100 : len(commanded_a) - k]) for k in lags]
    best = min(lags, key=lambda k: float(np.median(errors[k])))
    assert np.median(errors[best]) < 0.03 * amplitude
    assert np.percentile(errors[best], 90) < 0.1 * amplitude
    assert np.ptp(actual_a) == pytest.approx(np.ptp(commanded_a), rel=0.05)


def test_stopj_stops_an_asynchronous_move(rtde_c, rtde_r):
    q0 = _home(rtde_c)
    target = list(q0)
    target[0] += 1.2
    assert rtde_c.moveJ(target, 0.6, 1.0, True)
    time.sleep(0.8)
    assert abs(rtde_r.getActualQd()[0]) > 0.3
    rtde_c.stopJ(2.0)  # returns nothing
    time.sleep(0.5)
    assert max(abs(v) for v in rtde_r.getActualQd()) < 0.01
    assert abs(rtde_r.getActualQ()[0] - target[0]) > 0.2  # stopped short of the target


def test_io_interface_standard_digital_out_is_visible_in_the_outputs(rtde_r):
    io = rtde_io.RTDEIOInterface(HOST)
    try:
        assert io.setStandardDigitalOut(3, True)
        time.sleep(0.1)
        assert rtde_r.getActualDigitalOutputBits() >> 3 & 1
        assert rtde_r.getDigitalOutState(3)
        assert io.setStandardDigitalOut(3, False)
        time.sleep(0.1)
        assert not rtde_r.getDigitalOutState(3)
        assert io.setToolDigitalOut(1, True)
        time.sleep(0.1)
        assert rtde_r.getActualDigitalOutputBits() >> 17 & 1
        assert io.setToolDigitalOut(1, False)
    finally:
        io.disconnect()


def test_dashboard_client_calls_that_ur_rtde_makes():
    db = dashboard_client.DashboardClient(HOST)
    db.connect()
    try:
        assert db.isConnected()
        assert db.polyscopeVersion() == "5.11.0.108249"  # ur_rtde keeps the number of the reply
        assert db.getSerialNumber().isdigit()
        assert db.getRobotModel() == "UR3"
        assert db.getLoadedProgram() == "No program loaded"
        assert db.robotmode() == "Robotmode: RUNNING"
        assert db.safetymode() == "Safetymode: NORMAL"
        assert db.safetystatus() == "Safetystatus: NORMAL"
        assert db.isInRemoteControl()
        db.popup("hello from the test")
        db.closePopup()
        db.addToLog("a line for the log")
        db.closeSafetyPopup()
        assert db.programState().split()[0] in ("PLAYING", "STOPPED")
    finally:
        db.disconnect()


def test_is_program_running_disconnect_and_reconnect(rtde_c, rtde_r):
    c = rtde_c  # a second control interface would find the input registers IN_USE
    assert c.isProgramRunning()
    c.disconnect()
    assert not c.isConnected()
    assert c.reconnect()  # finds its script still running and goes on with it
    assert c.isConnected() and c.isProgramRunning()
    q = list(rtde_r.getActualQ())
    q[5] += 0.1
    assert c.moveJ(q, 1.0, 1.0)
    assert abs(rtde_r.getActualQ()[5] - q[5]) < 1e-3
    c.stopScript()  # the script ends: the controller's program stops
    deadline = time.monotonic() + 2.0
    while c.isProgramRunning() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not c.isProgramRunning()
    assert rtde_r.getRuntimeState() == 1  # STOPPED
    # ur_rtde's reconnect() does not disconnect first (a connected interface would end in
    # two receive threads on one socket): disconnect, then reconnect uploads the script again
    c.disconnect()
    assert c.reconnect()
    assert c.isProgramRunning()
    q[5] -= 0.1
    assert c.moveJ(q, 1.0, 1.0)  # for the tests after this one: the script runs again


def test_receive_interface_streams_every_getter_at_500_hz(rtde_r):
    r = rtde_r
    assert r.isConnected()
    assert len(r.getActualQ()) == 6 and len(r.getTargetQ()) == 6
    assert len(r.getActualTCPPose()) == 6 and len(r.getTargetTCPPose()) == 6
    assert len(r.getActualTCPSpeed()) == 6 and len(r.getTargetTCPSpeed()) == 6
    assert len(r.getActualTCPForce()) == 6 and len(r.getFtRawWrench()) == 6
    assert len(r.getJointTemperatures()) == 6 and len(r.getActualJointVoltage()) == 6
    assert len(r.getActualCurrent()) == 6 and len(r.getTargetCurrent()) == 6
    assert len(r.getJointControlOutput()) == 6 and len(r.getTargetMoment()) == 6
    assert len(r.getTargetQd()) == 6 and len(r.getTargetQdd()) == 6
    assert len(r.getActualToolAccelerometer()) == 3 and len(r.getPayloadCog()) == 3
    assert r.getRobotMode() == 7 and r.getSafetyMode() == 1
    assert r.getSpeedScaling() == pytest.approx(1.0)
    assert r.getTargetSpeedFraction() == pytest.approx(1.0)
    assert r.getActualMainVoltage() > 0 and r.getActualRobotVoltage() > 0
    assert r.getJointMode() == [253] * 6
    assert r.getSafetyStatusBits() & 1  # normal mode
    for getter in ("getActualMomentum", "getActualRobotCurrent", "getStandardAnalogInput0",
                   "getStandardAnalogInput1", "getStandardAnalogOutput0", "getStandardAnalogOutput1",
                   "getActualExecutionTime", "getPayload", "getActualDigitalInputBits",
                   "getOutputIntRegister", "getOutputDoubleRegister"):
        value = getattr(r, getter)(12) if getter.startswith("getOutput") else getattr(r, getter)()
        assert isinstance(value, int | float), getter
    # the pose is the kinematics of the joints (flange, no TCP offset)
    from sim.mock_robot.pose import TCPPoseModel

    q, pose = r.getActualQ(), r.getActualTCPPose()
    assert np.allclose(TCPPoseModel()(q), pose, atol=2e-3)
    # 500 Hz: the controller's clock counts 2 ms steps (how many per wall second depends
    # on the machine: on a loaded one the mock's loop falls behind real time)
    t0 = r.getTimestamp()
    time.sleep(1.0)
    t1 = r.getTimestamp()
    assert t1 > t0
    assert t1 * 500 == pytest.approx(round(t1 * 500), abs=1e-6)
