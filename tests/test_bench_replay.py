"""``vscbf bench replay`` on a short setting: it runs end to end and prints its JSON keys."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from fixtures.realsense_envs import ROOT, interpreter


def test_bench_replay_prints_its_figures():
    interpreter("2.57")  # skip with the setup step's name if an environment is missing
    interpreter("2.59")
    result = subprocess.run(
        [sys.executable, "-m", "vscbf_service.cli", "bench", "replay", "--frames", "4", "--repeats", "2"],
        capture_output=True, text=True, timeout=600, cwd=ROOT, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    out = json.loads(result.stdout)
    for kind in ("bag", "db3"):
        for key in (f"{kind}_fps", f"{kind}_pyrealsense2_fps", f"{kind}_ratio_vs_pyrealsense2"):
            assert isinstance(out[key], float) and out[key] > 0, key
        # ours over theirs, from the same run (the printed fps are rounded to 0.1)
        ratio = out[f"{kind}_fps"] / out[f"{kind}_pyrealsense2_fps"]
        assert out[f"{kind}_ratio_vs_pyrealsense2"] == pytest.approx(ratio, rel=0.01)
        assert out[f"{kind}_frames_decoded"] == 4
        assert 1 <= out[f"{kind}_pyrealsense2_frames"] <= 4
        assert out[f"{kind}_same_pixels_as_pyrealsense2"] is True
        assert len(out[f"{kind}_runs_fps"]) == len(out[f"{kind}_pyrealsense2_runs_fps"]) == 2
    assert (out["width"], out["height"], out["frames"]) == (640, 480, 4)


def test_bench_replay_refuses_bad_settings():
    result = subprocess.run(
        [sys.executable, "-m", "vscbf_service.cli", "bench", "replay", "--frames", "0"],
        capture_output=True, text=True, timeout=60, cwd=ROOT, check=False,
    )  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "vscbf: error: bench replay needs --frames >= 1 and --repeats >= 1 (got 0, 5)"
    ]
