"""``vscbf bench rtde``, short: every figure is measured and the JSON has the issue's keys."""

from __future__ import annotations

import netns
import pytest

from vscbf_service.bench.rtde import bench_rtde
from vscbf_service.cli.app import build_parser

KEYS = ("received", "missed", "client_cpu_s_per_s", "ur_rtde_cpu_s_per_s", "cpu_ratio_vs_ur_rtde",
        "mock_jitter_p99_ms", "urscript_step_us_p99")


def test_the_cli_has_bench_rtde():
    args = build_parser().parse_args(["bench", "rtde", "--seconds", "3", "--servo-seconds", "1"])
    assert args.seconds == 3.0 and args.servo_seconds == 1.0 and args.backend == "mujoco"
    assert callable(args.func)


@pytest.mark.skipif(bool(netns.available()), reason="no private network namespace for ur_rtde")
def test_a_short_run_measures_every_figure():
    pytest.importorskip("rtde_receive")
    result = bench_rtde(seconds=2.0, servo_seconds=1.0, backend="kinematic")
    for key in KEYS:
        assert isinstance(result[key], int | float), key
    # 2 s at 500 Hz: about 1000 packages, each controller step between the first and the
    # last one counted as received or missed
    assert 800 <= result["received"] + result["missed"] <= 1200
    assert result["client_cpu_s_per_s"] > 0 and result["ur_rtde_cpu_s_per_s"] > 0
    assert result["cpu_ratio_vs_ur_rtde"] == pytest.approx(
        result["client_cpu_s_per_s"] / result["ur_rtde_cpu_s_per_s"])
    assert result["servo_cycles"] == 500
    assert result["urscript_steps"] >= 500  # ur_rtde's script ran through the interpreter
    assert 0 < result["urscript_step_us_p99"] <= result["urscript_step_wall_us_p99"] * 1.5
    assert result["mock_jitter_p99_ms"] >= result["mock_jitter_p50_ms"] >= 0
