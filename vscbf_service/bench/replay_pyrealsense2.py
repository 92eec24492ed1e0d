"""pyrealsense2's side of ``vscbf bench replay``: play a recording as fast as it goes.

Runs under an interpreter that has pyrealsense2 (``.venv-rs257`` or ``.venv-rs259``,
made by ``deploy/setup-realsense-test-envs.sh``), not the project's, and needs
nothing of the project:

    python replay_pyrealsense2.py

Reads requests from stdin, one a line (``RECORDING`` or ``RECORDING --checksums``),
plays each and answers it on stdout with one JSON line; exits at the end of stdin.
One process serves every play of a benchmark, so that pyrealsense2 is loaded and
warm as rsbag is in ``vscbf``'s process, and the two sides can take turns. An
answer has ``frames`` (complete depth+colour framesets delivered),
``seconds`` (from ``pipeline.start()`` to the last frameset, non-real-time playback,
each frame's pixels taken as numpy arrays, as ``vscbf bench replay`` does with
rsbag) and, with ``--checksums`` (an untimed pass), ``checksums``: per frameset
``[depth frame number, crc32 of depth, crc32 of colour]``.
"""

from __future__ import annotations

import json
import sys
import time
import zlib

import numpy as np
import pyrealsense2 as rs

#: longest wait for the next frameset before the file is taken as ended [ms]
TIMEOUT_MS = 2000


def play(path: str, checksums: bool) -> dict[str, object]:
    """Play ``path`` once; see the module doc."""
    sums: list[list[int]] = []
    frames = 0
    t0 = time.perf_counter()
    last = t0
    cfg = rs.config()
    cfg.enable_device_from_file(path, repeat_playback=False)
    pipe = rs.pipeline()
    profile = pipe.start(cfg)
    profile.get_device().as_playback().set_real_time(False)
    while True:
        ok, frameset = pipe.try_wait_for_frames(TIMEOUT_MS)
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
    out: dict[str, object] = {"frames": frames, "seconds": last - t0}
    if checksums:
        out["checksums"] = sums
    return out


def main() -> int:
    """Serve play requests from stdin until it ends."""
    for line in sys.stdin:
        request = line.rstrip("\n")
        if not request:
            continue
        path, _, option = request.partition(" --")
        try:
            answer = play(path, option == "checksums")
        except RuntimeError as error:
            answer = {"error": f"{type(error).__name__}: {error}"}
        print(json.dumps(answer), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
