"""deploy/: the systemd unit, install.sh (dry run only), the dashboard's Zenoh config, the README."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

from vscbf_service import telemetry

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
UNIT = DEPLOY / "vscbf.service"
INSTALL = DEPLOY / "install.sh"
DASHBOARD = DEPLOY / "zenoh-dashboard.json5"
README = DEPLOY / "README.md"


def unit_entries(text: str) -> dict[str, list[tuple[str, str]]]:
    """Sections of a unit file -> (key, value) in order (keys may repeat, as systemd allows)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = line[1:-1]
            sections.setdefault(current, [])
            continue
        assert current is not None, f"entry outside a section: {raw!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not an assignment: {raw!r}"
        sections[current].append((key.strip(), value.strip()))
    return sections


@pytest.fixture(scope="module")
def unit() -> dict[str, list[tuple[str, str]]]:
    return unit_entries(UNIT.read_text())


def values(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def one(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> str:
    found = values(unit, section, key)
    assert len(found) == 1, f"[{section}] {key}= appears {len(found)} times"
    return found[0]


# --------------------------------------------------------------------------- the unit


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify(tmp_path: Path):
    # verify also checks that ExecStart's program exists; /opt/vscbf is not installed
    # here, so point it at a program that is, and keep everything else verbatim.
    text = UNIT.read_text()
    exec_start = re.search(r"^ExecStart=(\S+)", text, re.MULTILINE)
    assert exec_start is not None
    copy = tmp_path / "vscbf.service"
    copy.write_text(text.replace(exec_start.group(1), shutil.which("true") or "/bin/true", 1))
    res = subprocess.run(["systemd-analyze", "verify", "--man=no", str(copy)], capture_output=True,
                         text=True, timeout=120)
    complaints = [line for line in (res.stdout + res.stderr).splitlines() if "vscbf.service" in line]
    assert res.returncode == 0 and not complaints, res.stdout + res.stderr


def test_unit_notify_watchdog_restart(unit):
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") == "main"
    watchdog = one(unit, "Service", "WatchdogSec")
    assert re.fullmatch(r"\d+(ms|s)?", watchdog) and not watchdog.startswith("0")
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Service", "ExecStart").startswith("/opt/vscbf/venv/bin/vscbf ")
    assert one(unit, "Install", "WantedBy") == "multi-user.target"
    assert one(unit, "Unit", "StartLimitBurst")


def test_unit_runs_as_a_dedicated_user_with_hardening(unit):
    assert one(unit, "Service", "User") == "vscbf"
    assert one(unit, "Service", "Group") == "vscbf"
    for key, expected in [("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                          ("PrivateTmp", "yes"), ("ProtectKernelModules", "yes"),
                          ("ProtectKernelTunables", "yes"), ("RestrictSUIDSGID", "yes")]:
        assert one(unit, "Service", key) == expected, key
    assert one(unit, "Service", "CapabilityBoundingSet") == ""
    assert "AF_UNIX" in one(unit, "Service", "RestrictAddressFamilies")  # $NOTIFY_SOCKET


def test_unit_keeps_the_realsense_reachable(unit):
    # PrivateDevices=yes hides /dev/bus/usb: it must be off, with a closed device policy instead.
    assert values(unit, "Service", "PrivateDevices") in ([], ["no"])
    assert one(unit, "Service", "DevicePolicy") == "closed"
    assert "char-usb_device rwm" in values(unit, "Service", "DeviceAllow")
    assert {"plugdev", "video"} <= set(one(unit, "Service", "SupplementaryGroups").split())
    assert values(unit, "Service", "RestrictRealtime") in ([], ["no"])
    text = UNIT.read_text()
    comments = "\n".join(line for line in text.splitlines() if line.lstrip().startswith("#"))
    assert "PrivateDevices=yes" in comments and "USB" in comments


def test_unit_real_time_priority(unit):
    assert int(one(unit, "Service", "LimitRTPRIO")) > 0
    text = UNIT.read_text()
    assert re.search(r"^#\s*CPUSchedulingPolicy=fifo$", text, re.MULTILINE)
    assert "deploy/README.md" in text


# --------------------------------------------------------------------------- install.sh


def run_install(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(INSTALL), *args], capture_output=True, text=True, timeout=120)


def test_install_script_parses():
    res = subprocess.run(["bash", "-n", str(INSTALL)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    if shutil.which("shellcheck"):
        res = subprocess.run(["shellcheck", str(INSTALL)], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stdout


def test_install_dry_run_prints_every_step_and_changes_nothing(tmp_path: Path):
    prefix = tmp_path / "opt-vscbf"
    watched = [prefix, Path("/etc/vscbf"), Path("/etc/systemd/system/vscbf.service"),
               Path("/etc/udev/rules.d/99-vscbf-realsense.rules")]
    before = {p: p.exists() for p in watched}
    res = run_install("--dry-run", "--prefix", str(prefix))
    assert res.returncode == 0, res.stderr
    out = res.stdout
    for n in range(1, 7):
        assert f"==> {n}/6 " in out
    assert "useradd --system" in out or "user vscbf exists" in out
    assert f"{prefix}/venv" in out and "pip install" in out
    assert "/etc/vscbf/vscbf.toml" in out
    assert "/etc/systemd/system/vscbf.service" in out
    assert "99-vscbf-realsense.rules" in out
    assert 'ATTR{idVendor}=="8086"' in out and 'ATTR{idProduct}=="0b3a"' in out
    assert "systemctl enable vscbf.service" in out or "systemctl not found" in out
    assert "nothing was changed" in out
    assert {p: p.exists() for p in watched} == before


def test_install_refuses_unknown_options_and_relative_prefixes():
    res = run_install("--dry-run", "--bogus")
    assert res.returncode == 2 and "--bogus" in res.stderr
    res = run_install("--dry-run", "--prefix", "opt/vscbf")
    assert res.returncode == 2 and "absolute" in res.stderr


# --------------------------------------------------------------------------- dashboard config


def test_dashboard_config_is_a_multicast_free_client_of_the_default_endpoint():
    import zenoh

    conf = zenoh.Config.from_file(str(DASHBOARD))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == list(telemetry.TelemetryConfig().listen)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_dashboard_config_receives_telemetry():
    import zenoh

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = telemetry.TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",))
    conf = zenoh.Config.from_file(str(DASHBOARD))
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("connect/timeout_ms", "5000")  # bounded here; the file waits forever
    with telemetry.TelemetryPublisher(cfg) as pub:
        assert pub.wait_ready(10.0), pub.error
        with zenoh.open(conf) as dashboard:
            events = dashboard.declare_subscriber("vscbf/ur3/event", zenoh.handlers.FifoChannel(64))
            try:
                deadline = time.monotonic() + 10.0
                sample = None
                while sample is None and time.monotonic() < deadline:
                    pub.publish_event("hello")
                    time.sleep(0.01)
                    sample = events.try_recv()
                assert sample is not None
                assert json.loads(sample.payload.to_bytes())["schema"] == telemetry.SCHEMA_EVENT
                replies = list(dashboard.get("vscbf/ur3/status", timeout=10.0))
                assert replies and replies[0].ok is not None
                assert json.loads(replies[0].ok.payload.to_bytes())["schema"] == telemetry.SCHEMA_STATUS
            finally:
                events.undeclare()


# --------------------------------------------------------------------------- README


def readme_table(heading: str) -> dict[str, str]:
    """The rows ``| `field` | ... |`` of the first table under the README heading ``heading...``."""
    lines = README.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(heading))
    rows: dict[str, str] = {}
    for line in lines[start + 1:]:
        if line.startswith("#") or (rows and not line.startswith("|")):
            break
        m = re.fullmatch(r"\| `([^`]+)` \| (.*) \|", line)
        if m:
            rows[m.group(1)] = m.group(2)
    return rows


@pytest.mark.parametrize(
    ("heading", "fields"),
    [
        ("#### `vscbf.state/1`", telemetry.STATE_FIELDS),
        ("#### `constraints[i]`", telemetry.CONSTRAINT_FIELDS),
        ("#### `target,", telemetry.ESTIMATOR_FIELDS),
        ("#### `vscbf.event/1`", telemetry.EVENT_FIELDS),
        ("#### `vscbf.image/1`", telemetry.IMAGE_FIELDS),
        ("#### `vscbf.status/1`", telemetry.STATUS_FIELDS),
        ("#### `vscbf.config/1`", telemetry.CONFIG_FIELDS),
        ("#### `vscbf.cmd/1`", telemetry.COMMAND_FIELDS),
    ],
)
def test_readme_schema_tables_match_the_code(heading, fields):
    assert readme_table(heading) == {k: v.replace("|", "/") for k, v in fields.items()}


def test_readme_lists_every_telemetry_setting_with_its_default():
    rows = readme_table("## Telemetry")
    defaults = telemetry.TelemetryConfig().as_dict()
    assert set(rows) == {f.name for f in dataclasses.fields(telemetry.TelemetryConfig)}
    for name, default in defaults.items():
        assert rows[name].startswith(f"`{json.dumps(default)}`"), name


def test_readme_covers_real_time_and_the_journal():
    text = README.read_text()
    assert "## Real-time priority" in text and "LimitRTPRIO" in text and "SCHED_FIFO" in text
    assert "## Reading the journal" in text and "journalctl -u vscbf" in text
