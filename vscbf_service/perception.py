"""From an RGB-D :class:`Frame` to what the controller needs: y, ᶜz, y_O, r_O, ᶜz_O.

Markers are AprilTag 36h11 (``cv2.aruco.DICT_APRILTAG_36h11``), found with OpenCV's
``ArucoDetector`` on the grey image downscaled by ``detection_scale`` (half
resolution by default: a quarter of the pixels to threshold and trace) and then
refined to sub-pixel accuracy on the full-resolution grey image, with the window
OpenCV's own refinement would use there (:func:`detect_markers`). Markers with small
bits are detected again at full resolution in a crop around them; :class:`Perception`
detects at full resolution every ``full_detection_every`` frames and looks for the
previous frame's markers at full resolution where the scaled detection misses them,
so a marker too small for half resolution is found within that period and then kept.

- **Feature point** (target, place): y is the marker's centre, the intersection of its
  diagonals (the projection of the square's centre, exact under perspective), and its
  depth the median of the valid depths over the marker's interior (the quad shrunk
  by ``interior_scale``), so that NaN holes and edge pixels do not bias it.
- **Obstacle** (MATH.md §6): the obstacle's pixel region is segmented in depth. The
  table is a plane, and a plane's *inverse* depth is affine in the pixel coordinates
  (1/z = a u + b v + c) whatever the intrinsics; :func:`fit_support_plane` finds it
  by RANSAC, and the obstacle's region is the connected set of pixels standing at
  least ``height_margin_m`` in front of it that contains the marker (flood-filled from
  the marker's centre on a grid of stride ``segmentation_stride``). y_O and r_O are
  the centre and radius of the region's minimum enclosing circle, r_O enlarged by
  ``radius_margin_px`` (the sampling grid's spacing and a safety margin), so the disc
  over-approximates the obstacle's visible pixels, side faces included (the circle of
  the region's outer contour: the same circle as that of all its pixels). ᶜz_O is the
  minimum valid depth over the full-resolution pixels of the region's grid cells.
  Without a support plane (none visible) the region falls back to the marker's plate:
  its circumscribed circle scaled by ``marker_radius_scale`` plus the margin
  (:attr:`RegionSource.MARKER`).
- **Outcomes** are values, never exceptions: :class:`Outcome` says per marker whether
  it was seen (``OK``), seen touching the image border (``PARTLY_VISIBLE``, the
  observation is given but its extent may be cut), seen without usable depth
  (``MISSING_DEPTH``) or not found (``LOST``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from functools import lru_cache
from typing import Any, NamedTuple

import cv2
import numpy as np

from vscbf_service.frame import Frame

#: the marker family (OpenCV's predefined dictionary id)
MARKER_DICTIONARY = cv2.aruco.DICT_APRILTAG_36h11
#: printed plate side / black square side (36h11: 8 cells with a one-cell white quiet zone a side)
PLATE_TO_TAG = 10.0 / 8.0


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


# --------------------------------------------------------------------------- detection


#: OpenCV drops candidates with a corner closer than this to the border [px]
_MIN_DISTANCE_TO_BORDER_PX = 3
#: bits across a 36h11 marker's black square (6 data bits and a one-bit border a side)
_MARKER_MODULES = 8
#: the first refinement window after a scaled detection, in modules (< 1: no inner bit)
_COARSE_WINDOW = 0.6
#: a marker (or a candidate the scaled detection rejected) whose bits are smaller than
#: this at the detection scale [px] is detected again at full resolution, in a crop:
#: the refinement from the scaled corners is only as good for larger bits
_EXACT_MODULE_PX = 3.0
#: a candidate the scaled detection rejected is decoded again at full resolution when its
#: bits are under this at the detection scale [px] (larger ones decode there if markers)
_RESCUE_MODULE_PX = 2.0
#: bits below this at full resolution [px] are not decoded there either
_MIN_DECODABLE_MODULE_PX = 2.0
#: around such a candidate: half the largest adaptive-threshold window, the refinement
#: window and OpenCV's border distance fit in this margin [px]
_CROP_MARGIN_PX = 20


@lru_cache(maxsize=4)
def _detector(kind: str = "full") -> Any:
    """OpenCV's detector for full-resolution images, the ``"scaled"`` image or ``"crop"``s.

    The scaled detector keeps candidates down to 1 px from the border (the 3 px rule is
    applied at full resolution) and thresholds with two windows, 5 and 15 px (10 and
    30 px at full resolution; OpenCV's full-resolution default is 3, 13 and 23 px). The
    crop detector thresholds with 13 and 23 px. A 3 px window is the expensive one: it
    makes a contour of nearly every bit, and every contour is a candidate to identify.
    """
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 4
    if kind == "scaled":
        params.minDistanceToBorder = 1
        params.adaptiveThreshWinSizeMin, params.adaptiveThreshWinSizeMax = 5, 15
    elif kind == "crop":
        params.adaptiveThreshWinSizeMin, params.adaptiveThreshWinSizeMax = 13, 23
    dictionary = cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY)
    return cv2.aruco.ArucoDetector(dictionary, params)


def _module_px(quad: np.ndarray) -> float:
    """One bit of the marker [px]: the quad's mean side over the bits across its square."""
    d = quad[[1, 2, 3, 0]] - quad
    return float(np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2).sum()) / (4 * _MARKER_MODULES)


def _refine_corners(gray: np.ndarray, quads: list[np.ndarray], coarse_scale: float) -> list[np.ndarray]:
    """Sub-pixel corners (``cv2.cornerSubPix``) on ``gray``, from corners found at ``coarse_scale``.

    The final window is OpenCV's for a full-resolution detection,
    ``min(cornerRefinementWinSize, max(1, round(relativeCornerRefinmentWinSize x module)))``:
    small markers get small windows that see no inner bit corner. Such a window may
    not reach the corner from a coarse corner a pixel or two off along an edge, so a
    first pass uses the smaller of ``_COARSE_WINDOW`` modules (short of the inner bits
    one module away) and two coarse pixels, when that is larger than the final window.
    """
    params = _detector().getDetectorParameters()
    criteria = (
        cv2.TERM_CRITERIA_MAX_ITER | cv2.TERM_CRITERIA_EPS,
        params.cornerRefinementMaxIterations,
        params.cornerRefinementMinAccuracy,
    )
    out = []
    for quad in quads:
        pts = np.ascontiguousarray(quad, dtype=np.float32).reshape(4, 1, 2)
        module = _module_px(quad)
        win = max(1, round(params.relativeCornerRefinmentWinSize * module))
        win = int(min(params.cornerRefinementWinSize, win))
        coarse = max(win, min(round(_COARSE_WINDOW * module), math.ceil(2.0 / coarse_scale)))
        if coarse > win:
            cv2.cornerSubPix(gray, pts, (coarse, coarse), (-1, -1), criteria)
        cv2.cornerSubPix(gray, pts, (win, win), (-1, -1), criteria)
        out.append(pts.reshape(4, 2).astype(float))
    return out


def _diagonal_centre(c: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals 0-2 and 1-3 of a quad (4, 2)."""
    p, r = c[0], c[2] - c[0]
    q, s = c[1], c[3] - c[1]
    denom = r[0] * s[1] - r[1] * s[0]
    if abs(denom) < 1e-9:
        return np.asarray(c.mean(axis=0))
    t = ((q[0] - p[0]) * s[1] - (q[1] - p[1]) * s[0]) / denom
    return np.asarray(p + t * r)


def detect_markers(
    frame: Frame,
    border_px: float = PerceptionConfig.border_px,
    scale: float = PerceptionConfig.detection_scale,
    hints: Sequence[MarkerDetection] = (),
) -> list[MarkerDetection]:
    """All 36h11 markers in the frame's colour image, by increasing id.

    With ``scale`` < 1 the markers are found on the grey image resized by ``scale``
    (``INTER_AREA``), with OpenCV's sub-pixel refinement there; their corners are
    mapped to full resolution (pixel centres: u = (u_s + 1/2)/scale − 1/2) and refined
    again on the full-resolution grey image (:func:`_refine_corners`). Markers whose
    bits are small at that scale (under ``_EXACT_MODULE_PX`` px), and candidate quads
    the scaled detection rejected (could not decode) with bits too small to decode there
    (under ``_RESCUE_MODULE_PX`` px), are detected again
    by the full-resolution detector on a crop around them: their corners are those of
    a full-resolution detection. So are the places of ``hints`` (the markers seen in
    the previous frame) where the scaled detection did not find the same marker:
    a marker too small to be found at that scale at all stays tracked once seen.
    Candidates closer than 3 px to the border are dropped, as a full-resolution
    detection drops them.
    """
    gray = cv2.cvtColor(np.asarray(frame.color), cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    found = _detect_full(gray) if scale >= 1.0 else _detect_scaled(gray, scale, hints)
    out = []
    for marker_id, c in found:
        inside = (
            (c[:, 0] >= border_px)
            & (c[:, 0] <= w - 1 - border_px)
            & (c[:, 1] >= border_px)
            & (c[:, 1] <= h - 1 - border_px)
        )
        out.append(MarkerDetection(marker_id, c, _diagonal_centre(c), bool(inside.all())))
    return sorted(out, key=lambda d: (d.marker_id, d.centre[1], d.centre[0]))


def _detect_full(
    gray: np.ndarray, offset: tuple[int, int] = (0, 0), kind: str = "full"
) -> list[tuple[int, np.ndarray]]:
    """(id, corners (4, 2) [px]) of the markers OpenCV finds in ``gray`` (at ``offset`` in the image)."""
    corners, ids, _ = _detector(kind).detectMarkers(gray)
    if ids is None:
        return []
    quads = (c.reshape(4, 2).astype(float) + offset for c in corners)
    return [(int(i), q) for q, i in zip(quads, ids.reshape(-1), strict=True)]


def _detect_scaled(
    gray: np.ndarray, scale: float, hints: Sequence[MarkerDetection]
) -> list[tuple[int, np.ndarray]]:
    """The scaled detection of :func:`detect_markers` (``scale`` < 1)."""
    h, w = gray.shape
    size = (max(round(w * scale), 1), max(round(h * scale), 1))
    small = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    corners, ids, rejected = _detector("scaled").detectMarkers(small)
    factor = np.array([w / size[0], h / size[1]])
    m = _MIN_DISTANCE_TO_BORDER_PX

    def full(c: np.ndarray) -> np.ndarray:
        return np.asarray((c.reshape(4, 2) + 0.5) * factor - 0.5, dtype=float)

    def near_border(quad: np.ndarray) -> bool:
        lo, hi = quad.min(axis=0), quad.max(axis=0)
        return bool(lo[0] < m or lo[1] < m or hi[0] > w - 1 - m or hi[1] > h - 1 - m)

    def fine_bits(quad: np.ndarray) -> bool:
        return _module_px(quad) / factor.max() < _EXACT_MODULE_PX

    accepted = [] if ids is None else list(zip(ids.reshape(-1).tolist(), map(full, corners), strict=True))
    accepted = [(i, quad) for i, quad in accepted if not near_border(quad)]
    large = [(i, quad) for i, quad in accepted if not fine_bits(quad)]
    refined = _refine_corners(gray, [quad for _, quad in large], scale)
    found = [(i, quad) for (i, _), quad in zip(large, refined, strict=True)]
    # markers with fine bits (and candidates too fine to decode at this scale): the
    # full-resolution detector on a crop around each
    # (id if decoded in this frame, else -1; corners; slack; id to look for, else -1)
    fine = [(i, quad, 0.0, i) for i, quad in accepted if fine_bits(quad)]
    fine += [
        (-1, quad, 0.0, -1)
        for quad in map(full, rejected)
        if _MIN_DECODABLE_MODULE_PX <= _module_px(quad) < _RESCUE_MODULE_PX / scale and not near_border(quad)
    ]
    # where a marker was: it may have moved by up to half its size since
    fine += [(-1, d.corners, 0.5 * _module_px(d.corners) * _MARKER_MODULES, d.marker_id) for d in hints]
    for decoded_id, quad, slack, marker_id in fine:
        lo, hi = quad.min(axis=0) - slack, quad.max(axis=0) + slack

        def within(q: np.ndarray, lo: np.ndarray = lo, hi: np.ndarray = hi) -> bool:
            centre = q.mean(axis=0)
            return bool(((centre >= lo) & (centre <= hi)).all())

        if any(within(q) and (marker_id < 0 or i == marker_id) for i, q in found):
            continue  # (that) marker already found there
        u0, v0 = (max(math.floor(x) - _CROP_MARGIN_PX, 0) for x in lo)
        u1 = min(math.ceil(hi[0]) + _CROP_MARGIN_PX + 1, w)
        v1 = min(math.ceil(hi[1]) + _CROP_MARGIN_PX + 1, h)
        crop = _detect_full(gray[v0:v1, u0:u1], (u0, v0), "crop")
        crop = [(i, q) for i, q in crop if within(q) and not near_border(q)]
        # with two threshold windows a corner may start too far for OpenCV's small window
        refined = _refine_corners(gray, [q for _, q in crop], scale)
        crop = [(i, q) for (i, _), q in zip(crop, refined, strict=True)]
        found += crop
        if decoded_id >= 0 and not any(i == decoded_id for i, _ in crop):
            # decoded at the scaled resolution but not in the crop: the refined corners
            found += [(decoded_id, _refine_corners(gray, [quad], scale)[0])]
    return found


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


# --------------------------------------------------------------------------- obstacles


#: the support plane's hypotheses are scored on about this many grid pixels
_RANSAC_SCORING_POINTS = 512
#: tracking the plane: inliers of the previous plane within this many tolerances, and
#: the largest drop of the inlier share that keeps the tracked plane
_TRACK_TOLERANCE_SCALE = 3.0
_TRACK_MAX_DROP = 0.05


@lru_cache(maxsize=8)
def _ransac_draws(iterations: int) -> np.ndarray:
    """Fixed uniform draws in [0, 1), (iterations, 3): a deterministic RANSAC, no generator per frame."""
    draws = np.random.default_rng(0).random((iterations, 3))
    draws.flags.writeable = False
    return draws


def fit_support_plane(
    frame: Frame, config: PerceptionConfig | None = None, previous: InverseDepthPlane | None = None
) -> InverseDepthPlane | None:
    """Find the dominant plane (the table) in inverse depth, by RANSAC on a pixel grid, or None.

    With ``previous`` (the plane of the previous frame) the plane is first tracked: refit
    on the grid pixels within ``_TRACK_TOLERANCE_SCALE`` tolerances of the previous plane
    (the camera moved), and kept when it holds at least the previous inlier share less
    ``_TRACK_MAX_DROP``; otherwise RANSAC runs as without it.

    Deterministic (fixed draws). None when no plane holds ``plane_min_inlier_fraction``
    of the valid grid pixels. A grid pixel of depth z is an inlier of the plane w (the
    plane's inverse depth there) when |1/w − z| < tol, that is when
    w (z − tol) < 1 < w (z + tol) (which implies w > 0): two matrix products score all
    hypotheses at once, without a division.
    """
    cfg = config or PerceptionConfig()
    s = cfg.plane_stride
    grid = np.asarray(frame.depth_m)[s // 2 :: s, s // 2 :: s]
    vv, uu = np.nonzero(np.isfinite(grid))
    n = vv.size
    if n < 16:
        return None
    z = grid[vv, uu].astype(float)
    # pixel coordinates scaled to [0, 1) for the conditioning of the normal equations
    su, sv = 1.0 / frame.width, 1.0 / frame.height
    A = np.empty((n, 3))
    A[:, 0] = (uu * s + s // 2) * su
    A[:, 1] = (vv * s + s // 2) * sv
    A[:, 2] = 1.0
    w = 1.0 / z
    A_near = A * (z - cfg.plane_tolerance_m)[:, None]
    A_far = A * (z + cfg.plane_tolerance_m)[:, None]

    def refit(mask: np.ndarray) -> InverseDepthPlane | None:
        # least squares in inverse depth on the inliers, then the refined plane's inliers
        sel = A[mask]
        sol = np.linalg.solve(sel.T @ sel, sel.T @ w[mask])
        fraction = np.count_nonzero((A_near @ sol < 1.0) & (A_far @ sol > 1.0)) / n
        if fraction < cfg.plane_min_inlier_fraction:
            return None
        return InverseDepthPlane(float(sol[0] * su), float(sol[1] * sv), float(sol[2]), float(fraction))

    if previous is not None:
        prev_w = A @ np.array([previous.a / su, previous.b / sv, previous.c])
        wide = _TRACK_TOLERANCE_SCALE * cfg.plane_tolerance_m
        near = np.abs(1.0 - prev_w * z) < wide * prev_w  # |1/w − z| < wide, w > 0
        if np.count_nonzero(near) >= 16:
            sel = A[near]
            sol = np.linalg.solve(sel.T @ sel, sel.T @ w[near])
            tracked = refit((A_near @ sol < 1.0) & (A_far @ sol > 1.0))  # on the plain inliers
            if tracked is not None and tracked.inlier_fraction >= previous.inlier_fraction - _TRACK_MAX_DROP:
                return tracked
    picks = (_ransac_draws(cfg.plane_iterations) * n).astype(np.intp)  # (k, 3)
    M = A[picks]  # (k, 3, 3)
    ok = np.abs(np.linalg.det(M)) > 1e-12  # three distinct, non-collinear grid pixels
    if not ok.any():
        return None
    coeffs = np.linalg.solve(M[ok], w[picks[ok]][..., None])[..., 0].T  # (3, k)
    # hypotheses scored on an evenly spread subset of the grid pixels
    sub = slice(None, None, max(1, n // _RANSAC_SCORING_POINTS))
    score = ((A_near[sub] @ coeffs < 1.0) & (A_far[sub] @ coeffs > 1.0)).sum(axis=0)
    best = coeffs[:, int(np.argmax(score))]
    return refit((A_near @ best < 1.0) & (A_far @ best > 1.0))


def foreground_mask(
    frame: Frame, plane: InverseDepthPlane, config: PerceptionConfig | None = None
) -> np.ndarray:
    """Grid mask (stride ``segmentation_stride``) of pixels in front of the plane by the margin.

    Grid cell (i, j) is pixel (u, v) = (j s, i s). With w the plane's inverse depth,
    z < 1/w − m ⇔ (z + m) w < 1 where w > 0; NaN depths compare False. w is affine,
    so it is positive over the whole image when it is at the four corners.
    """
    cfg = config or PerceptionConfig()
    s = cfg.segmentation_stride
    full = np.asarray(frame.depth_m)
    gh, gw = -(-full.shape[0] // s), -(-full.shape[1] // s)
    t: np.ndarray
    if gh * s == full.shape[0] and gw * s == full.shape[1]:
        # = full[::s, ::s], contiguous
        t = np.asarray(cv2.resize(full, (gw, gh), interpolation=cv2.INTER_NEAREST), np.float32)
    else:
        t = full[::s, ::s].astype(np.float32)
    a, b, c = np.float32(plane.a), np.float32(plane.b), np.float32(plane.c)
    w = (a * (np.arange(gw, dtype=np.float32) * s))[None, :] + (
        b * (np.arange(gh, dtype=np.float32) * s) + c
    )[:, None]
    t += np.float32(cfg.height_margin_m)
    t *= w
    with np.errstate(invalid="ignore"):
        mask = t < 1.0
    corners_w = plane.c + plane.a * np.array([0, (gw - 1) * s]) + plane.b * np.array([[0], [(gh - 1) * s]])
    if not (corners_w > 0).all():
        mask &= w > 0
    return mask


class _GridRegion(NamedTuple):
    """A connected foreground region on the segmentation grid.

    ``padded`` is the region's bounding box with one empty cell around it (uint8, 1 in
    the region), whose cell (1, 1) is grid cell (``row0``, ``col0``); ``n_cells`` its size.
    """

    padded: np.ndarray
    row0: int
    col0: int
    n_cells: int

    @property
    def cells(self) -> np.ndarray:
        """Boolean mask of the region over its bounding box."""
        return self.padded[1:-1, 1:-1].view(bool)


def _region_at(foreground: np.ndarray, row: int, col: int) -> _GridRegion | None:
    """The 8-connected foreground region that contains grid cell (row, col), or None."""
    if not foreground[row, col]:
        return None
    gh, gw = foreground.shape
    fill = np.zeros((gh + 2, gw + 2), np.uint8)
    image = np.ascontiguousarray(foreground).view(np.uint8)
    flags = 8 | cv2.FLOODFILL_MASK_ONLY | (1 << 8)
    n, _, _, (x, y, w, h) = cv2.floodFill(image, fill, (col, row), 0, 0, 0, flags)
    # fill's cell (1 + i, 1 + j) is grid cell (i, j); floodFill sets fill's own border to 1
    padded = fill[y : y + h + 2, x : x + w + 2].copy()
    padded[[0, -1], :] = 0
    padded[:, [0, -1]] = 0
    return _GridRegion(padded, y, x, int(n))


def obstacle_observation(
    frame: Frame,
    detection: MarkerDetection,
    *,
    plane: InverseDepthPlane | None = None,
    foreground: np.ndarray | None = None,
    config: PerceptionConfig | None = None,
) -> ObstacleObservation | Outcome:
    """y_O, r_O and ᶜz_O of the obstacle that carries ``detection``, or MISSING_DEPTH.

    ``plane`` is the support plane (fitted here if None; pass the frame's once for many
    obstacles), ``foreground`` the frame's :func:`foreground_mask` (computed here if
    None and there is a plane). The region is the one at the grid cell of the marker's
    centre; when that cell is not foreground (or there is no plane) it is the marker's
    plate, scaled.
    """
    cfg = config or PerceptionConfig()
    if plane is None:
        plane = fit_support_plane(frame, cfg)
    s = cfg.segmentation_stride
    plate = detection.centre + PLATE_TO_TAG * (detection.corners - detection.centre)
    if foreground is None and plane is not None:
        foreground = foreground_mask(frame, plane, cfg)
    region: _GridRegion | None = None
    if foreground is not None:
        col = min(max(round(detection.centre[0] / s), 0), foreground.shape[1] - 1)
        row = min(max(round(detection.centre[1] / s), 0), foreground.shape[0] - 1)
        region = _region_at(foreground, row, col)
    h, w = frame.height, frame.width
    depth = np.asarray(frame.depth_m)
    if region is not None:
        rows, cols = region.cells.shape
        r0, c0 = region.row0, region.col0
        # the minimum enclosing circle of the cells is that of the cells on the outer contour
        contours, _ = cv2.findContours(region.padded, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        offset = np.array([c0 - 1, r0 - 1])
        cells = np.concatenate([cnt.reshape(-1, 2) for cnt in contours]) + offset
        pts = np.concatenate([(cells * s).astype(np.float32), plate.astype(np.float32)])
        (cu, cv), radius = cv2.minEnclosingCircle(pts)
        radius += cfg.radius_margin_px + s * math.sqrt(2.0)
        touches = bool(r0 == 0 or c0 == 0 or (r0 + rows - 1) * s >= h - s or (c0 + cols - 1) * s >= w - s)
        source = RegionSource.DEPTH
        n_px = region.n_cells * s * s
        # the minimum over the full-resolution pixels of the region's cells (s x s pixels each)
        v0, v1 = r0 * s, min((r0 + rows) * s, h)
        u0, u1 = c0 * s, min((c0 + cols) * s, w)
        block = depth[v0:v1, u0:u1]
        if block.shape == (rows * s, cols * s):  # each cell's minimum (NaN: no valid depth), then the cells'
            cell_min = block[::s, ::s].copy()
            for i in range(s):
                for j in range(s):
                    if i or j:
                        np.fmin(cell_min, block[i::s, j::s], out=cell_min)
            sub = cell_min[region.cells]
        else:  # cells cut by the image border
            full = np.repeat(np.repeat(region.cells, s, axis=0), s, axis=1)[: v1 - v0, : u1 - u0]
            sub = block[full]
    else:
        cu, cv = (float(x) for x in detection.centre)
        radius = cfg.marker_radius_scale * PLATE_TO_TAG * detection.circumradius_px + cfg.radius_margin_px
        r = math.ceil(radius)
        v0, v1 = max(int(cv) - r, 0), min(int(cv) + r + 1, h)
        u0, u1 = max(int(cu) - r, 0), min(int(cu) + r + 1, w)
        vv, uu = np.ogrid[v0:v1, u0:u1]
        disc = (uu - cu) ** 2 + (vv - cv) ** 2 <= radius**2
        sub = depth[v0:v1, u0:u1][disc]
        touches = bool(cu - radius < 0 or cv - radius < 0 or cu + radius > w - 1 or cv + radius > h - 1)
        source = RegionSource.MARKER
        n_px = int(np.count_nonzero(disc))
    z_min = float(np.fmin.reduce(sub)) if sub.size else math.nan  # NaN only when no depth is valid
    if not math.isfinite(z_min):
        return Outcome.MISSING_DEPTH
    return ObstacleObservation(
        detection.marker_id,
        np.array([cu, cv], dtype=float),
        float(radius),
        z_min,
        detection.centre.copy(),
        source,
        touches or not detection.fully_visible,
        n_px,
    )


def foreground_labels(
    frame: Frame, plane: InverseDepthPlane, config: PerceptionConfig | None = None
) -> np.ndarray:
    """Label the connected components (8-connected, 0 = background) of :func:`foreground_mask`."""
    mask = foreground_mask(frame, plane, config).view(np.uint8)
    _, labels = cv2.connectedComponents(mask, connectivity=8)
    return np.asarray(labels)


# --------------------------------------------------------------------------- per frame


class Perception:
    """Per-frame perception for configured marker ids (target, place, obstacles).

    Markers are detected at ``config.detection_scale``, and at full resolution every
    ``config.full_detection_every`` frames (the first included); in between, the
    markers of the previous frame are looked for at full resolution where the scaled
    detection misses them (:func:`detect_markers`' ``hints``), so a marker too small
    for the scaled detection stays tracked once seen. The support plane is tracked
    from the previous frame's (:func:`fit_support_plane`), by RANSAC on those
    full-resolution frames and whenever tracking fails. Call :meth:`reset` between
    unrelated frame sequences.
    """

    def __init__(
        self,
        target_id: int,
        place_id: int,
        obstacle_ids: Sequence[int],
        config: PerceptionConfig | None = None,
    ):
        ids = [target_id, place_id, *obstacle_ids]
        if len(set(ids)) != len(ids):
            raise ValueError(
                f"marker ids must be distinct, got target {target_id}, place {place_id}, "
                f"obstacles {list(obstacle_ids)}"
            )
        self.target_id = target_id
        self.place_id = place_id
        self.obstacle_ids = tuple(obstacle_ids)
        self.config = config or PerceptionConfig()
        self._frames = 0
        self._hints: list[MarkerDetection] = []
        self._plane: InverseDepthPlane | None = None

    def __call__(self, frame: Frame) -> PerceptionResult:
        """Detect, measure and classify every configured marker in ``frame``."""
        cfg = self.config
        every = cfg.full_detection_every
        fresh = every > 0 and self._frames % every == 0  # full resolution, plane by RANSAC
        scale = 1.0 if fresh else cfg.detection_scale
        self._frames += 1
        detections = detect_markers(frame, cfg.border_px, scale, self._hints)
        self._hints = detections
        by_id = {d.marker_id: d for d in detections}
        plane: InverseDepthPlane | None = None
        foreground: np.ndarray | None = None
        if any(i in by_id for i in self.obstacle_ids):
            plane = fit_support_plane(frame, cfg, None if fresh else self._plane)
            if plane is not None:
                foreground = foreground_mask(frame, plane, cfg)
        self._plane = plane
        obstacles = []
        for marker_id in self.obstacle_ids:
            det = by_id.get(marker_id)
            if det is None:
                obstacles.append(ObstacleResult(marker_id, Outcome.LOST))
                continue
            obs = obstacle_observation(frame, det, plane=plane, foreground=foreground, config=cfg)
            if isinstance(obs, Outcome):
                obstacles.append(ObstacleResult(marker_id, obs, det))
            else:
                outcome = Outcome.PARTLY_VISIBLE if obs.touches_border else Outcome.OK
                obstacles.append(ObstacleResult(marker_id, outcome, det, obs))
        return PerceptionResult(
            frame.frame_number,
            frame.device_timestamp_s,
            self._point(frame, by_id, self.target_id),
            self._point(frame, by_id, self.place_id),
            tuple(obstacles),
            tuple(detections),
            plane,
        )

    def reset(self) -> None:
        """Forget the previous frames: the next frame is detected at full resolution."""
        self._frames = 0
        self._hints = []
        self._plane = None

    def _point(self, frame: Frame, by_id: dict[int, MarkerDetection], marker_id: int) -> PointResult:
        det = by_id.get(marker_id)
        if det is None:
            return PointResult(marker_id, Outcome.LOST)
        obs = feature_point(
            frame,
            det,
            interior_scale=self.config.interior_scale,
            min_valid_fraction=self.config.min_valid_fraction,
        )
        if isinstance(obs, Outcome):
            return PointResult(marker_id, obs, det)
        return PointResult(marker_id, Outcome.OK if det.fully_visible else Outcome.PARTLY_VISIBLE, det, obs)
