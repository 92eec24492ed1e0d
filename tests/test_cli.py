"""The ``vscbf`` command line: subcommands, the kinematic demo, the control benchmark."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from vscbf_service.cli import build_parser, main


def test_help_lists_the_subcommands(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for name in ("demo", "bench", "experiment", "mock-robot", "record", "replay"):
        assert name in out


def test_demo_kinematic_writes_summary_and_plots(tmp_path, capsys):
    assert main(["demo", "kinematic", "--mode", "exact", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "exact" / "summary.json").read_text())
    assert summary["mode"] == "exact"
    assert summary["final_pixel_error_px"] < 0.5
    assert summary["min_h"] >= 0.0
    for png in ("h.png", "pixel_error.png", "theta_error.png", "joint_speeds.png", "image_trajectory.png"):
        data = (tmp_path / "exact" / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_control_prints_one_json_object():
    res = subprocess.run(
        [sys.executable, "-m", "vscbf_service.cli", "bench", "control", "--cycles", "400"],
        capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    for key in ("cycle_p50_us", "cycle_p99_us", "solve_p50_us", "speedup_vs_cvxpy"):
        assert isinstance(data[key], float) and data[key] > 0
    assert data["cycles"] == 400
    assert data["failed_cycles"] == 0
    # the certification's scaling, counted (DAQP returns the optimum: none expected)
    assert data["scaled_cycles"] == 0 and data["scale_min"] == 1.0
    # the like-for-like replay: every cycle's QP, to every solver
    assert data["replayed_qps"] == 400 and data["solvers_missing"] == []
    assert isinstance(data["speedup_vs_cvxpy_dpp"], float) and data["speedup_vs_cvxpy_dpp"] > 0
    for name in ("vscbf", "vscbf_osqp", "proxqp", "daqp", "piqp", "clarabel", "cvxpy_dpp"):
        entry = data["solvers"][name]
        for key in ("p50_us", "p99_us", "iterations_p50", "max_distance"):
            assert key in entry, (name, key)
        assert entry["p50_us"] > 0 and entry["failures"] == 0
        # every backend's iterations, daqp's and clarabel's too (qpsolvers drops those two)
        assert isinstance(entry["iterations_p50"], float) and entry["iterations_p50"] >= 1.0, name
    # at equal accuracy: the active-set answers agree with the reference to ~1e-8 rad/s
    assert data["solvers"]["vscbf"]["max_distance"] < 1e-6
    assert data["solvers"]["daqp"]["max_distance"] < 1e-6
    assert data["fastest_other_backend"] in data["solvers"]


def test_bad_config_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[filter]\nmode = 'fast'\n")
    assert main(["demo", "kinematic", "--config", str(bad), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "filter.mode" in err


def test_parser_builds():
    assert build_parser().prog == "vscbf"
