"""From an RGB-D :class:`Frame` to what the controller needs: y, ᶜz, y_O, r_O, ᶜz_O.

Markers are AprilTag 36h11 (``cv2.aruco.DICT_APRILTAG_36h11``), found with OpenCV's
``ArucoDetector`` and sub-pixel corner refinement.

- **Feature point** (target, place): y is the marker's centre, the intersection of its
  diagonals (the projection of the square's centre, exact under perspective), and its
  depth the median of the valid depths over the marker's interior (the quad shrunk
  by ``interior_scale``), so that NaN holes and edge pixels do not bias it.
- **Obstacle** (MATH.md §6): the obstacle's pixel region is segmented in depth. The
  table is a plane, and a plane's *inverse* depth is affine in the pixel coordinates
  (1/z = a u + b v + c) whatever the intrinsics; :func:`fit_support_plane` finds it
  by RANSAC, and the obstacle's region is the connected set of pixels standing at
  least ``height_margin_m`` in front of it that contains the marker. y_O and r_O are
  the centre and radius of the region's minimum enclosing circle, r_O enlarged by
  ``radius_margin_px`` (the sampling grid's spacing and a safety margin), so the disc
  over-approximates the obstacle's visible pixels, side faces included. ᶜz_O is the
  minimum valid depth over the region. Without a support plane (none visible) the
  region falls back to the marker's plate: its circumscribed circle scaled by
  ``marker_radius_scale`` plus the margin (:attr:`RegionSource.MARKER`).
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


@lru_cache(maxsize=1)
def _detector() -> Any:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 4
    dictionary = cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY)
    return cv2.aruco.ArucoDetector(dictionary, params)


def _diagonal_centre(c: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals 0-2 and 1-3 of a quad (4, 2)."""
    p, r = c[0], c[2] - c[0]
    q, s = c[1], c[3] - c[1]
    denom = r[0] * s[1] - r[1] * s[0]
    if abs(denom) < 1e-9:
        return np.asarray(c.mean(axis=0))
    t = ((q[0] - p[0]) * s[1] - (q[1] - p[1]) * s[0]) / denom
    return np.asarray(p + t * r)


def detect_markers(frame: Frame, border_px: float = PerceptionConfig.border_px) -> list[MarkerDetection]:
    """All 36h11 markers in the frame's colour image, by increasing id."""
    gray = cv2.cvtColor(np.asarray(frame.color), cv2.COLOR_RGB2GRAY)
    corners, ids, _ = _detector().detectMarkers(gray)
    if ids is None:
        return []
    h, w = gray.shape
    out = []
    for quad, marker_id in zip(corners, ids.reshape(-1), strict=True):
        c = quad.reshape(4, 2).astype(float)
        inside = (
            (c[:, 0] >= border_px)
            & (c[:, 0] <= w - 1 - border_px)
            & (c[:, 1] >= border_px)
            & (c[:, 1] <= h - 1 - border_px)
        )
        out.append(MarkerDetection(int(marker_id), c, _diagonal_centre(c), bool(inside.all())))
    return sorted(out, key=lambda d: d.marker_id)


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
    return PointObservation(
        detection.marker_id, detection.centre.copy(), float(np.median(valid)), int(valid.size)
    )


# --------------------------------------------------------------------------- obstacles


def fit_support_plane(frame: Frame, config: PerceptionConfig | None = None) -> InverseDepthPlane | None:
    """Find the dominant plane (the table) in inverse depth, by RANSAC on a pixel grid, or None.

    Deterministic (fixed seed). None when no plane holds ``plane_min_inlier_fraction``
    of the valid grid pixels.
    """
    cfg = config or PerceptionConfig()
    s = cfg.plane_stride
    depth = np.asarray(frame.depth_m)[s // 2 :: s, s // 2 :: s]
    vv, uu = np.nonzero(np.isfinite(depth))
    if vv.size < 16:
        return None
    z = depth[vv, uu].astype(float)
    u = uu * s + s // 2
    v = vv * s + s // 2
    A = np.stack([u, v, np.ones_like(u)], axis=1).astype(float)
    w = 1.0 / z
    rng = np.random.default_rng(0)
    picks = rng.integers(0, z.size, size=(cfg.plane_iterations, 3))
    M = A[picks]  # (k, 3, 3)
    ok = np.abs(np.linalg.det(M)) > 1e-9
    if not ok.any():
        return None
    coeffs = np.linalg.solve(M[ok], w[picks[ok]][..., None])[..., 0]  # (k, 3)
    inliers = _plane_inliers(A, z, coeffs.T, cfg.plane_tolerance_m)  # (n, k)
    best = int(np.argmax(inliers.sum(axis=0)))
    mask = inliers[:, best]
    # refit on the inliers, then take the inliers of the refined plane
    sol = np.linalg.lstsq(A[mask], w[mask], rcond=None)[0]
    mask = _plane_inliers(A, z, sol[:, None], cfg.plane_tolerance_m)[:, 0]
    fraction = float(mask.mean())
    if fraction < cfg.plane_min_inlier_fraction:
        return None
    return InverseDepthPlane(float(sol[0]), float(sol[1]), float(sol[2]), fraction)


def _plane_inliers(A: np.ndarray, z: np.ndarray, coeffs: np.ndarray, tol_m: float) -> np.ndarray:
    w_model = A @ coeffs
    with np.errstate(divide="ignore", invalid="ignore"):
        residual = np.abs(1.0 / w_model - z[:, None])
    return np.asarray((w_model > 1e-6) & (residual < tol_m))


def foreground_mask(
    frame: Frame, plane: InverseDepthPlane, config: PerceptionConfig | None = None
) -> np.ndarray:
    """Grid mask (stride ``segmentation_stride``) of pixels in front of the plane by the margin."""
    cfg = config or PerceptionConfig()
    s = cfg.segmentation_stride
    depth = np.asarray(frame.depth_m)[::s, ::s]
    v = (np.arange(depth.shape[0]) * s)[:, None].astype(np.float32)
    u = (np.arange(depth.shape[1]) * s)[None, :].astype(np.float32)
    w = np.float32(plane.a) * u + np.float32(plane.b) * v + np.float32(plane.c)
    with np.errstate(invalid="ignore"):
        # z < z_plane − m  ⇔  z·w < 1 − m·w (w > 0); NaN depths compare False
        return np.asarray((w > 0) & (depth * w < 1.0 - np.float32(cfg.height_margin_m) * w))


def obstacle_observation(
    frame: Frame,
    detection: MarkerDetection,
    *,
    plane: InverseDepthPlane | None = None,
    labels: np.ndarray | None = None,
    config: PerceptionConfig | None = None,
) -> ObstacleObservation | Outcome:
    """y_O, r_O and ᶜz_O of the obstacle that carries ``detection``, or MISSING_DEPTH.

    ``plane`` is the support plane (fitted here if None; pass the frame's once for many
    obstacles), ``labels`` the connected components of :func:`foreground_mask` (computed
    here if None).
    """
    cfg = config or PerceptionConfig()
    if plane is None:
        plane = fit_support_plane(frame, cfg)
    if plane is not None and labels is None:
        labels = foreground_labels(frame, plane, cfg)
    s = cfg.segmentation_stride
    plate = detection.centre + PLATE_TO_TAG * (detection.corners - detection.centre)
    region: np.ndarray | None = None
    if labels is not None:
        gu = round(detection.centre[0] / s)
        gv = round(detection.centre[1] / s)
        gv, gu = min(max(gv, 0), labels.shape[0] - 1), min(max(gu, 0), labels.shape[1] - 1)
        label = int(labels[gv, gu])
        if label > 0:
            region = labels == label
    h, w = frame.height, frame.width
    depth = np.asarray(frame.depth_m)
    if region is not None:
        gv_idx, gu_idx = np.nonzero(region)
        pts = np.concatenate(
            [
                np.stack([gu_idx * s, gv_idx * s], axis=1).astype(np.float32),
                plate.astype(np.float32),
            ]
        )
        (cu, cv), radius = cv2.minEnclosingCircle(pts)
        radius += cfg.radius_margin_px + s * math.sqrt(2.0)
        touches = bool(
            gv_idx.min() == 0 or gu_idx.min() == 0 or gv_idx.max() * s >= h - s or gu_idx.max() * s >= w - s
        )
        source = RegionSource.DEPTH
        n_px = int(gv_idx.size * s * s)
        # the minimum over the full-resolution pixels of the region's bounding box, masked
        v0, v1 = gv_idx.min() * s, min((gv_idx.max() + 1) * s, h)
        u0, u1 = gu_idx.min() * s, min((gu_idx.max() + 1) * s, w)
        sub_region = region[gv_idx.min() : gv_idx.max() + 1, gu_idx.min() : gu_idx.max() + 1]
        full = np.repeat(np.repeat(sub_region, s, axis=0), s, axis=1)[: v1 - v0, : u1 - u0]
        sub = depth[v0:v1, u0:u1][full]
    else:
        cu, cv = (float(x) for x in detection.centre)
        radius = cfg.marker_radius_scale * PLATE_TO_TAG * detection.circumradius_px + cfg.radius_margin_px
        r = math.ceil(radius)
        v0, v1 = max(int(cv) - r, 0), min(int(cv) + r + 1, h)
        u0, u1 = max(int(cu) - r, 0), min(int(cu) + r + 1, w)
        vv, uu = np.mgrid[v0:v1, u0:u1]
        disc = (uu - cu) ** 2 + (vv - cv) ** 2 <= radius**2
        sub = depth[v0:v1, u0:u1][disc]
        touches = bool(cu - radius < 0 or cv - radius < 0 or cu + radius > w - 1 or cv + radius > h - 1)
        source = RegionSource.MARKER
        n_px = int(disc.sum())
    valid = sub[np.isfinite(sub)]
    if valid.size == 0:
        return Outcome.MISSING_DEPTH
    return ObstacleObservation(
        detection.marker_id,
        np.array([cu, cv], dtype=float),
        float(radius),
        float(valid.min()),
        detection.centre.copy(),
        source,
        touches or not detection.fully_visible,
        n_px,
    )


def foreground_labels(
    frame: Frame, plane: InverseDepthPlane, config: PerceptionConfig | None = None
) -> np.ndarray:
    """Label the connected components (8-connected, 0 = background) of :func:`foreground_mask`."""
    mask = foreground_mask(frame, plane, config).astype(np.uint8)
    _, labels = cv2.connectedComponents(mask, connectivity=8)
    return np.asarray(labels)


# --------------------------------------------------------------------------- per frame


class Perception:
    """Per-frame perception for configured marker ids (target, place, obstacles)."""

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

    def __call__(self, frame: Frame) -> PerceptionResult:
        """Detect, measure and classify every configured marker in ``frame``."""
        cfg = self.config
        detections = detect_markers(frame, cfg.border_px)
        by_id = {d.marker_id: d for d in detections}
        plane: InverseDepthPlane | None = None
        labels: np.ndarray | None = None
        if any(i in by_id for i in self.obstacle_ids):
            plane = fit_support_plane(frame, cfg)
            if plane is not None:
                labels = foreground_labels(frame, plane, cfg)
        obstacles = []
        for marker_id in self.obstacle_ids:
            det = by_id.get(marker_id)
            if det is None:
                obstacles.append(ObstacleResult(marker_id, Outcome.LOST))
                continue
            obs = obstacle_observation(frame, det, plane=plane, labels=labels, config=cfg)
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
