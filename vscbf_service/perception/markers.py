"""AprilTag 36h11 detection: scaled, refined to sub-pixel, rescued at full resolution, in regions."""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from vscbf_service.frame import Frame
from vscbf_service.perception.results import MarkerDetection, PerceptionConfig

#: the marker family (OpenCV's predefined dictionary id)
MARKER_DICTIONARY = cv2.aruco.DICT_APRILTAG_36h11
#: printed plate side / black square side (36h11: 8 cells with a one-cell white quiet zone a side)
PLATE_TO_TAG = 10.0 / 8.0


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
