"""What the perception reports: per-marker outcomes, observations and the frame's result (value objects)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

import numpy as np


class Outcome(Enum):
    """What perception could make of one configured marker in one frame."""

    OK = "ok"
    PARTLY_VISIBLE = "partly_visible"
    MISSING_DEPTH = "missing_depth"
    LOST = "lost"


class RegionSource(Enum):
    """How an obstacle's pixel region was found."""

    DEPTH = "depth"  #: segmented in depth against the support plane
    MARKER = "marker"  #: the marker's plate, scaled (no support plane)


@dataclass(frozen=True)
class PerceptionConfig:
    """Tuning of perception (pixel sizes [px], depths [m])."""

    #: markers are detected on the grey image scaled by this (1.0: full resolution), their
    #: corners then refined on the full-resolution image
    detection_scale: float = 0.5
    #: :class:`Perception` detects at full resolution every this many frames (0: never),
    #: to find markers too small for the scaled detection; in between it tracks them
    full_detection_every: int = 10
    #: :class:`Perception` searches the whole frame (at ``detection_scale``) every this many
    #: frames (1: every frame); in between it detects the previous frame's markers in
    #: regions of interest around them (:func:`detect_in_regions`), and searches the whole
    #: frame at once when one of them is not found there. A marker that enters the view
    #: is found within this many frames
    search_every: int = 3
    #: a marker corner closer than this to the image border makes it PARTLY_VISIBLE [px].
    #: A marker actually cut by the border is not detected at all (OpenCV rejects
    #: candidates within 3 px of it), so it is LOST; one that hugs the border is flagged.
    border_px: float = 5.0
    #: the marker interior used for depth: the quad shrunk about its centre by this factor
    interior_scale: float = 0.8
    #: a depth needs at least this fraction of the interior pixels valid
    min_valid_fraction: float = 0.2
    #: pixels at least this far in front of the support plane are foreground [m]
    height_margin_m: float = 0.012
    #: added to the enclosing circle's radius [px]
    radius_margin_px: float = 6.0
    #: r_O = scale x the plate's circumradius (+ margin) when there is no support plane
    marker_radius_scale: float = 2.0
    #: grid spacing of the depth segmentation [px]
    segmentation_stride: int = 2
    #: grid spacing and rounds of the support plane's RANSAC
    plane_stride: int = 12
    plane_iterations: int = 32
    #: RANSAC inlier tolerance [m] and the inlier share a plane needs
    plane_tolerance_m: float = 0.004
    plane_min_inlier_fraction: float = 0.25

    def __post_init__(self) -> None:
        if not (0.0 < self.detection_scale <= 1.0):
            raise ValueError(f"detection_scale must be in (0, 1], got {self.detection_scale}")
        if self.full_detection_every < 0:
            raise ValueError(f"full_detection_every must be >= 0, got {self.full_detection_every}")
        if self.search_every < 1:
            raise ValueError(f"search_every must be >= 1, got {self.search_every}")
        if self.segmentation_stride < 1 or self.plane_stride < 1 or self.plane_iterations < 1:
            raise ValueError("segmentation_stride, plane_stride and plane_iterations must be >= 1")


@dataclass(frozen=True)
class MarkerDetection:
    """One detected marker: id, corners (4, 2) [px] in OpenCV's order, centre (2,) [px]."""

    marker_id: int
    corners: np.ndarray
    centre: np.ndarray
    fully_visible: bool

    @property
    def circumradius_px(self) -> float:
        """Largest centre-to-corner distance [px]."""
        return float(np.max(np.linalg.norm(self.corners - self.centre, axis=1)))


@dataclass(frozen=True)
class PointObservation:
    """A feature point: pixel y (2,) [px] and its depth ᶜz [m] (median over the marker)."""

    marker_id: int
    y_px: np.ndarray
    depth_m: float
    n_valid_depth: int


@dataclass(frozen=True)
class ObstacleObservation:
    """An obstacle as the VS-CBF sees it: centre y_O (2,) [px], radius r_O [px], ᶜz_O [m]."""

    marker_id: int
    y_px: np.ndarray
    r_px: float
    z_min_m: float
    marker_centre_px: np.ndarray
    source: RegionSource
    #: the region reaches the image border, so the obstacle may extend beyond the view
    touches_border: bool
    n_region_px: int


class InverseDepthPlane(NamedTuple):
    """A plane seen in depth: 1/z = a u + b v + c [1/m] at pixel (u, v), and its support."""

    a: float
    b: float
    c: float
    inlier_fraction: float

    def depth_m(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Return the plane's depth [m] at pixels (NaN where the plane is behind the camera)."""
        w = self.a * u + self.b * v + self.c
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(w > 1e-6, 1.0 / w, np.nan)


@dataclass(frozen=True)
class PointResult:
    """Target or place marker in one frame; ``observation`` is set for OK and PARTLY_VISIBLE."""

    marker_id: int
    outcome: Outcome
    detection: MarkerDetection | None = None
    observation: PointObservation | None = None


@dataclass(frozen=True)
class ObstacleResult:
    """One obstacle in one frame; ``observation`` is set for OK and PARTLY_VISIBLE."""

    marker_id: int
    outcome: Outcome
    detection: MarkerDetection | None = None
    observation: ObstacleObservation | None = None


@dataclass(frozen=True)
class PerceptionResult:
    """Everything perception found in one frame."""

    frame_number: int
    device_timestamp_s: float
    target: PointResult
    place: PointResult
    obstacles: tuple[ObstacleResult, ...]
    detections: tuple[MarkerDetection, ...]
    support_plane: InverseDepthPlane | None

    def visible_obstacles(self) -> tuple[ObstacleObservation, ...]:
        """Observations of the obstacles that were measured (OK or PARTLY_VISIBLE)."""
        return tuple(o.observation for o in self.obstacles if o.observation is not None)
