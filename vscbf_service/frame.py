"""One RGB-D frame, rendered or real: colour, aligned depth in metres, intrinsics, times.

The same :class:`Frame` crosses the perception boundary whether it comes from the
simulator's renderer or from a RealSense driver, so perception never knows which.

Conventions:

- ``color`` is ``(height, width, 3)`` uint8 in **RGB** channel order (not OpenCV's BGR).
- ``depth_m`` is ``(height, width)`` float32 in metres, **aligned to colour** (pixel
  (v, u) of depth sees the same point as pixel (v, u) of colour); invalid pixels
  (no return, out of range) are NaN, never 0.
- Pixel coordinates are ``(u, v)`` = (column, row) with the centre of the top-left
  pixel at (0, 0) (OpenCV and librealsense convention).
- A frame owns its arrays: they are made read-only on construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from vscbf_service.errors import CameraError


class DistortionModel(StrEnum):
    """Lens distortion models, named as librealsense names them."""

    NONE = "none"
    #: OpenCV's k1, k2, p1, p2, k3 (forward: distorts an ideal point)
    BROWN_CONRADY = "brown_conrady"
    #: librealsense's inverse model (undistorts a pixel); D4xx colour streams
    INVERSE_BROWN_CONRADY = "inverse_brown_conrady"
    MODIFIED_BROWN_CONRADY = "modified_brown_conrady"
    KANNALA_BRANDT4 = "kannala_brandt4"


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one stream.

    ``fx``, ``fy`` [px] focal lengths, ``ppx``, ``ppy`` [px] principal point in the
    pixel-centre convention above, ``coeffs`` the five distortion coefficients of
    ``model`` (all zero for :attr:`DistortionModel.NONE`).
    """

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: DistortionModel = DistortionModel.NONE
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise CameraError(f"intrinsics: image size must be positive, got {self.width}x{self.height}")
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise CameraError(f"intrinsics: {name} must be finite and > 0, got {value}")
        for name in ("ppx", "ppy"):
            if not math.isfinite(getattr(self, name)):
                raise CameraError(f"intrinsics: {name} must be finite, got {getattr(self, name)}")
        if len(self.coeffs) != 5 or not all(math.isfinite(c) for c in self.coeffs):
            raise CameraError(f"intrinsics: coeffs must be 5 finite numbers, got {self.coeffs}")
        if not isinstance(self.model, DistortionModel):
            raise CameraError(f"intrinsics: unknown distortion model {self.model!r}")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix [[fx, 0, ppx], [0, fy, ppy], [0, 0, 1]]."""
        return np.array([[self.fx, 0.0, self.ppx], [0.0, self.fy, self.ppy], [0.0, 0.0, 1.0]])

    @property
    def is_distortion_free(self) -> bool:
        """True when projecting needs no distortion model."""
        return self.model is DistortionModel.NONE or not any(self.coeffs)

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) [px] of points (N, 3) [m] in the optical frame (x right, y down, z ahead).

        Supports no distortion and forward Brown-Conrady; other models raise
        :class:`CameraError` (undistort such frames before projecting).
        """
        p = np.atleast_2d(np.asarray(points_m, dtype=float))
        x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        if not self.is_distortion_free:
            if self.model is not DistortionModel.BROWN_CONRADY:
                raise CameraError(f"intrinsics: projecting with {self.model} is not supported")
            k1, k2, p1, p2, k3 = self.coeffs
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            x, y = (
                x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y,
            )
        return np.stack([self.fx * x + self.ppx, self.fy * y + self.ppy], axis=1)

    def deproject(self, pixels: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Points (N, 3) [m] in the optical frame from pixels (N, 2) [px] and depths (N,) [m].

        Distortion-free intrinsics only (rendered frames, rectified depth).
        """
        if not self.is_distortion_free:
            raise CameraError(f"intrinsics: deprojecting with {self.model} is not supported")
        uv = np.atleast_2d(np.asarray(pixels, dtype=float))
        z = np.asarray(depth_m, dtype=float).reshape(-1)
        return np.stack([(uv[:, 0] - self.ppx) / self.fx * z, (uv[:, 1] - self.ppy) / self.fy * z, z], axis=1)


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame with aligned depth.

    ``depth_scale_m`` is the size of one raw depth unit of the source [m/unit]
    (0.001 for a D435i's Z16 stream, 1.0 for a source that delivers metres, such as
    the simulator); ``depth_m`` is already in metres. ``device_timestamp_s`` is the
    sensor's clock at exposure [s], ``host_timestamp_s`` the host's monotonic clock
    when the frame arrived [s]; ``frame_number`` counts frames of the source.
    """

    color: np.ndarray
    depth_m: np.ndarray
    color_intrinsics: Intrinsics
    depth_intrinsics: Intrinsics
    depth_scale_m: float
    device_timestamp_s: float
    host_timestamp_s: float
    frame_number: int

    def __post_init__(self) -> None:
        check_color(self.color, self.color_intrinsics)
        check_depth(self.depth_m, self.depth_intrinsics)
        if self.depth_m.shape != self.color.shape[:2]:
            raise CameraError(
                f"frame: depth {self.depth_m.shape} is not aligned to colour {self.color.shape[:2]}"
            )
        if not (math.isfinite(self.depth_scale_m) and self.depth_scale_m > 0):
            raise CameraError(f"frame: depth_scale_m must be finite and > 0, got {self.depth_scale_m}")
        for name in ("device_timestamp_s", "host_timestamp_s"):
            if not math.isfinite(getattr(self, name)):
                raise CameraError(f"frame: {name} must be finite, got {getattr(self, name)}")
        if self.frame_number < 0:
            raise CameraError(f"frame: frame_number must be >= 0, got {self.frame_number}")
        self.color.flags.writeable = False
        self.depth_m.flags.writeable = False

    @property
    def width(self) -> int:
        """Image width [px]."""
        return int(self.color.shape[1])

    @property
    def height(self) -> int:
        """Image height [px]."""
        return int(self.color.shape[0])

    @property
    def valid_depth(self) -> np.ndarray:
        """Boolean mask of pixels with a usable depth."""
        return np.isfinite(self.depth_m)


def check_color(color: np.ndarray, intrinsics: Intrinsics) -> None:
    """Refuse a colour image that is not (h, w, 3) uint8 matching ``intrinsics``."""
    if not isinstance(color, np.ndarray) or color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
        raise CameraError(
            f"frame: colour must be an (h, w, 3) uint8 RGB array, got "
            f"{getattr(color, 'dtype', type(color).__name__)} {getattr(color, 'shape', '')}"
        )
    if color.shape[:2] != (intrinsics.height, intrinsics.width):
        raise CameraError(
            f"frame: colour is {color.shape[1]}x{color.shape[0]} but its intrinsics say "
            f"{intrinsics.width}x{intrinsics.height}"
        )


def check_depth(depth_m: np.ndarray, intrinsics: Intrinsics) -> None:
    """Refuse a depth image that is not (h, w) float32 metres with NaN for invalid pixels.

    Zeros and negative values are refused: a source must mark invalid pixels as NaN
    (see :func:`depth_from_raw`).
    """
    if not isinstance(depth_m, np.ndarray) or depth_m.dtype != np.float32 or depth_m.ndim != 2:
        raise CameraError(
            f"frame: depth must be an (h, w) float32 array in metres, got "
            f"{getattr(depth_m, 'dtype', type(depth_m).__name__)} {getattr(depth_m, 'shape', '')}"
        )
    if depth_m.shape != (intrinsics.height, intrinsics.width):
        raise CameraError(
            f"frame: depth is {depth_m.shape[1]}x{depth_m.shape[0]} but its intrinsics say "
            f"{intrinsics.width}x{intrinsics.height}"
        )
    with np.errstate(invalid="ignore"):
        bad = np.count_nonzero(depth_m <= 0) + np.count_nonzero(np.isinf(depth_m))
    if bad:
        raise CameraError(f"frame: depth has {bad} pixels <= 0 or infinite (invalid pixels must be NaN)")


def depth_from_raw(raw: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """Depth in metres (float32, NaN where ``raw`` is 0) from raw units (e.g. Z16)."""
    depth = raw.astype(np.float32) * np.float32(depth_scale_m)
    depth[raw == 0] = np.nan
    return depth
