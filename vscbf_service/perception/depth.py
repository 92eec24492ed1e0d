"""Feature points: a marker's centre (where its diagonals cross) and the median depth inside it."""

from __future__ import annotations

import math

import cv2
import numpy as np

from vscbf_service.frame import Frame
from vscbf_service.perception.results import MarkerDetection, Outcome, PerceptionConfig, PointObservation

# --------------------------------------------------------------------------- feature points


def _quad_mask(quad: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, int, int]:
    """Rasterise the quad: a boolean mask over its bounding box and the box's corner (u0, v0)."""
    h, w = shape
    u0 = max(math.floor(quad[:, 0].min()), 0)
    v0 = max(math.floor(quad[:, 1].min()), 0)
    u1 = min(math.ceil(quad[:, 0].max()) + 1, w)
    v1 = min(math.ceil(quad[:, 1].max()) + 1, h)
    mask = np.zeros((max(v1 - v0, 0), max(u1 - u0, 0)), dtype=np.uint8)
    if mask.size:
        pts = np.round((quad - [u0, v0]) * 16).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool), u0, v0


def feature_point(
    frame: Frame,
    detection: MarkerDetection,
    *,
    interior_scale: float = PerceptionConfig.interior_scale,
    min_valid_fraction: float = PerceptionConfig.min_valid_fraction,
) -> PointObservation | Outcome:
    """Measure the marker's centre and robust depth, or :attr:`Outcome.MISSING_DEPTH`.

    The depth is the median over the valid (finite, > 0) depths of the marker's
    interior; with fewer than ``min_valid_fraction`` of them valid there is none.
    """
    interior = detection.centre + interior_scale * (detection.corners - detection.centre)
    mask, u0, v0 = _quad_mask(interior, (frame.height, frame.width))
    n = int(mask.sum())
    if n == 0:
        return Outcome.MISSING_DEPTH
    patch = np.asarray(frame.depth_m)[v0 : v0 + mask.shape[0], u0 : u0 + mask.shape[1]][mask]
    valid = patch[np.isfinite(patch) & (patch > 0)]
    if valid.size < max(1, min_valid_fraction * n):
        return Outcome.MISSING_DEPTH
    return PointObservation(detection.marker_id, detection.centre.copy(), _median(valid), int(valid.size))


def _median(values: np.ndarray) -> float:
    """``np.median`` of a non-empty 1-D array, by one partial sort."""
    n = values.size
    k = n // 2
    if n % 2:
        return float(np.partition(values, k)[k])
    part = np.partition(values, (k - 1, k))
    return 0.5 * (float(part[k - 1]) + float(part[k]))
