"""``vscbf bench replay``: decoding RealSense recordings, rsbag against pyrealsense2.

The benchmark makes its own recordings with librealsense's recorder (a software
device in the pinned environments ``.venv-rs257``, which writes ROS1 .bag, and
``.venv-rs259``, which writes rosbag2 .db3 with PNG-compressed frames; made by
``deploy/setup-realsense-test-envs.sh``): ``--frames`` 640×480 depth (Z16) and
colour (RGB8) frame pairs, the content of the test fixtures
(``tests/fixtures/make_recordings.py``). Each file is then played ``--repeats``
times by :mod:`drivers.camera.rsbag` in this process and by pyrealsense2 in its
environment (:mod:`vscbf_service.bench.replay_pyrealsense2`, the version that wrote the
file), alternately, so that both see the same load. One play is timed from
``pipeline.start()`` to the last complete frameset, in non-real-time playback,
with each frame's depth and colour taken as full numpy arrays. pyrealsense2
runs in one long-lived process per file that serves every play, so both sides
are loaded and warm; an untimed first pass on each side checks that both
delivered the same pixels (crc32 per frameset).

Prints one JSON object; the figures are medians over the repeats:
``bag_fps``, ``db3_fps`` (framesets per second, goal ≥ 200), their pyrealsense2
counterparts ``bag_pyrealsense2_fps``, ``db3_pyrealsense2_fps``, and
``bag_ratio_vs_pyrealsense2``, ``db3_ratio_vs_pyrealsense2`` (ours over theirs,
goal ≥ 1).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import tempfile
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from vscbf_service.errors import CameraError

ROOT = Path(__file__).resolve().parents[2]
RECORDER = ROOT / "tests" / "fixtures" / "make_recordings.py"
PLAYER = Path(__file__).resolve().parent / "replay_pyrealsense2.py"
#: the pinned pyrealsense2 environments: which writes (and then plays) which layout
ENVS = {"bag": ("2.57", ROOT / ".venv-rs257"), "db3": ("2.59", ROOT / ".venv-rs259")}
WIDTH, HEIGHT = 640, 480
GOAL_FPS = 200.0
GOAL_RATIO = 1.0
#: a librealsense subprocess that takes longer has hung [s]
SUBPROCESS_TIMEOUT_S = 600


def _python(kind: str) -> Path:
    version, env = ENVS[kind]
    python = env / "bin" / "python"
    if not python.exists():
        raise CameraError(
            f"pyrealsense2 {version} environment {env} is missing: "
            "run bash deploy/setup-realsense-test-envs.sh"
        )
    return python


def _run(kind: str, *args: str | Path) -> str:
    """Run a script under the ``kind`` pyrealsense2 interpreter; its stdout."""
    cmd = [str(_python(kind)), *map(str, args)]
    name = Path(str(args[0])).name
    try:
        result = subprocess.run(
            cmd, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S, check=False
        )
    except subprocess.TimeoutExpired as error:
        raise CameraError(f"{name} under pyrealsense2 did not finish in {error.timeout} s") from error
    if result.returncode != 0:
        tail = result.stderr.strip().splitlines()[-1:] or ["(no output)"]
        raise CameraError(f"{name} under pyrealsense2 failed ({result.returncode}): {tail[0]}")
    return result.stdout


def make_recording(kind: str, path: Path, frames: int) -> None:
    """Record ``frames`` 640×480 depth+colour pairs with librealsense into ``path``."""
    _run(kind, RECORDER, path, "-", "--frames", str(frames), "--width", str(WIDTH), "--height", str(HEIGHT))


def play_rsbag(path: Path, checksums: bool = False) -> dict[str, Any]:
    """One timed play of ``path`` with rsbag, as :mod:`.replay_pyrealsense2` plays it."""
    from drivers.camera import rsbag as rs

    sums: list[list[int]] = []
    frames = 0
    t0 = time.perf_counter()
    last = t0
    cfg = rs.config()
    cfg.enable_device_from_file(str(path), repeat_playback=False)
    pipe = rs.pipeline()
    profile = pipe.start(cfg)
    profile.get_device().as_playback().set_real_time(False)
    while True:
        ok, frameset = pipe.try_wait_for_frames(2000)
        if not ok:
            break
        depth, color = frameset.get_depth_frame(), frameset.get_color_frame()
        if not depth or not color:
            continue
        z = np.asanyarray(depth.get_data())
        rgb = np.asanyarray(color.get_data())
        frames += 1
        last = time.perf_counter()
        if checksums:
            sums.append([depth.get_frame_number(), zlib.crc32(z.tobytes()), zlib.crc32(rgb.tobytes())])
    pipe.stop()
    out: dict[str, Any] = {"frames": frames, "seconds": last - t0}
    if checksums:
        out["checksums"] = sums
    return out


class PyRealSense2Player:
    """pyrealsense2 playing recordings in its own environment, one process for many plays."""

    def __init__(self, kind: str):
        self.kind = kind
        self._proc = subprocess.Popen(
            [str(_python(kind)), str(PLAYER)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    def play(self, path: Path, checksums: bool = False) -> dict[str, Any]:
        """One timed play of ``path`` (see :mod:`.replay_pyrealsense2`)."""
        proc = self._proc
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(f"{path}{' --checksums' if checksums else ''}\n")
        proc.stdin.flush()
        line = proc.stdout.readline()
        if not line:
            err = proc.stderr.read() if proc.stderr is not None else ""
            tail = err.strip().splitlines()[-1:] or ["(no output)"]
            raise CameraError(f"pyrealsense2 {ENVS[self.kind][0]} player exited: {tail[0]}")
        out: dict[str, Any] = json.loads(line)
        if "error" in out:
            raise CameraError(f"pyrealsense2 {ENVS[self.kind][0]} cannot play {path}: {out['error']}")
        return out

    def close(self) -> None:
        """End the player process."""
        if self._proc.stdin is not None:
            self._proc.stdin.close()
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


def _fps(run: dict[str, Any]) -> float:
    return float(run["frames"]) / run["seconds"] if run["seconds"] > 0 else 0.0


def bench_replay(frames: int = 300, repeats: int = 5, workdir: Path | None = None) -> dict[str, Any]:
    """Make the two recordings, play each ``repeats`` times per side; the figures (module doc)."""
    if frames < 1 or repeats < 1:
        raise CameraError(f"bench replay needs --frames >= 1 and --repeats >= 1 (got {frames}, {repeats})")
    result: dict[str, Any] = {
        "frames": frames,
        "width": WIDTH,
        "height": HEIGHT,
        "repeats": repeats,
        "goal_fps": GOAL_FPS,
        "goal_ratio": GOAL_RATIO,
        "cpu_count": os.cpu_count(),
        "load_avg_1min_before": round(os.getloadavg()[0], 2),
    }
    with tempfile.TemporaryDirectory(prefix="vscbf-bench-replay-", dir=workdir) as tmp:
        for kind in ("bag", "db3"):
            path = Path(tmp) / f"bench.{kind}"
            make_recording(kind, path, frames)
            player = PyRealSense2Player(kind)
            try:
                # the untimed pass first: both sides load their code and the file is cached
                ours_check = play_rsbag(path, checksums=True)["checksums"]
                theirs_check = player.play(path, checksums=True)["checksums"]
                ours_runs, theirs_runs = [], []
                for _ in range(repeats):  # in turns, so that both see the same load
                    ours_runs.append(play_rsbag(path))
                    theirs_runs.append(player.play(path))
            finally:
                player.close()
            mine = {n: (d, c) for n, d, c in ours_check}
            ours_fps = statistics.median(_fps(r) for r in ours_runs)
            theirs_fps = statistics.median(_fps(r) for r in theirs_runs)
            result.update(
                {
                    f"{kind}_fps": round(ours_fps, 1),
                    f"{kind}_pyrealsense2_fps": round(theirs_fps, 1),
                    f"{kind}_ratio_vs_pyrealsense2": round(ours_fps / theirs_fps, 3) if theirs_fps else None,
                    f"{kind}_runs_fps": [round(_fps(r), 1) for r in ours_runs],
                    f"{kind}_pyrealsense2_runs_fps": [round(_fps(r), 1) for r in theirs_runs],
                    f"{kind}_frames_decoded": min(r["frames"] for r in ours_runs),
                    f"{kind}_pyrealsense2_frames": min(r["frames"] for r in theirs_runs),
                    f"{kind}_pyrealsense2_version": ENVS[kind][0],
                    f"{kind}_file_bytes": path.stat().st_size,
                    f"{kind}_same_pixels_as_pyrealsense2": bool(theirs_check)
                    and all(mine.get(n) == (d, c) for n, d, c in theirs_check),
                }
            )
    result["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
    return result
