"""``vscbf bench service``: one JSON object with the latency and the sustained camera rate."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def test_bench_service_prints_latency_and_the_highest_rate_without_drops():
    vscbf = Path(sys.executable).parent / "vscbf"
    done = subprocess.run(
        [str(vscbf), "bench", "service", "--seconds", "1.5", "--latency-seconds", "2",
         "--rates", "30", "60", "--compare-marker-search"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "MUJOCO_GL": "egl"},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout)
    for key in ("latency_p50_ms", "latency_p99_ms", "max_rate_hz"):
        assert isinstance(out[key], float), key
    assert 0.0 < out["latency_p50_ms"] <= out["latency_p99_ms"] < 1000.0
    runs = {r["rate_hz"]: r for r in out["runs"]}
    assert set(runs) == {30.0, 60.0}
    for rate, r in runs.items():
        length_s = 2.0 if rate == 30.0 else 1.5
        # Every frame the camera delivered is either a cycle or counted as dropped, and the
        # camera delivers no more than its rate. How many frames a loaded machine renders and
        # serves is the benchmark's figure, not this test's: the test holds the accounting.
        assert r["cycles"] >= 10 and r["frames"] <= rate * length_s + 5, r
        assert abs(r["frames"] - (r["cycles"] + r["dropped"])) <= 3, r
        assert r["active_fraction"] > 0.0  # the real workload: the filter's constraint is active
        assert r["faults"] == {} or set(r["faults"]) <= {"frames_stale", "robot_stale"}
    sustained = [r for r, x in runs.items() if x["dropped"] == 0]
    assert out["max_rate_hz"] == (max(sustained) if sustained else 0.0)
    assert out["latency_p50_ms"] == runs[30.0]["latency_p50_ms"]
    # the latency run is --latency-seconds long (less the 5 warm-up cycles)
    assert out["latency_seconds"] == 2.0 and out["latency_samples"] == runs[30.0]["latency_samples"]
    assert 10 <= out["latency_samples"] <= 30 * 2 + 5
    # the same latency, measured again with the marker searches inline
    assert out["marker_search"] == "background"
    both = out["marker_search_comparison"]
    assert set(both) == {"background", "inline"}
    assert both["background"]["latency_p99_ms"] == out["latency_p99_ms"]
    assert 10 <= both["inline"]["latency_samples"] <= 30 * 2 + 5
