"""`vscbf run` as a subprocess for tests: a config on free 127.0.0.1 ports, and a bounded clean-up.

The config extends the repository's ``config/sim.toml`` (by absolute path) and moves every
port (RTDE, secondary, dashboard, Zenoh) to a free one, so that a test never meets another
test's robot or a developer's running service. The process runs in a session of its own:
:meth:`ServiceProcess.kill` ends it and whatever it started (the mock robot) by that group.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
VSCBF = ROOT / ".venv" / "bin" / "vscbf"
SIM_TOML = ROOT / "config" / "sim.toml"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def wait_for(predicate: Callable[[], bool], timeout_s: float = 10.0, poll_s: float = 0.005) -> bool:
    """Whether ``predicate`` became true within ``timeout_s`` [s], polled every ``poll_s`` [s]."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()


def unique_name(prefix: str) -> str:
    return f"{prefix}-{os.getpid()}-{secrets.token_hex(3)}"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML for {value!r}")


class SimConfig:
    """A config file extending config/sim.toml on free ports; ``sections`` add or override keys."""

    def __init__(self, directory: Path, robot: str, sections: Mapping[str, Mapping[str, Any]] | None = None,
                 *, tls: Path | None = None):
        self.rtde_port, self.secondary_port, self.dashboard_port, self.zenoh_port = (
            free_port(), free_port(), free_port(), free_port())
        self.robot = robot
        self.endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        telemetry: dict[str, Any] = {"robot": robot, "listen": [self.endpoint]}
        if tls is not None:  # mutual TLS with the certificates of ``vscbf certs init`` in ``tls``
            self.endpoint = f"tls/localhost:{self.zenoh_port}"
            telemetry.update(listen=[f"tls/127.0.0.1:{self.zenoh_port}"], tls_root_ca=str(tls / "ca.pem"),
                             tls_certificate=str(tls / "service.pem"),
                             tls_private_key=str(tls / "service.key"))
        tables: dict[str, dict[str, Any]] = {
            # The test machine is shared and loaded: the mock robot's process is sometimes
            # late by 250 ms or more, and a test may freeze the service for a second. A
            # stalled RTDE stream ends the service (status 3) and a starved control program
            # is restarted at most 3 times; neither is what these tests are about, so both
            # are given room here.
            "rtde": {"rtde_port": self.rtde_port, "secondary_port": self.secondary_port,
                     "dashboard_port": self.dashboard_port, "stall_margin_s": 3.0},
            "service": {"program_restarts": 20},
            "telemetry": telemetry,
        }
        for name, keys in (sections or {}).items():
            tables.setdefault(name, {}).update(keys)
        lines = [f"extends = {json.dumps(str(SIM_TOML))}"]
        for name, keys in tables.items():
            lines += ["", f"[{name}]", *(f"{k} = {_toml_value(v)}" for k, v in keys.items())]
        self.path = directory / "service.toml"
        self.path.write_text("\n".join(lines) + "\n")


class ServiceProcess:
    """``vscbf run --config CONFIG --run-dir DIR [--once]``, its stdout and stderr in files."""

    def __init__(self, config: SimConfig, run_dir: Path, *, once: bool = False,
                 env: Mapping[str, str] | None = None):
        self.config = config
        self.run_dir = run_dir
        self.log_dir = run_dir.parent
        self.stdout_path = self.log_dir / "service.stdout"
        self.stderr_path = self.log_dir / "service.stderr"
        args = [str(VSCBF), "run", "--config", str(config.path), "--run-dir", str(run_dir)]
        if once:
            args.append("--once")
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.proc = subprocess.Popen(
                args, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                env={**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1",
                     "PYTHONFAULTHANDLER": "1", **(env or {})},
                start_new_session=True,
            )
        self.pid = self.proc.pid

    def __enter__(self) -> ServiceProcess:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.kill()

    def signal(self, signum: int) -> None:
        if self.proc.poll() is None:
            os.kill(self.pid, signum)

    def wait(self, timeout_s: float) -> int:
        return self.proc.wait(timeout_s)

    def dump_stacks(self, wait_s: float = 3.0) -> str:
        """SIGABRT a hung service: faulthandler writes every thread's stack to stderr; the log tail."""
        self.signal(signal.SIGABRT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(wait_s)
        return self.logs(12000)

    def kill(self) -> None:
        """SIGKILL the service's process group (it and the mock robot it started), then reap it."""
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.pid, signal.SIGCONT)  # a frozen group must be able to die
            os.killpg(self.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(10.0)

    def events(self) -> list[dict[str, Any]]:
        path = self.run_dir / "events.jsonl"
        if not path.exists():
            return []
        out = []
        for line in path.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):  # a line being written
                out.append(json.loads(line))
        return out

    def summary(self) -> dict[str, Any]:
        return dict(json.loads((self.run_dir / "summary.json").read_text()))

    def logs(self, chars: int = 4000) -> str:
        """The tail of stdout and stderr, for assertion messages."""
        parts = []
        for path in (self.stdout_path, self.stderr_path):
            with contextlib.suppress(OSError):
                parts.append(f"--- {path.name}\n{path.read_text(errors='replace')[-chars:]}")
        return "\n".join(parts)
