"""Camera drivers: one :class:`CameraSource` face over every producer of RGB-D frames.

- :class:`RecordingSource`: RealSense recordings (ROS1 .bag, rosbag2 .db3) without
  librealsense, through :mod:`drivers.camera.rsbag` (a pyrealsense2-like surface);
- ``RealSenseSource`` (:mod:`drivers.camera.realsense`): a live D435i, registered only
  when pyrealsense2 imports (``pip install 'vscbf[realsense]'``);
- :class:`BagRecorder`: any source's frames (and joint states) as a RealSense .bag.

:func:`open_source` builds a source by name: ``"realsense"`` or a file path. The simulated
eye-in-hand camera implements the same face in the simulator's package
(:class:`sim.camera_source.MujocoSource`): drivers never import the simulator.
Heavy modules (MuJoCo, rosbags, OpenCV, pyrealsense2) load on first use.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivers.camera.source import CameraSource, EndOfStream, SourceState
from vscbf_service.errors import CameraError

__all__ = [
    "SOURCES",
    "BagRecorder",
    "CameraSource",
    "EndOfStream",
    "RecordingSource",
    "SourceState",
    "open_source",
    "realsense_available",
]


def realsense_available() -> bool:
    """True when pyrealsense2 can be imported (the live driver is usable)."""
    return importlib.util.find_spec("pyrealsense2") is not None


def _realsense(**kwargs: Any) -> CameraSource:
    from drivers.camera.realsense import RealSenseSource

    return RealSenseSource(**kwargs)


#: source factories by name; "realsense" only when pyrealsense2 is installed
SOURCES: dict[str, Callable[..., CameraSource]] = {}
if realsense_available():
    SOURCES["realsense"] = _realsense


def open_source(spec: str, **kwargs: Any) -> CameraSource:
    """A source by name (``"realsense"``) or a recording's path (.bag, .db3)."""
    if spec in SOURCES:
        return SOURCES[spec](**kwargs)
    if spec == "realsense":
        raise CameraError("realsense: pyrealsense2 is not installed; pip install 'vscbf[realsense]'")
    if spec == "sim":
        raise CameraError("sim: the simulated camera is sim.camera_source.MujocoSource(scene, ...)")
    path = Path(spec)
    if path.suffix in (".bag", ".db3") or path.exists():
        from drivers.camera.recording_source import RecordingSource

        return RecordingSource(path, **kwargs)
    raise CameraError(f"unknown camera source {spec!r}: one of {sorted(SOURCES)} or a .bag/.db3 file")


def __getattr__(name: str) -> Any:
    if name == "RecordingSource":
        from drivers.camera.recording_source import RecordingSource

        return RecordingSource
    if name == "BagRecorder":
        from drivers.camera.recorder import BagRecorder

        return BagRecorder
    raise AttributeError(f"module 'drivers.camera' has no attribute {name!r}")
