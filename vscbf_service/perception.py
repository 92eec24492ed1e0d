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
Between its searches of the whole frame (every ``search_every`` frames, and whenever a
tracked marker is not where it was) it detects only in regions of interest around the
previous frame's markers (:func:`detect_in_regions`), the same way.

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
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from functools import lru_cache
from typing import Any, NamedTuple, Protocol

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


_detectors = threading.local()


def _detector(kind: str = "full") -> Any:
    """OpenCV's detector for full-resolution images, the ``"scaled"`` image or ``"crop"``s.

    The scaled detector keeps candidates down to 1 px from the border (the 3 px rule is
    applied at full resolution) and thresholds with two windows, 5 and 15 px (10 and
    30 px at full resolution; OpenCV's full-resolution default is 3, 13 and 23 px). The
    crop detector thresholds with 13 and 23 px. A 3 px window is the expensive one: it
    makes a contour of nearly every bit, and every contour is a candidate to identify.
    One per thread and kind: the background marker search detects beside the loop.
    """
    cache: dict[str, Any] | None = getattr(_detectors, "by_kind", None)
    if cache is None:
        cache = _detectors.by_kind = {}
    detector = cache.get(kind)
    if detector is None:
        detector = cache[kind] = cv2.aruco.ArucoDetector(_dictionary(), _detector_parameters(kind))
    return detector


@lru_cache(maxsize=1)
def _dictionary() -> Any:
    return cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY)


def _detector_parameters(kind: str) -> Any:
    """The parameters of :func:`_detector` (a new object)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 4
    if kind == "scaled":
        params.minDistanceToBorder = 1
        params.adaptiveThreshWinSizeMin, params.adaptiveThreshWinSizeMax = 5, 15
    elif kind == "crop":
        params.adaptiveThreshWinSizeMin, params.adaptiveThreshWinSizeMax = 13, 23
    return params


def _region_detector(kind: str, min_perimeter_px: float, image_size_px: int) -> Any:
    """:func:`_detector` (``"scaled"`` or ``"crop"``) for a region of interest of ``image_size_px``.

    Candidates shorter than ``min_perimeter_px`` (at the region's resolution) are not
    examined: OpenCV's default minimum is relative to the image's size, which in a small
    region lets every bit of a marker become a candidate to identify, and they, not the
    pixels, cost the time. (A detector costs microseconds to make.)
    """
    params = _detector_parameters(kind)
    params.adaptiveThreshWinSizeMin = params.adaptiveThreshWinSizeMax
    params.minMarkerPerimeterRate = min(
        max(min_perimeter_px / image_size_px, params.minMarkerPerimeterRate), params.maxMarkerPerimeterRate
    )
    return cv2.aruco.ArucoDetector(_dictionary(), params)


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
    return _detections(found, (h, w), border_px)


def _detections(
    found: Sequence[tuple[int, np.ndarray]], shape: tuple[int, int], border_px: float
) -> list[MarkerDetection]:
    """:class:`MarkerDetection` objects of (id, corners) in an image of ``shape``, by increasing id."""
    h, w = shape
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


#: a tracked marker is looked for this far around where it was [px], at least (else half its side)
_ROI_MIN_SLACK_PX = 16.0
#: margin of a region of interest for the scaled detector beyond where the marker may be
#: [px]: half its largest threshold window (15 px there, 30 px here), the refinement
#: window and the border distance
_ROI_SCALED_MARGIN_PX = 32


def detect_in_regions(
    frame: Frame,
    hints: Sequence[MarkerDetection],
    border_px: float = PerceptionConfig.border_px,
    scale: float = PerceptionConfig.detection_scale,
) -> list[MarkerDetection] | None:
    """The ``hints`` (the previous frame's markers) detected again near where they were, or None.

    Each marker is looked for in a region of interest: its bounding box grown by half
    its side (at least ``_ROI_MIN_SLACK_PX``), where it may have moved since, plus the
    margin its detector needs. Only that region is converted to grey and searched, the
    way :func:`detect_markers` searches the whole image: at ``scale`` with the corners
    refined at full resolution, or at full resolution for markers with fine bits (the
    crop detector, as for :func:`detect_markers`' hints). The region's origin and size
    are multiples of ``1/scale`` pixels, so its scaled pixels are those of the whole
    image's. Markers found there whose centre lies in a region are returned, each once.

    None when some hint is not found in its region (it moved farther, left the view or
    is occluded): the caller then searches the whole frame. Markers that were not in
    ``hints`` are found only if they lie in some region: the caller searches the whole
    frame periodically for new ones.
    """
    color = np.asarray(frame.color)
    h, w = color.shape[:2]
    inv = 1.0 / scale
    align = round(inv) if scale < 1.0 and abs(inv - round(inv)) < 1e-9 else 1
    m = _MIN_DISTANCE_TO_BORDER_PX
    found: list[tuple[int, np.ndarray]] = []
    for hint in hints:
        module = _module_px(hint.corners)
        slack = max(0.5 * module * _MARKER_MODULES, _ROI_MIN_SLACK_PX)
        lo, hi = hint.corners.min(axis=0) - slack, hint.corners.max(axis=0) + slack

        def within(q: np.ndarray, lo: np.ndarray = lo, hi: np.ndarray = hi) -> bool:
            centre = q.mean(axis=0)
            return bool(((centre >= lo) & (centre <= hi)).all())

        if any(i == hint.marker_id and within(q) for i, q in found):
            continue  # found in another marker's region
        fine = scale >= 1.0 or module * scale < _EXACT_MODULE_PX
        margin = _CROP_MARGIN_PX if fine else _ROI_SCALED_MARGIN_PX
        u0 = max(math.floor(lo[0]) - margin, 0) // align * align
        v0 = max(math.floor(lo[1]) - margin, 0) // align * align
        u1 = min(-(-(math.ceil(hi[0]) + margin + 1 - u0) // align) * align + u0, w)
        v1 = min(-(-(math.ceil(hi[1]) + margin + 1 - v0) // align) * align + v0, h)
        if u1 - u0 < 8 or v1 - v0 < 8:
            return None
        gray = cv2.cvtColor(color[v0:v1, u0:u1], cv2.COLOR_RGB2GRAY)
        # candidates under half the marker's perimeter are not it (nor did it halve in a frame)
        perimeter = 0.5 * 4 * _MARKER_MODULES * module
        if fine:
            detector = _region_detector("crop", perimeter, max(u1 - u0, v1 - v0))
            crop = _detect_full(gray, detector=detector)
            quads = _refine_corners(gray, [q for _, q in crop], scale)
            crop = [(i, q) for (i, _), q in zip(crop, quads, strict=True)]
        else:
            size = max(round((u1 - u0) * scale), round((v1 - v0) * scale))
            crop = _detect_scaled(gray, scale, (), _region_detector("scaled", perimeter * scale, size))
        offset = np.array([u0, v0], dtype=float)
        for i, q in crop:
            q = q + offset
            qlo, qhi = q.min(axis=0), q.max(axis=0)
            if qlo[0] < m or qlo[1] < m or qhi[0] > w - 1 - m or qhi[1] > h - 1 - m or not within(q):
                continue
            if not any(j == i and np.abs(p.mean(axis=0) - q.mean(axis=0)).max() < 1.0 for j, p in found):
                found.append((i, q))
        if not any(i == hint.marker_id and within(q) for i, q in found):
            return None
    return _detections(found, (h, w), border_px)


def _detect_full(
    gray: np.ndarray, offset: tuple[int, int] = (0, 0), kind: str = "full", detector: Any = None
) -> list[tuple[int, np.ndarray]]:
    """(id, corners (4, 2) [px]) of the markers OpenCV finds in ``gray`` (at ``offset`` in the image)."""
    corners, ids, _ = (detector if detector is not None else _detector(kind)).detectMarkers(gray)
    if ids is None:
        return []
    quads = (c.reshape(4, 2).astype(float) + offset for c in corners)
    return [(int(i), q) for q, i in zip(quads, ids.reshape(-1), strict=True)]


def _detect_scaled(
    gray: np.ndarray, scale: float, hints: Sequence[MarkerDetection], detector: Any = None
) -> list[tuple[int, np.ndarray]]:
    """The scaled detection of :func:`detect_markers` (``scale`` < 1)."""
    h, w = gray.shape
    size = (max(round(w * scale), 1), max(round(h * scale), 1))
    small = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    corners, ids, rejected = (detector if detector is not None else _detector("scaled")).detectMarkers(small)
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
    |w z − 1| < tol w (which implies w > 0): one matrix product scores all hypotheses at
    once, without a division.
    """
    cfg = config or PerceptionConfig()
    s = cfg.plane_stride
    grid = np.asarray(frame.depth_m)[s // 2 :: s, s // 2 :: s]
    valid = np.isfinite(grid)
    z = grid[valid].astype(float)
    n = z.size
    if n < 16:
        return None
    # pixel coordinates scaled to [0, 1) for the conditioning of the normal equations
    su, sv = 1.0 / frame.width, 1.0 / frame.height
    A = _plane_grid(frame.height, frame.width, s)[valid.ravel()]
    w = 1.0 / z
    tol = cfg.plane_tolerance_m

    def inliers(sol: np.ndarray) -> np.ndarray:
        # |1/w − z| < tol with w = A sol ⇔ |w z − 1| < tol w (false where w ≤ 0)
        ws = A @ sol
        return np.asarray(np.abs(ws * z - 1.0) < tol * ws)

    def refit(mask: np.ndarray) -> InverseDepthPlane | None:
        # least squares in inverse depth on the inliers, then the refined plane's inliers
        sel = A[mask]
        sol = np.linalg.solve(sel.T @ sel, sel.T @ w[mask])
        fraction = np.count_nonzero(inliers(sol)) / n
        if fraction < cfg.plane_min_inlier_fraction:
            return None
        return InverseDepthPlane(float(sol[0] * su), float(sol[1] * sv), float(sol[2]), float(fraction))

    if previous is not None:
        prev_w = A @ np.array([previous.a / su, previous.b / sv, previous.c])
        wide = _TRACK_TOLERANCE_SCALE * tol
        near = np.abs(1.0 - prev_w * z) < wide * prev_w  # |1/w − z| < wide, w > 0
        if np.count_nonzero(near) >= 16:
            sel = A[near]
            sol = np.linalg.solve(sel.T @ sel, sel.T @ w[near])
            tracked = refit(inliers(sol))  # on the plain inliers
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
    W = A[sub] @ coeffs
    score = (np.abs(W * z[sub, None] - 1.0) < tol * W).sum(axis=0)
    best = coeffs[:, int(np.argmax(score))]
    return refit(inliers(best))


@lru_cache(maxsize=8)
def _plane_grid(height: int, width: int, s: int) -> np.ndarray:
    """(u/width, v/height, 1) of the plane grid's pixels (rows of ``depth[s//2::s, s//2::s]``), read-only."""
    v = (np.arange(s // 2, height, s) + 0.0) / height
    u = (np.arange(s // 2, width, s) + 0.0) / width
    grid = np.empty((v.size, u.size, 3))
    grid[..., 0] = u[None, :]
    grid[..., 1] = v[:, None]
    grid[..., 2] = 1.0
    out = grid.reshape(-1, 3)
    out.flags.writeable = False
    return out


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
    return _foreground_window(full, plane, s, cfg.height_margin_m, (0, gh), (0, gw))


def _foreground_window(
    full: np.ndarray, plane: InverseDepthPlane, s: int, margin_m: float,
    rows: tuple[int, int], cols: tuple[int, int],
) -> np.ndarray:
    """:func:`foreground_mask` over grid rows ``rows`` and columns ``cols`` ([start, stop)).

    The same float32 operations on the same values as for the whole grid, so a window
    of the whole grid's mask, bit for bit.
    """
    (r0, r1), (c0, c1) = rows, cols
    t: np.ndarray
    if (r0, c0) == (0, 0) and r1 * s == full.shape[0] and c1 * s == full.shape[1]:
        # = full[::s, ::s], contiguous
        t = np.asarray(cv2.resize(full, (c1, r1), interpolation=cv2.INTER_NEAREST), np.float32)
    else:
        t = full[r0 * s : r1 * s : s, c0 * s : c1 * s : s].astype(np.float32)
    a, b, c = np.float32(plane.a), np.float32(plane.b), np.float32(plane.c)
    w = (a * (np.arange(c0, c1, dtype=np.float32) * s))[None, :] + (
        b * (np.arange(r0, r1, dtype=np.float32) * s) + c
    )[:, None]
    t += np.float32(margin_m)
    t *= w
    with np.errstate(invalid="ignore"):
        mask = t < 1.0
    corners_w = plane.c + plane.a * np.array([c0, c1 - 1]) * s + plane.b * np.array([[r0], [r1 - 1]]) * s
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


#: the first window of :func:`_region_near` around an obstacle's marker, in plate radii
_REGION_WINDOW_PLATE_RADII = 4.0


def _region_near(
    frame: Frame, plane: InverseDepthPlane, row: int, col: int, plate_radius_px: float,
    cfg: PerceptionConfig,
) -> _GridRegion | None:
    """:func:`_region_at` of the frame's :func:`foreground_mask`, segmenting only around the region.

    The foreground is computed on a window of the grid about (row, col),
    ``_REGION_WINDOW_PLATE_RADII`` plate radii a side; while the region found there
    reaches an edge of the window that is not the grid's, the window doubles. A region
    that reaches no such edge is the whole mask's (8-connected: it cannot continue past
    a window edge it does not touch), so the result is :func:`_region_at`'s.
    """
    s = cfg.segmentation_stride
    depth = np.asarray(frame.depth_m)
    gh, gw = -(-depth.shape[0] // s), -(-depth.shape[1] // s)
    half = max(math.ceil(_REGION_WINDOW_PLATE_RADII * plate_radius_px / s), 8)
    while True:
        r0, r1 = max(row - half, 0), min(row + half + 1, gh)
        c0, c1 = max(col - half, 0), min(col + half + 1, gw)
        window = _foreground_window(depth, plane, s, cfg.height_margin_m, (r0, r1), (c0, c1))
        region = _region_at(window, row - r0, col - c0)
        if region is None:
            return None
        rows, cols = region.cells.shape
        open_edge = (
            (region.row0 == 0 and r0 > 0) or (region.col0 == 0 and c0 > 0)
            or (region.row0 + rows == r1 - r0 and r1 < gh) or (region.col0 + cols == c1 - c0 and c1 < gw)
        )
        if not open_edge:
            return region._replace(row0=region.row0 + r0, col0=region.col0 + c0)
        half *= 2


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
    obstacles), ``foreground`` the frame's :func:`foreground_mask` (if None and there is
    a plane, the foreground is segmented only around the region, :func:`_region_near`:
    the same region). The region is the one at the grid cell of the marker's
    centre; when that cell is not foreground (or there is no plane) it is the marker's
    plate, scaled.
    """
    cfg = config or PerceptionConfig()
    if plane is None:
        plane = fit_support_plane(frame, cfg)
    s = cfg.segmentation_stride
    plate = detection.centre + PLATE_TO_TAG * (detection.corners - detection.centre)
    region: _GridRegion | None = None
    if foreground is not None:
        col = min(max(round(detection.centre[0] / s), 0), foreground.shape[1] - 1)
        row = min(max(round(detection.centre[1] / s), 0), foreground.shape[0] - 1)
        region = _region_at(foreground, row, col)
    elif plane is not None:
        gh, gw = -(-frame.height // s), -(-frame.width // s)
        col = min(max(round(detection.centre[0] / s), 0), gw - 1)
        row = min(max(round(detection.centre[1] / s), 0), gh - 1)
        radius = float(np.max(np.linalg.norm(plate - detection.centre, axis=1)))
        region = _region_near(frame, plane, row, col, radius, cfg)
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


class SearchSource(Protocol):
    """Where :class:`Perception` takes finished background searches from (:mod:`marker_search`)."""

    def take(self) -> _FinishedSearch | None:
        """The newest finished search not taken yet, or None."""
        ...

    def clear(self) -> None:
        """Forget what is waiting and what finished."""
        ...


class _FinishedSearch(Protocol):
    @property
    def detections(self) -> Sequence[MarkerDetection]: ...


def _with_new_markers(
    tracked: Sequence[MarkerDetection], found: Sequence[MarkerDetection]
) -> list[MarkerDetection]:
    """``tracked``, and the markers of ``found`` (an older frame's search) whose ids are not tracked."""
    ids = {d.marker_id for d in tracked}
    new = [d for d in found if d.marker_id not in ids]
    if not new:
        return list(tracked)
    return sorted([*tracked, *new], key=lambda d: (d.marker_id, d.centre[1], d.centre[0]))


class Perception:
    """Per-frame perception for configured marker ids (target, place, obstacles).

    Markers are detected at full resolution every ``config.full_detection_every``
    frames (the first included), and in the whole frame at ``config.detection_scale``
    every ``config.search_every`` frames; there the markers of the previous frame are
    looked for at full resolution where the scaled detection misses them
    (:func:`detect_markers`' ``hints``), so a marker too small for the scaled detection
    stays tracked once seen. On the other frames only regions of interest around the
    previous frame's markers are searched (:func:`detect_in_regions`), and the whole
    frame as well when one of them is not found there: a marker that moved far, or
    left the view, is found or reported LOST in the same frame, and one that enters the
    view is found within ``search_every`` frames. The support plane is tracked
    from the previous frame's (:func:`fit_support_plane`), by RANSAC on those
    full-resolution frames and whenever tracking fails. Call :meth:`reset` between
    unrelated frame sequences.

    With a ``searcher`` (:class:`marker_search.BackgroundMarkerSearch`) the periodic
    whole-frame searches leave the frame's perception: every frame is tracked in its
    regions of interest, the markers a finished background search found that are not
    tracked join them, and only a tracked marker not found in its region (or the first
    frame) makes the frame search the whole frame: with nothing tracked, markers that
    come into view are found by the searcher, as any marker entering the view is. The
    caller offers each frame to the searcher once its command is sent (:attr:`tracked`
    are the markers to pass).
    """

    def __init__(
        self,
        target_id: int,
        place_id: int,
        obstacle_ids: Sequence[int],
        config: PerceptionConfig | None = None,
        searcher: SearchSource | None = None,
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
        self.searcher = searcher
        #: frames whose own whole-frame search ran (inline periodic ones included)
        self.whole_frame_searches = 0

    @property
    def tracked(self) -> tuple[MarkerDetection, ...]:
        """The markers found in the last frame."""
        return tuple(self._hints)

    def __call__(self, frame: Frame) -> PerceptionResult:
        """Detect, measure and classify every configured marker in ``frame``."""
        cfg = self.config
        k = self._frames
        self._frames += 1
        every = cfg.full_detection_every
        fresh = every > 0 and k % every == 0  # full resolution, plane by RANSAC
        detections: list[MarkerDetection] | None = None
        if self.searcher is not None:
            found = self.searcher.take()
            if found is not None:
                self._hints = _with_new_markers(self._hints, found.detections)
            if self._hints:
                detections = detect_in_regions(frame, self._hints, cfg.border_px, cfg.detection_scale)
            elif k > 0:  # nothing tracked: markers entering the view are the searcher's to find
                detections = []
        elif fresh:
            detections = detect_markers(frame, cfg.border_px, 1.0)
            self.whole_frame_searches += 1
        elif self._hints and k % cfg.search_every:
            detections = detect_in_regions(frame, self._hints, cfg.border_px, cfg.detection_scale)
        if detections is None:  # a search of the whole frame (periodic, or a tracked marker not found)
            detections = detect_markers(frame, cfg.border_px, cfg.detection_scale, self._hints)
            self.whole_frame_searches += 1
        self._hints = detections
        by_id = {d.marker_id: d for d in detections}
        plane: InverseDepthPlane | None = None
        if any(i in by_id for i in self.obstacle_ids):
            plane = fit_support_plane(frame, cfg, None if fresh else self._plane)
        self._plane = plane
        obstacles = []
        for marker_id in self.obstacle_ids:
            det = by_id.get(marker_id)
            if det is None:
                obstacles.append(ObstacleResult(marker_id, Outcome.LOST))
                continue
            obs = obstacle_observation(frame, det, plane=plane, config=cfg)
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
        if self.searcher is not None:
            self.searcher.clear()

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
