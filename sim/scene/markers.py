"""AprilTag 36h11 marker images and their PNG textures (cached)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

#: the fiducial dictionary of every scene (cv2.aruco.DICT_APRILTAG_36h11)
MARKER_DICTIONARY = cv2.aruco.DICT_APRILTAG_36h11
#: cells across a 36h11 tag including its black border; the texture adds one white cell a side
_TAG_CELLS = 8
_PLATE_CELLS = _TAG_CELLS + 2


# --------------------------------------------------------------------------- markers


def marker_cache_dir() -> Path:
    """Where marker textures are written (``$VSCBF_CACHE`` or the system temp dir)."""
    root = Path(os.environ.get("VSCBF_CACHE", Path(tempfile.gettempdir()) / "vscbf-cache"))
    path = root / "markers"
    path.mkdir(parents=True, exist_ok=True)
    return path


def marker_image(marker_id: int, cell_px: int = 24) -> np.ndarray:
    """Draw a 36h11 tag with a one-cell white quiet zone, grey uint8 (10 cells a side)."""
    dictionary = cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY)
    tag = cv2.aruco.generateImageMarker(dictionary, marker_id, _TAG_CELLS * cell_px, borderBits=1)
    return cv2.copyMakeBorder(tag, cell_px, cell_px, cell_px, cell_px, cv2.BORDER_CONSTANT, value=255)


def marker_texture(marker_id: int, directory: Path | None = None) -> Path:
    """PNG texture of a marker (written once into the cache)."""
    directory = directory or marker_cache_dir()
    path = directory / f"tag36h11_{marker_id:03d}.png"
    if not path.is_file():
        image = cv2.cvtColor(marker_image(marker_id), cv2.COLOR_GRAY2BGR)
        tmp = path.with_suffix(f".{os.getpid()}.png")
        cv2.imwrite(str(tmp), image)
        os.replace(tmp, path)
    return path
