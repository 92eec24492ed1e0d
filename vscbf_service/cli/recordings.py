"""``vscbf record`` and ``vscbf replay``: make recordings and look at them with the perception.

``register(subparsers)`` adds both subcommands to the ``vscbf`` parser:

- ``vscbf record --source sim|realsense|FILE --out PATH.bag [--frames N]``: writes any
  source's frames (and the robot's joint states, where the source knows them) as a
  RealSense-layout ROS1 .bag that pyrealsense2 plays back. ``sim`` renders the scene
  with the simulated arm sweeping its joints slowly; ``realsense`` streams a live D435i.
- ``vscbf replay FILE [--plot DIR]``: runs the perception on a recording (.bag or .db3)
  and prints, per frame, the markers, the target and place features, the obstacles and
  their depths; ``--plot`` draws each frame with what was found into DIR.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from vscbf_service.errors import VscbfError

#: joint velocities of the ``record --source sim`` sweep [rad/s]
SIM_SWEEP_RAD_S = (0.15, 0.0, 0.0, 0.0, 0.0, 0.25)


class _SweepingArm:
    """A simulated arm that advances one camera period per state() (for ``record --source sim``)."""

    def __init__(self, scene: Any, fps: int):
        from sim.scene import Simulation

        self.sim = Simulation(scene)
        self.sim.speedj(SIM_SWEEP_RAD_S)
        self.period_s = 1.0 / fps
        self.first = True

    def state(self) -> SimpleNamespace:
        if not self.first:
            self.sim.step(self.period_s)
        self.first = False
        return SimpleNamespace(q_rad=tuple(self.sim.q), timestamp_s=self.sim.time_s)


def _source(args: argparse.Namespace) -> Any:
    from drivers.camera import open_source

    if args.source == "sim":
        os.environ.setdefault("MUJOCO_GL", "egl")
        from sim.scene import load_scene

        scene = load_scene(args.scene)
        from sim.camera_source import MujocoSource

        return MujocoSource(scene, robot=_SweepingArm(scene, args.fps))
    if args.source == "realsense":
        return open_source("realsense", width=args.width, height=args.height, fps=args.fps)
    return open_source(args.source)


def cmd_record(args: argparse.Namespace) -> int:
    """Record ``--frames`` frames of ``--source`` into ``--out``."""
    from drivers.camera.recorder import BagRecorder

    out = Path(args.out)
    if out.suffix != ".bag":
        raise VscbfError(f"{out}: the recorder writes ROS1 .bag files (give a path ending in .bag)")
    frames = args.frames
    if frames is None and args.source in ("sim", "realsense"):
        frames = 30
    with _source(args) as source, BagRecorder(out, fps=args.fps, overwrite=args.overwrite) as rec:
        for frame in source.frames(frames):
            rec.write(frame, source.joint_positions_rad)
        count = rec.frames_written
    print(f"recorded {count} frames of {args.source} to {out}")
    return 0


def _fmt_px(y: np.ndarray) -> str:
    return f"({y[0]:.1f}, {y[1]:.1f}) px"


def describe(result: Any, frame: Any) -> str:
    """One line per frame: markers, features with depths, obstacles with radius and depth."""
    parts = [f"frame {result.frame_number} t={result.device_timestamp_s:.3f} s"]
    ids = sorted(d.marker_id for d in result.detections)
    parts.append(f"markers {ids}")
    for label, point in (("target", result.target), ("place", result.place)):
        obs = point.observation
        if obs is None:
            parts.append(f"{label} {point.marker_id} {point.outcome.name}")
        else:
            parts.append(
                f"{label} {point.marker_id} {point.outcome.name} {_fmt_px(obs.y_px)} z={obs.depth_m:.3f} m"
            )
    for o in result.obstacles:
        obs = o.observation
        if obs is None:
            parts.append(f"obstacle {o.marker_id} {o.outcome.name}")
        else:
            parts.append(
                f"obstacle {o.marker_id} {o.outcome.name} {_fmt_px(obs.y_px)} r={obs.r_px:.1f} px "
                f"z_min={obs.z_min_m:.3f} m"
            )
    valid = frame.valid_depth
    if valid.any():
        d = frame.depth_m[valid]
        parts.append(f"depth {float(d.min()):.3f}..{float(d.max()):.3f} m ({100 * valid.mean():.0f}% valid)")
    else:
        parts.append("depth none valid")
    if result.support_plane is not None:
        parts.append(f"plane inliers {100 * result.support_plane.inlier_fraction:.0f}%")
    return "; ".join(parts)


def draw(result: Any, frame: Any, path: Path) -> None:
    """Colour with the markers, features and obstacle circles, next to the depth, as a PNG."""
    import cv2

    img = cv2.cvtColor(np.ascontiguousarray(frame.color), cv2.COLOR_RGB2BGR)
    for d in result.detections:
        cv2.polylines(img, [np.rint(d.corners).astype(np.int32)], True, (0, 255, 0), 1)
        c = tuple(int(x) for x in np.rint(d.centre))
        cv2.putText(img, str(d.marker_id), c, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 255, 255), 1)
    for point, colour in ((result.target, (255, 0, 0)), (result.place, (255, 0, 255))):
        if point.observation is not None:
            y = tuple(int(x) for x in np.rint(point.observation.y_px))
            cv2.drawMarker(img, y, colour, cv2.MARKER_CROSS, 12, 2)
    for obs in result.visible_obstacles():
        y = tuple(int(x) for x in np.rint(obs.y_px))
        cv2.circle(img, y, math.ceil(obs.r_px), (0, 0, 255), 1)
    valid = frame.valid_depth
    near, far = (
        (float(np.min(frame.depth_m[valid])), float(np.max(frame.depth_m[valid]))) if valid.any() else (0, 1)
    )
    depth = np.nan_to_num(frame.depth_m, nan=far)
    depth8 = np.clip((far - depth) / max(far - near, 1e-6) * 255, 0, 255).astype(np.uint8)  # near is hot
    depth_img = cv2.applyColorMap(depth8, cv2.COLORMAP_TURBO)
    depth_img[~valid] = 0
    if not cv2.imwrite(str(path), np.hstack([img, depth_img])):
        raise VscbfError(f"{path}: cannot write the plot")


def cmd_replay(args: argparse.Namespace) -> int:
    """Run the perception on every frame of a recording and print (and draw) what it sees."""
    from drivers.camera.recording_source import RecordingSource
    from sim.scene import load_scene
    from vscbf_service.perception import Perception

    scene = load_scene(args.scene)
    perception = Perception(scene.object.marker.marker_id, scene.place.marker.marker_id, scene.obstacle_ids)
    plot_dir = Path(args.plot) if args.plot else None
    if plot_dir is not None:
        plot_dir.mkdir(parents=True, exist_ok=True)
    n = 0
    with RecordingSource(args.file, real_time=args.real_time) as source:
        for frame in source.frames(args.frames):
            result = perception(frame)
            line = describe(result, frame)
            if source.joint_positions_rad is not None:
                line += "; q [" + ", ".join(f"{q:.3f}" for q in source.joint_positions_rad) + "] rad"
            print(line)
            if plot_dir is not None:
                draw(result, frame, plot_dir / f"frame_{n:05d}.png")
            n += 1
    print(f"{n} frames from {args.file}" + (f"; plots in {plot_dir}" if plot_dir else ""))
    return 0


def register(subparsers: Any) -> None:
    """Add ``record`` and ``replay`` to an argparse subparsers object (``set_defaults(func=...)``)."""
    rec = subparsers.add_parser(
        "record", help="record a camera source (sim, realsense, or a recording) as a RealSense .bag"
    )
    rec.add_argument("--source", required=True, help="sim, realsense, or a .bag/.db3 file")
    rec.add_argument("--out", required=True, help="output .bag path")
    rec.add_argument("--frames", type=int, default=None, help="frames to record (default: 30; a file: all)")
    rec.add_argument("--scene", default="paper", help="scene for --source sim (default: paper)")
    rec.add_argument("--fps", type=int, default=30, help="frame rate [Hz] (default: 30)")
    rec.add_argument("--width", type=int, default=640, help="realsense width [px]")
    rec.add_argument("--height", type=int, default=480, help="realsense height [px]")
    rec.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    rec.set_defaults(func=cmd_record)

    rep = subparsers.add_parser("replay", help="run the perception on a recording and print what it sees")
    rep.add_argument("file", help="a RealSense .bag or .db3 recording")
    rep.add_argument("--scene", default="paper", help="scene whose marker ids to look for (default: paper)")
    rep.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    rep.add_argument("--plot", metavar="DIR", default=None, help="draw each frame with its findings into DIR")
    rep.add_argument("--real-time", action="store_true", help="keep the recording's pace")
    rep.set_defaults(func=cmd_replay)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry: ``python -m vscbf_service.cli.recordings record|replay ...``."""
    parser = argparse.ArgumentParser(prog="vscbf")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except VscbfError as error:
        print(f"vscbf {args.command}: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
