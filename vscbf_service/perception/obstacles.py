"""Obstacles in depth (MATH.md §6): the support plane (RANSAC), the region, y_O, r_O, ᶜz_O."""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import cv2
import numpy as np

from vscbf_service.frame import Frame
from vscbf_service.perception.markers import PLATE_TO_TAG
from vscbf_service.perception.results import (
    InverseDepthPlane,
    MarkerDetection,
    ObstacleObservation,
    Outcome,
    PerceptionConfig,
    RegionSource,
)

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
