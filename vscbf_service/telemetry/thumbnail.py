"""Camera thumbnails with overlays for the telemetry's image stream, drawn off the control path.

:class:`ImageWorker` draws on a frame what the loop saw (the markers, the tracked point y,
its desired pixel y_d, the obstacle discs the filter uses, the end-effector pixel y_ξ),
encodes a JPEG and publishes it, in a thread of its own, with at most one image pending.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np

from vscbf_service.frame import Frame
from vscbf_service.perception import PerceptionResult
from vscbf_service.telemetry.publisher import TelemetryPublisher

log = logging.getLogger("vscbf.thumbnail")


def jpeg_thumbnail(image: np.ndarray, *, width_px: int = 320, quality: int = 70) -> bytes:
    """``image`` (H x W x 3 BGR or H x W grey, uint8) as a JPEG at most ``width_px`` wide [px].

    For the image stream: draw the overlays on the full frame, then call this only when
    :meth:`TelemetryPublisher.image_due` says so (encoding costs milliseconds).
    """
    import cv2

    if image.ndim not in (2, 3) or image.dtype != np.uint8:
        raise ValueError(f"expected an H x W (x 3) uint8 image, got {image.dtype} {image.shape}")
    h, w = image.shape[:2]
    if w > width_px:
        image = cv2.resize(image, (width_px, max(1, round(h * width_px / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise ValueError("JPEG encoding failed")
    return bytes(buf.tobytes())


class ImageWorker:
    """Draws the overlays and encodes the JPEG thumbnail in a thread (one pending image at most)."""

    def __init__(self, publisher: TelemetryPublisher, end_effector_px: tuple[float, ...]):
        self.publisher = publisher
        self.end_effector_px = end_effector_px
        self._cv = threading.Condition()
        self._pending: tuple[Any, ...] | None = None
        self._closed = False
        self._warned = False
        self._thread = threading.Thread(target=self._run, name="thumbnail", daemon=True)
        self._thread.start()

    def offer(self, frame: Frame, result: PerceptionResult, y: np.ndarray | None, y_d: np.ndarray | None,
              obstacles: dict[str, Any], t_s: float) -> None:
        """Hand over one frame's overlay data (replaces a pending one)."""
        with self._cv:
            self._pending = (frame, result, y, y_d, obstacles, t_s)
            self._cv.notify()

    def close(self) -> None:
        """Stop the thread."""
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(2.0)

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._pending is not None or self._closed)
                if self._closed:
                    return
                item, self._pending = self._pending, None
            assert item is not None
            try:
                jpeg, w, h = self._draw(*item)
                self.publisher.publish_image(jpeg, t_s=item[5], width_px=w, height_px=h)
            except Exception as error:  # never let a drawing error matter, but say so once
                if not self._warned:
                    self._warned = True
                    log.warning("thumbnail failed (further failures not logged): %s", error, exc_info=True)

    def _draw(self, frame: Frame, result: PerceptionResult, y: np.ndarray | None, y_d: np.ndarray | None,
              obstacles: dict[str, Any], t_s: float) -> tuple[bytes, int, int]:
        import cv2

        img = cv2.cvtColor(np.asarray(frame.color), cv2.COLOR_RGB2BGR)
        def px(v: Any) -> tuple[int, int]:
            return (round(float(v[0])), round(float(v[1])))

        for det in result.detections:
            cv2.polylines(img, [np.round(det.corners).astype(np.int32)], True, (0, 200, 255), 2)
        for name, obs in obstacles.items():  # ObstacleMeasurement: the disc the filter uses
            c = px(obs.center_px)
            cv2.circle(img, c, max(1, round(float(obs.radius_px))), (0, 0, 255), 2)
            cv2.putText(img, name, (c[0] + 4, c[1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 255), 1)
        cv2.drawMarker(img, px(self.end_effector_px), (255, 0, 255), cv2.MARKER_TILTED_CROSS, 16, 2)
        if y_d is not None:
            cv2.drawMarker(img, px(y_d), (0, 255, 0), cv2.MARKER_CROSS, 20, 2)
        if y is not None:
            cv2.circle(img, px(y), 5, (255, 200, 0), -1)
        return jpeg_thumbnail(img), img.shape[1], img.shape[0]
