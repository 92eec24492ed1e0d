"""From perception to the control core's inputs: obstacle discs and the tracked feature point.

Pure functions of a :class:`~vscbf_service.perception.PerceptionResult` (and its
:class:`~vscbf_service.frame.Frame`); the simulation's experiments and the service use
the same ones, so a rendered frame and a camera frame are measured alike.
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

from vscbf_service.control.cbf import ObstacleMeasurement
from vscbf_service.control.core import PointMeasurement
from vscbf_service.frame import Frame
from vscbf_service.perception import Outcome, PerceptionResult, PointResult


def obstacle_measurements(
    result: PerceptionResult, names: Mapping[int, str], size_px: tuple[int, int]
) -> dict[str, ObstacleMeasurement]:
    """The core's obstacle inputs from perception.

    A disc whose centre lies outside the image (a partly visible obstacle) is replaced
    by the disc centred at the nearest image pixel whose radius grows by the shift: it
    contains the original, so h can only decrease (conservative).
    """
    w, h = size_px
    out = {}
    for obs in result.visible_obstacles():
        c = np.asarray(obs.y_px, dtype=float)
        clipped = np.clip(c, [0.0, 0.0], [w - 1.0, h - 1.0])
        radius = float(obs.r_px + np.linalg.norm(c - clipped))
        out[names[obs.marker_id]] = ObstacleMeasurement(clipped, radius, float(obs.z_min_m))
    return out


def point_measurement(point: PointResult) -> PointMeasurement | None:
    """The core's target input from perception (None unless measured with depth)."""
    obs = point.observation
    if obs is None or point.outcome not in (Outcome.OK, Outcome.PARTLY_VISIBLE):
        return None
    return PointMeasurement(np.asarray(obs.y_px, dtype=float), float(obs.depth_m))


#: the object's feature point lies this many half-diagonals from its marker's centre
FEATURE_EXTENT = 1.6
#: the black square's corners in OpenCV's order, in half-sides of the square
_UNIT_SQUARE = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def plane_depth(frame: Frame, centre: np.ndarray, corners: np.ndarray, y_px: np.ndarray) -> float | None:
    """Depth [m] at ``y_px`` of the plane that carries a marker (its corners), or None.

    On a plane the inverse depth is affine in the pixels: 1/z = a u + b v + c, fitted by
    least squares to the valid depths inside the marker (its quad shrunk by 0.8).
    """
    quad = centre + 0.8 * (corners - centre)
    h, w = frame.height, frame.width
    u0, v0 = max(int(quad[:, 0].min()), 0), max(int(quad[:, 1].min()), 0)
    u1, v1 = min(int(quad[:, 0].max()) + 2, w), min(int(quad[:, 1].max()) + 2, h)
    if u1 <= u0 or v1 <= v0:
        return None
    mask = np.zeros((v1 - v0, u1 - u0), dtype=np.uint8)
    cv2.fillConvexPoly(mask, np.round(quad - [u0, v0]).astype(np.int32), 1)
    z = np.asarray(frame.depth_m)[v0:v1, u0:u1]
    vv, uu = np.nonzero(mask.astype(bool) & np.isfinite(z))
    if vv.size < 12:
        return None
    A = np.stack([uu + u0, vv + v0, np.ones_like(uu)], axis=1).astype(float)
    coeffs = np.linalg.lstsq(A, 1.0 / z[vv, uu].astype(float), rcond=None)[0]
    inv = float(coeffs @ [y_px[0], y_px[1], 1.0])
    return 1.0 / inv if inv > 1e-3 else None



class FeatureTracker:
    """The tracked feature point of a marker, the same physical point from frame to frame.

    ``"place"``: the marker's centre. ``"object"``: a point rigidly attached to the
    marker's plane, ``FEATURE_EXTENT`` half-diagonals out from the centre through the
    corner of the black square that is lowest (then rightmost) in the image at first
    sighting, then always through the same physical corner. y_d1 = [461, 460] lies 20 px
    from the image's bottom edge: a marker centred on it, or even with its corner on it,
    would touch the border and be lost. The pixel is mapped exactly through the
    homography of the four detected corners; its depth is the marker plane's (inverse
    depth, affine in the pixels on a plane, fitted to the valid depths inside the marker)
    at that pixel. None when the point is not measured (lost, no depth, outside the image).
    """

    def __init__(self, size_px: tuple[int, int], which: str = "object"):
        self.size_px = size_px
        self.which = which
        #: the index (OpenCV order) of the corner chosen at first sighting, None before it
        self.corner_index: int | None = None

    def track(self, which: str) -> None:
        """Track the object's (``"object"``) or the place's (``"place"``) marker from now on."""
        if which not in ("object", "place"):
            raise ValueError(f"track 'object' or 'place', not {which!r}")
        self.which = which

    def point(self, result: PerceptionResult) -> PointResult:
        """The perception result of the tracked marker."""
        return result.target if self.which == "object" else result.place

    def __call__(self, point: PointResult, frame: Frame | None) -> PointMeasurement | None:
        """The feature point's measurement in ``frame`` (see the class docstring)."""
        meas = point_measurement(point)
        if self.which != "object" or meas is None or point.detection is None or frame is None:
            return meas
        corners = point.detection.corners
        if self.corner_index is None:
            self.corner_index = int(np.argmax(corners[:, 1] + 0.25 * corners[:, 0]))
        H = cv2.getPerspectiveTransform(_UNIT_SQUARE.astype(np.float32), corners.astype(np.float32))
        local = FEATURE_EXTENT * _UNIT_SQUARE[self.corner_index]
        y = cv2.perspectiveTransform(local.reshape(1, 1, 2).astype(np.float64), H).reshape(2)
        w, h = self.size_px
        if not (0.0 <= y[0] <= w - 1 and 0.0 <= y[1] <= h - 1):
            return None
        depth = plane_depth(frame, point.detection.centre, corners, y)
        if depth is None:
            return None
        return PointMeasurement(np.asarray(y, dtype=float), depth)
