"""y_ξ, the end effector's pixel, measured from the image (MATH.md §10), and the gripper's silhouette.

The camera is rigid on the flange and the gripper's fiducial is fixed in the flange frame,
so the image of the fiducial's centre is one constant pixel, y_ξ. :class:`EndEffectorPixel`
finds it from the first ``frames`` sightings of the fiducial: their median, accepted only
when every sighting lies within ``tolerance_px`` of it. Afterwards every sighting is
checked against it: one further away than the tolerance means the camera moved on its
mount (it slipped), which :meth:`EndEffectorPixel.observe` reports as ``"slipped"``. A
sighting must be fully visible (all four corners inside the image's border band): a
marker cut by the border has a biased centre.

The gripper is in view, so its pixels are nearer than anything on the table. The same
first frames give its silhouette (:class:`SelfMask`: the pixels nearer than
``max_depth_m``, grown by a few pixels), and :meth:`SelfMask.apply` hides their depth from
obstacle segmentation (an obstacle cannot be seen through the gripper, so nothing is lost
behind it; only an obstacle *between* the lens and the fingers would be, and that is
inside d_s already).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from vscbf_service.frame import Frame
from vscbf_service.perception.markers import detect_markers
from vscbf_service.perception.results import MarkerDetection

Status = Literal["given", "measuring", "measured", "unseen", "ok", "slipped", "spread"]


@dataclass(frozen=True)
class EndEffectorReading:
    """What one frame told about y_ξ.

    ``status``: ``given`` (configured, no fiducial), ``measuring`` (``sightings`` of
    ``frames`` so far), ``measured`` (this frame completed the measurement: ``y_px`` is
    y_ξ, ``spread_px`` the largest distance of a sighting from it), ``unseen`` (the
    fiducial is not (fully) visible in this frame), ``ok`` (seen within the tolerance of
    y_ξ), ``slipped`` (seen ``offset_px`` from y_ξ, beyond the tolerance: a fault),
    ``spread`` (the first sightings disagree by more than the tolerance: a fault).
    """

    status: Status
    y_px: np.ndarray | None
    sightings: int = 0
    spread_px: float = 0.0
    offset_px: float = 0.0
    seen_px: np.ndarray | None = None

    @property
    def fault(self) -> bool:
        """The camera moved on its mount (or never held still while y_ξ was measured)."""
        return self.status in ("slipped", "spread")

    def cause(self, tolerance_px: float) -> str:
        """The fault's cause in words ('' when there is none)."""
        if self.status == "slipped" and self.seen_px is not None and self.y_px is not None:
            return (f"the gripper's fiducial is at ({self.seen_px[0]:.1f}, {self.seen_px[1]:.1f}) px, "
                    f"{self.offset_px:.1f} px from y_xi = ({self.y_px[0]:.1f}, {self.y_px[1]:.1f}) "
                    f"(tolerance {tolerance_px:g} px): the camera moved on its mount")
        if self.status == "spread":
            return (f"the gripper's fiducial moved {self.spread_px:.1f} px over the first {self.sightings} "
                    f"sightings (tolerance {tolerance_px:g} px): y_xi is not constant, the camera is loose")
        return ""


@dataclass
class EndEffectorPixel:
    """y_ξ from the gripper's fiducial (see the module docstring), or given.

    ``fiducial_id`` < 0: y_ξ is ``given_px`` and nothing is measured.
    """

    fiducial_id: int
    frames: int
    tolerance_px: float
    given_px: tuple[float, ...] | None = None
    _seen: list[np.ndarray] = field(default_factory=list)
    y_px: np.ndarray | None = None
    spread_px: float = math.nan

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise ValueError(f"frames must be >= 1, got {self.frames}")
        if not self.tolerance_px > 0:
            raise ValueError(f"tolerance_px must be > 0, got {self.tolerance_px}")
        if self.fiducial_id < 0:
            if self.given_px is None:
                raise ValueError("without a fiducial y_xi must be given")
            self.y_px = np.asarray(self.given_px, dtype=float)
            self.spread_px = 0.0

    @property
    def measured(self) -> bool:
        """y_ξ is known (measured or given)."""
        return self.y_px is not None

    def fiducial(self, detections: Sequence[MarkerDetection]) -> MarkerDetection | None:
        """The fiducial among ``detections`` if it is fully visible, else None."""
        for d in detections:
            if d.marker_id == self.fiducial_id and d.fully_visible:
                return d
        return None

    def observe(self, detections: Sequence[MarkerDetection]) -> EndEffectorReading:
        """One frame's markers (:attr:`PerceptionResult.detections`): measure, or check, y_ξ."""
        if self.fiducial_id < 0:
            return EndEffectorReading("given", self.y_px)
        det = self.fiducial(detections)
        if det is None:
            return EndEffectorReading("unseen", self.y_px, len(self._seen))
        seen = np.asarray(det.centre, dtype=float)
        if self.y_px is None:
            self._seen.append(seen)
            n = len(self._seen)
            if n < self.frames:
                return EndEffectorReading("measuring", None, n, seen_px=seen)
            pts = np.array(self._seen)
            median = np.median(pts, axis=0)
            spread = float(np.max(np.linalg.norm(pts - median, axis=1)))
            if spread > self.tolerance_px:
                self._seen.clear()  # start again: a fault is reported, nothing is accepted
                return EndEffectorReading("spread", None, n, spread_px=spread, seen_px=seen)
            self.y_px, self.spread_px = median, spread
            return EndEffectorReading("measured", median, n, spread_px=spread, seen_px=seen)
        offset = float(np.linalg.norm(seen - self.y_px))
        status: Status = "slipped" if offset > self.tolerance_px else "ok"
        return EndEffectorReading(status, self.y_px, len(self._seen), self.spread_px, offset, seen)


@dataclass(frozen=True)
class SelfMask:
    """The gripper's silhouette in the image: pixels whose depth :meth:`apply` hides.

    Built from frames where the gripper is in view and nothing else is as near
    (:meth:`from_frames`): a pixel nearer than ``max_depth_m`` in any of them, grown by
    ``grow_px``.
    """

    mask: np.ndarray

    @staticmethod
    def from_frames(frames: Sequence[Frame], max_depth_m: float, grow_px: int = 4) -> SelfMask:
        """The pixels nearer than ``max_depth_m`` [m] in any of ``frames``, dilated by ``grow_px``."""
        if not frames:
            raise ValueError("a self mask needs at least one frame")
        near = np.zeros(np.asarray(frames[0].depth_m).shape, dtype=bool)
        for f in frames:
            with np.errstate(invalid="ignore"):
                near |= np.asarray(f.depth_m) < max_depth_m
        if grow_px > 0:
            kernel = np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8)
            near = cv2.dilate(near.view(np.uint8), kernel).astype(bool)
        near.flags.writeable = False
        return SelfMask(near)

    @property
    def pixels(self) -> int:
        """How many pixels the gripper covers."""
        return int(np.count_nonzero(self.mask))

    def apply(self, frame: Frame) -> Frame:
        """``frame`` with the depth of the gripper's pixels invalid (NaN); the colour unchanged."""
        depth = np.array(frame.depth_m, dtype=np.float32, copy=True)
        if depth.shape != self.mask.shape:
            raise ValueError(f"self mask {self.mask.shape} does not fit a depth image {depth.shape}")
        depth[self.mask] = np.nan
        depth.flags.writeable = False
        return dataclasses.replace(frame, depth_m=depth)


def measure_end_effector(
    frames: Iterable[Frame], fiducial_id: int, n_frames: int, tolerance_px: float, *,
    max_frames: int | None = None,
) -> tuple[EndEffectorReading, int]:
    """y_ξ from a stream of frames (full-resolution detection): the reading and the frames read.

    Reads until ``n_frames`` fully visible sightings were had or ``max_frames`` (default
    3 x ``n_frames``) frames were read. The reading's status is ``measured``, ``spread``
    (a fault: the sightings disagree) or ``unseen``/``measuring`` (too few sightings).
    """
    if fiducial_id < 0:
        raise ValueError("measuring y_xi needs a fiducial id (camera.end_effector_fiducial_id)")
    ee = EndEffectorPixel(fiducial_id, n_frames, tolerance_px)
    limit = max_frames if max_frames is not None else 3 * n_frames
    reading = EndEffectorReading("unseen", None)
    read = 0
    for frame in frames:
        read += 1
        reading = ee.observe(detect_markers(frame, scale=1.0))
        if reading.status in ("measured", "spread") or read >= limit:
            break
    return reading, read
