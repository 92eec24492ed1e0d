"""``vscbf calibrate end-effector [--config FILE] [--frames N]``: measure y_ξ from the configured camera.

The camera source is the configuration's ``service.camera``: ``sim`` renders the scene
with the arm at its start pose, ``realsense`` reads the live camera, ``recording`` a
recording. The gripper's fiducial (``camera.end_effector_fiducial_id``) is detected at
full resolution in the first frames; y_ξ is the median of its centre over ``N`` sightings,
accepted when every sighting lies within ``camera.end_effector_tolerance_px`` of it. The
value is printed as the lines to put in the configuration (for a set-up that cannot see
the fiducial while running: ``end_effector_fiducial_id = -1`` and this ``end_effector_px``).
Exit status 0 when measured, 1 when not (the cause on stderr), 2 on a bad configuration.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from vscbf_service.config import config_dir, load_config


def register(subparsers: Any) -> None:
    """Add the ``calibrate`` group (``end-effector``) to the ``vscbf`` parser's subparsers."""
    cal = subparsers.add_parser("calibrate", help="measure what the controller needs from the image")
    sub = cal.add_subparsers(dest="calibrate", metavar="WHAT", required=True)
    ee = sub.add_parser(
        "end-effector", help="y_xi: the image of the gripper's fiducial (the end effector's pixel)",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    ee.add_argument("--config", default=None, help="configuration file (default: config/sim.toml)")
    ee.add_argument("--frames", type=int, default=None,
                    help="sightings to take the median of (default: camera.end_effector_frames)")
    ee.set_defaults(func=_cmd_end_effector)


def _source(cfg: Any, path: Path) -> Any:
    svc = cfg.service
    if svc.camera == "sim":
        from sim.camera_source import MujocoSource
        from sim.scene import load_scene
        from vscbf_service.runtime.run_cli import _resolve

        scene = load_scene(_resolve(svc.scene, path))
        start = tuple(scene.robot.start_q_rad)
        return MujocoSource(scene, joints=lambda: start)
    from vscbf_service.runtime.run_cli import build_camera

    return build_camera(cfg, path, None)[0]


def _cmd_end_effector(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from vscbf_service.perception.end_effector import measure_end_effector

    path = Path(args.config) if args.config else config_dir() / "sim.toml"
    cfg = load_config(path)
    cam = cfg.camera
    n = args.frames if args.frames is not None else cam.end_effector_frames
    if n < 1:
        print(f"vscbf calibrate end-effector: --frames must be >= 1, got {n}", file=sys.stderr)
        return 2
    if cam.end_effector_fiducial_id < 0:
        print("vscbf calibrate end-effector: camera.end_effector_fiducial_id is -1 (no fiducial): "
              "set it to the id of the gripper's AprilTag", file=sys.stderr)
        return 2
    source = _source(cfg, path)
    try:
        source.start()
        reading, read = measure_end_effector(source.frames(), cam.end_effector_fiducial_id, n,
                                             cam.end_effector_tolerance_px)
    finally:
        source.close()
    if reading.status != "measured" or reading.y_px is None:
        cause = reading.cause(cam.end_effector_tolerance_px) or (
            f"the fiducial (id {cam.end_effector_fiducial_id}) was seen fully in {reading.sightings} "
            f"of {read} frames, {n} needed")
        print(f"vscbf calibrate end-effector: y_xi not measured: {cause}", file=sys.stderr)
        return 1
    u, v = (float(x) for x in reading.y_px)
    print("[camera]")
    print(f"end_effector_px = [{u:.2f}, {v:.2f}]  # y_xi: fiducial {cam.end_effector_fiducial_id}, "
          f"median of {reading.sightings} sightings, spread {reading.spread_px:.2f} px")
    print(json.dumps({"end_effector_px": [u, v], "spread_px": reading.spread_px,
                      "sightings": reading.sightings, "frames_read": read,
                      "fiducial_id": cam.end_effector_fiducial_id}), file=sys.stderr)
    return 0
