"""``vscbf run [--config FILE] [--once]``: the service, wired from its configuration.

With no ``--config``: ``config/sim.toml``, the simulated set-up. It starts the mock
robot server (``vscbf mock-robot``, MuJoCo) when nothing listens on the configured
RTDE address (127.0.0.1 only), renders the MuJoCo camera at the robot's reported joint
angles, and runs the paper's grasp-and-place task. ``config/ur3-d435i.toml`` is the
real UR3 with a D435i, ``config/replay.toml`` a recording played into the loop
against the mock robot.

Exit statuses: see :mod:`vscbf_service.runtime.service` (0 done / clean stop, 1 task failed,
2 bad configuration, 3 robot connection lost, 4 protective stop, 128+N signal N
during ``--once``). A short summary is printed to stdout at the end.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from vscbf_service.config import VscbfConfig, config_dir, load_config
from vscbf_service.errors import ConfigError, RobotConnectionError, VscbfError

log = logging.getLogger("vscbf.run")

DEFAULT_CONFIG = "sim.toml"
_LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``run`` to the ``vscbf`` parser's subparsers."""
    p = subparsers.add_parser(
        "run", help="the service: camera, perception, control and robot, with Zenoh telemetry",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("--config", default=None,
                   help=f"configuration file (default: config/{DEFAULT_CONFIG}, the simulated set-up)")
    p.add_argument("--once", action="store_true",
                   help="exit when the task is over: status 0 only if it completed with every h_i >= 0")
    p.add_argument("--run-dir", default=None, help="directory of this run (default: service.run_dir/<time>)")
    p.set_defaults(func=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    path = Path(args.config) if args.config else config_dir() / DEFAULT_CONFIG
    try:
        cfg = load_config(path)
    except ConfigError as error:
        print(f"vscbf run: bad configuration: {error}", file=sys.stderr)
        return 2
    status = run_service(cfg, path, once=args.once, run_dir=Path(args.run_dir) if args.run_dir else None)
    # Everything is stopped, flushed and closed. Exit now rather than through interpreter
    # finalisation, which can abort the process when a native thread (GL, Zenoh) still
    # calls into Python at that moment: a clean stop must not look like a crash to systemd.
    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(status)


def _listening(host: str, port: int, timeout_s: float = 0.3) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def start_mock_robot(cfg: VscbfConfig, config_path: Path) -> subprocess.Popen[bytes] | None:
    """Start ``vscbf mock-robot`` if the config asks and nothing listens on its RTDE port; or None.

    Only for a robot on this machine (``rtde.host`` 127.0.0.1): the service never starts
    a mock in place of a robot elsewhere. Raises RobotConnectionError if it does not come up.
    """
    svc, r = cfg.service, cfg.rtde
    if not svc.start_mock_robot or _listening(r.host, r.rtde_port):
        return None
    if r.host not in _LOCAL_HOSTS:
        raise ConfigError(
            f"start_mock_robot needs rtde.host 127.0.0.1, got {r.host!r}", key="service.start_mock_robot"
        )
    log.info("starting the mock robot on 127.0.0.1:%d", r.rtde_port, extra={"event": {"kind": "mock_robot"}})
    return launch_mock_robot(cfg, svc.mock_robot_backend, _resolve(svc.scene, config_path),
                             svc.mock_robot_start_timeout_s)


def launch_mock_robot(
    cfg: VscbfConfig, backend: str, scene: str, timeout_s: float, *, quiet: bool = False
) -> subprocess.Popen[bytes]:
    """Start ``vscbf mock-robot`` on 127.0.0.1 at ``cfg.rtde``'s ports; return once it listens.

    ``backend`` ``mujoco`` or ``kinematic``; ``scene`` its scene (the start pose for the
    kinematic one); ``quiet`` discards its output. Raises RobotConnectionError if it exits
    or does not listen within ``timeout_s`` [s].
    """
    r = cfg.rtde
    cmd = [
        sys.executable, "-c", "import sys; from sim.mock_robot.cli import main; sys.exit(main())",
        "--host", "127.0.0.1", "--rtde-port", str(r.rtde_port), "--secondary-port", str(r.secondary_port),
        "--dashboard-port", str(r.dashboard_port), "--realtime-port", "0",
        "--backend", backend, "--scene", scene, "--start-running",
    ]
    out = subprocess.DEVNULL if quiet else None
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=out,
                            env={**os.environ, "MUJOCO_GL": "egl"})
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RobotConnectionError(f"the mock robot exited with status {proc.returncode} on start")
        if _listening("127.0.0.1", r.rtde_port, 0.2):
            return proc
        time.sleep(0.1)
    proc.terminate()
    raise RobotConnectionError(f"the mock robot did not listen on {r.rtde_port} within {timeout_s:g} s")


def _resolve(name: str, config_path: Path) -> str:
    """A scene or recording given relative to the config file (a bare scene name stays as it is)."""
    p = Path(name)
    if p.suffix or "/" in name:
        return str(p if p.is_absolute() else (config_path.parent / p).resolve())
    return name


def build_camera(cfg: VscbfConfig, config_path: Path, robot: Any) -> tuple[Any, float | None, Any]:
    """The camera source of ``service.camera``, its pacing rate [Hz] (or None), and its scene (or None)."""
    svc = cfg.service
    if svc.camera == "sim":
        from sim.camera_source import MujocoSource
        from sim.scene import load_scene

        scene = load_scene(_resolve(svc.scene, config_path))
        closed = lambda: bool(getattr(robot, "gripper_closed", False))  # noqa: E731
        source = MujocoSource(scene, robot=robot, gripper=closed)
        return source, cfg.loop.rate_hz, scene
    if svc.camera == "realsense":
        from drivers.camera import open_source

        return open_source("realsense", width=cfg.camera.width_px, height=cfg.camera.height_px,
                           serial=svc.realsense_serial or None), None, None
    from drivers.camera.recording_source import RecordingSource

    return RecordingSource(_resolve(svc.recording, config_path), real_time=svc.replay_realtime), None, None


def new_run_dir(cfg: VscbfConfig) -> Path:
    """``service.run_dir/<UTC time>-<robot>`` (relative run_dir: to the working directory)."""
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    return Path(cfg.service.run_dir) / f"{stamp}-{cfg.telemetry.robot}"


def run_service(
    cfg: VscbfConfig, config_path: Path, *, once: bool = False, run_dir: Path | None = None
) -> int:
    """Build everything from ``cfg``, run the service, tear down; the exit status."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from drivers.rtde.client import RTDEClient
    from vscbf_service.runtime.logs import setup_logging
    from vscbf_service.runtime.sdnotify import SystemdNotifier
    from vscbf_service.runtime.service import EXIT_CONFIG, EXIT_ROBOT_LOST, Service
    from vscbf_service.telemetry import TelemetryPublisher

    listener = setup_logging(cfg.service.log_format, cfg.service.log_level)
    notifier = SystemdNotifier()
    run_dir = run_dir if run_dir is not None else new_run_dir(cfg)
    mock = robot = camera = telemetry = None
    status = EXIT_ROBOT_LOST
    service: Service | None = None
    try:
        try:
            mock = start_mock_robot(cfg, config_path)
            robot = RTDEClient.from_config(cfg)
            camera, pace_hz, scene = build_camera(cfg, config_path, robot)
        except ConfigError as error:
            log.error("bad configuration: %s", error, extra={"event": {"kind": "config_error"}})
            return EXIT_CONFIG
        except VscbfError as error:
            log.error("cannot start: %s", error, extra={"event": {"kind": "start_failed"}})
            return EXIT_ROBOT_LOST
        svc = cfg.service
        if scene is not None:
            ids = (scene.object.marker.marker_id, scene.place.marker.marker_id, scene.obstacle_ids)
            names = {o.marker.marker_id: o.name for o in scene.obstacles}
        else:
            ids = (svc.object_marker_id, svc.place_marker_id, svc.obstacle_marker_ids)
            given = svc.obstacle_names or tuple(f"obstacle_{i}" for i in svc.obstacle_marker_ids)
            names = dict(zip(svc.obstacle_marker_ids, given, strict=True))
        telemetry = TelemetryPublisher(cfg.telemetry).start()
        service = Service(cfg, camera, robot, run_dir, telemetry=telemetry, notifier=notifier, once=once,
                          pace_hz=pace_hz, obstacle_names=names, marker_ids=ids)
        # The camera first, in its own thread: opening it (a MuJoCo model and GL context, a
        # USB device) holds the interpreter long enough to starve the control program's
        # watchdog if the robot were already connected.
        service.camera_thread.start()
        if not service.camera_thread.wait_ready(60.0) or service.slot.ended:
            log.error("camera did not start: %s", service.slot.error or "timeout",
                      extra={"event": {"kind": "start_failed"}})
            service.abandon("camera did not start")
            return EXIT_ROBOT_LOST
        try:
            robot.connect()
            if not robot.is_running_normally():
                state = robot.latest_state()
                raise RobotConnectionError(
                    f"the robot cannot be commanded: {state.why_not_running() if state else 'no state'}")
        except VscbfError as error:
            log.error("cannot start: %s", error, extra={"event": {"kind": "start_failed"}})
            service.abandon(f"robot: {error}")
            return EXIT_ROBOT_LOST
        service.install_signal_handlers()
        status = service.run()
        return status
    finally:
        for closer in (
            (lambda: telemetry.close()) if telemetry is not None else None,
            (lambda: camera.stop()) if camera is not None else None,
            (lambda: camera.close()) if camera is not None else None,
            (lambda: robot.close()) if robot is not None else None,
        ):
            if closer is not None:
                try:
                    closer()
                except Exception:  # tear-down must go on
                    log.debug("tear-down step failed", exc_info=True)
        if mock is not None:
            mock.terminate()
            try:
                mock.wait(5.0)
            except subprocess.TimeoutExpired:
                mock.kill()
        listener.stop()
        if service is not None and service.exit_status is not None:
            _print_summary(service, run_dir)


def _print_summary(service: Any, run_dir: Path) -> None:
    s = service.summary()
    servo = s.get("servo", {})
    lines = [
        f"vscbf run: {s['task_state']}{' (' + s['end_reason'] + ')' if s['end_reason'] else ''}",
        f"  min h {s['min_h']:.4f} m, {s['cycles']} cycles, {s['frames_dropped']} frames dropped,"
        f" latency p50 {s['latency_p50_ms']:.2f} ms / p99 {s['latency_p99_ms']:.2f} ms",
    ]
    for name, v in servo.items():
        lines.append(f"  {name}: ‖Δy‖ {v['final_error_px']:.2f} px after {v['time_to_goal_s']:.1f} s")
    if s["faults"]:
        lines.append(f"  faults: {json.dumps(s['faults'])}")
    lines.append(f"  run record: {run_dir}")
    print("\n".join(lines), flush=True)
