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

from collections.abc import Sequence
from typing import Protocol

from vscbf_service.frame import Frame
from vscbf_service.perception.depth import feature_point
from vscbf_service.perception.end_effector import SelfMask
from vscbf_service.perception.markers import detect_in_regions, detect_markers
from vscbf_service.perception.obstacles import fit_support_plane, obstacle_observation
from vscbf_service.perception.results import (
    InverseDepthPlane,
    MarkerDetection,
    ObstacleResult,
    Outcome,
    PerceptionConfig,
    PerceptionResult,
    PointResult,
)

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
        #: the gripper's silhouette (:class:`~vscbf_service.perception.end_effector.SelfMask`):
        #: its pixels take no part in the support plane and the obstacle regions
        self.self_mask: SelfMask | None = None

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
        scene = frame
        if self.self_mask is not None and any(i in by_id for i in self.obstacle_ids):
            scene = self.self_mask.apply(frame)
        if any(i in by_id for i in self.obstacle_ids):
            plane = fit_support_plane(scene, cfg, None if fresh else self._plane)
        self._plane = plane
        obstacles = []
        for marker_id in self.obstacle_ids:
            det = by_id.get(marker_id)
            if det is None:
                obstacles.append(ObstacleResult(marker_id, Outcome.LOST))
                continue
            obs = obstacle_observation(scene, det, plane=plane, config=cfg)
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
