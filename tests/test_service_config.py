"""The service's configuration files: sim, the real set-up, replay; ``extends``; the [service] checks."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from service_process import free_port

from vscbf_service.config import config_dir, load_config
from vscbf_service.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent


def test_the_three_set_ups_load_and_differ_where_they_should():
    sim = load_config(config_dir() / "sim.toml")
    real = load_config(config_dir() / "ur3-d435i.toml")
    replay = load_config(config_dir() / "replay.toml")
    core = load_config()
    assert (sim.service.camera, real.service.camera, replay.service.camera) == ("sim", "realsense", "replay")
    assert sim.service.start_mock_robot and not real.service.start_mock_robot
    assert sim.rtde.host == "127.0.0.1" and real.rtde.host != "127.0.0.1"
    assert real.service.realtime_priority > 0 and real.service.lock_memory
    # everything not set is core.toml's: the control core is the same in all three
    # (but a recording need not show the gripper's fiducial: replay's y_ξ is given)
    for cfg in (sim, real, replay):
        assert cfg.estimator == core.estimator and cfg.filter == core.filter
        assert dataclasses.replace(cfg.camera, end_effector_fiducial_id=9) == core.camera
    assert replay.camera.end_effector_fiducial_id == -1
    assert sim.telemetry.listen == ("tcp/127.0.0.1:7447",) and not sim.telemetry.multicast_scouting


def test_extends_overrides_table_by_table_and_key_by_key(tmp_path):
    base = tmp_path / "base.toml"
    base.write_text('[loop]\nrate_hz = 15.0\nexcitation_s = 2.0\n[service]\ncamera = "sim"\n')
    child = tmp_path / "child.toml"
    child.write_text('extends = "base.toml"\n[loop]\nrate_hz = 60.0\n')
    cfg = load_config(child)
    assert cfg.loop.rate_hz == 60.0 and cfg.loop.excitation_s == 2.0 and cfg.service.camera == "sim"


def test_extends_errors_name_the_problem(tmp_path):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text('extends = "b.toml"\n')
    b.write_text('extends = "a.toml"\n')
    with pytest.raises(ConfigError, match="cycle"):
        load_config(a)
    c = tmp_path / "c.toml"
    c.write_text('extends = "missing.toml"\n')
    with pytest.raises(ConfigError, match="no such file"):
        load_config(c)


@pytest.mark.parametrize(("body", "key"), [
    ('[service]\ncamera = "replay"\n', "service.recording"),
    ("[service]\nobstacle_marker_ids = [1, 2]\n", "service.obstacle_marker_ids"),
    ('[service]\nobstacle_names = ["a"]\n', "service.obstacle_names"),
    ("[service]\nrealtime_priority = 120\n", "service.realtime_priority"),
    ("[service]\nframe_timeout_s = 0\n", "service.frame_timeout_s"),
    ('[service]\nlog_format = "xml"\n', "service.log_format"),
    ("[task]\ngoal_px = -1\n", "task.goal_px"),
    ("[task]\ny_d1_px = [1.0]\n", "task.y_d1_px"),
])
def test_bad_service_and_task_settings_are_refused_with_their_key(tmp_path, body, key):
    path = tmp_path / "bad.toml"
    path.write_text(f'extends = "{config_dir() / "core.toml"}"\n{body}')
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(path)


def test_a_recording_replays_through_the_service_against_the_mock_robot(tmp_path):
    """config/replay.toml's set-up: a recording's frames through the loop, commands to the mock."""
    vscbf = Path(sys.executable).parent / "vscbf"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    bag = tmp_path / "rec.bag"
    done = subprocess.run([str(vscbf), "record", "--source", "sim", "--out", str(bag), "--frames", "45"],
                          capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    config = tmp_path / "replay.toml"
    config.write_text(
        f'extends = "{config_dir() / "replay.toml"}"\n'
        f"[rtde]\nrtde_port = {free_port()}\nsecondary_port = {free_port()}\ndashboard_port = {free_port()}\n"
        f'[service]\nrecording = "{bag}"\nrun_dir = "{tmp_path}"\n'
        f'[telemetry]\nrobot = "replay{os.getpid()}"\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
    )
    run_dir = tmp_path / "run"
    done = subprocess.run([str(vscbf), "run", "--config", str(config), "--once", "--run-dir", str(run_dir)],
                          capture_output=True, text=True, timeout=180, env=env)
    # the recording ends before the task can: --once reports the task not done
    assert done.returncode == 1, done.stderr[-3000:]
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    kinds = [e["kind"] for e in events]
    assert "camera_ended" in [e["data"].get("fault") for e in events if e["kind"] == "fault"], kinds
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["cycles"] >= 30 and summary["frames_received"] == 45
    assert summary["failure"] == "camera source ended"
