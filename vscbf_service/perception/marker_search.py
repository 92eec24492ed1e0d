"""Whole-frame marker searches on a worker thread, off the control path.

:class:`Perception` tracks the markers it has seen in regions of interest around their
previous places (:func:`perception.detect_in_regions`) and searches the whole frame
only to find markers that enter the view: every ``search_every`` frames at the
detection scale, and every ``full_detection_every`` frames at full resolution (for
markers too small for the scaled detection). Inline, those searches are part of the
frame's perception, so they lengthen the frames they fall on (the latency's tail).

:class:`BackgroundMarkerSearch` runs them on its own thread instead. The service offers
it each frame *after* the frame's command has been sent (:meth:`offer`); it searches
the due ones, newest first, and :class:`Perception` takes a finished search at the
start of a later frame (:meth:`take`): the markers it found that are not tracked yet
join the tracked ones, to be detected in their regions of interest in that frame.

What stays on the control path, so that nothing is reported later than inline:

- a tracked marker not found in its region (it moved far, left the view, is occluded)
  still makes that frame search the whole frame at once, and a marker gone from it is
  LOST in that frame;
- the first frame (after :meth:`Perception.reset`) is searched whole.

A marker that enters the view, with others tracked or none, is found by the worker:
one frame later than inline at most (the search of frame k reaches frame k + 1, or
k + 2 while the worker is busy), within ``search_every + 2`` frames of appearing.
(Inline, with nothing tracked, every frame is searched whole: scripted moves that see
no marker, near the object, cost a whole-frame search a frame.) OpenCV releases the GIL while it detects, so
the search runs on another core while the loop waits for the next frame.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from typing import NamedTuple

from vscbf_service.frame import Frame
from vscbf_service.perception import MarkerDetection, PerceptionConfig, detect_markers

log = logging.getLogger(__name__)


class SearchResult(NamedTuple):
    """A finished whole-frame search: the frame it searched and every marker found there."""

    frame_number: int
    scale: float
    detections: tuple[MarkerDetection, ...]


class BackgroundMarkerSearch:
    """The periodic whole-frame searches of :class:`Perception`, on a daemon thread.

    ``config`` gives the periods (``search_every``, ``full_detection_every``, counted in
    offered frames), the detection scale and the border rule. One search at a time; a
    due frame offered while the worker is busy replaces the one still waiting (the
    newest wins, :attr:`superseded` counts the others). Use as a context manager, or
    :meth:`start` and :meth:`close`.
    """

    def __init__(self, config: PerceptionConfig | None = None, name: str = "marker-search"):
        self.config = config or PerceptionConfig()
        self._cv = threading.Condition()
        self._job: tuple[Frame, tuple[MarkerDetection, ...], float] | None = None
        self._result: SearchResult | None = None
        self._offered = 0
        self._closed = False
        self._busy = False
        self._generation = 0  # bumped by clear(): a search under way then finds for nobody
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        #: searches finished, due frames superseded before the worker took them, and
        #: results replaced before :meth:`take` took them
        self.searches = 0
        self.superseded = 0
        self.unused = 0
        #: the last search's error (OpenCV raised), '' when none
        self.error = ""

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> BackgroundMarkerSearch:
        """Start the worker thread."""
        self._thread.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the worker (a search under way finishes first, within ``timeout_s``)."""
        with self._cv:
            self._closed = True
            self._job = None
            self._cv.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def __enter__(self) -> BackgroundMarkerSearch:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the loop's side

    def offer(self, frame: Frame, tracked: Sequence[MarkerDetection]) -> bool:
        """Offer the frame just processed (call after its command is sent); True when a search is due.

        ``tracked`` are the markers perception found in it: the scaled search looks for
        them again at full resolution where it misses them, as inline.
        """
        cfg = self.config
        k = self._offered
        self._offered += 1
        full = cfg.full_detection_every > 0 and k % cfg.full_detection_every == 0
        if not full and k % cfg.search_every:
            return False
        scale = 1.0 if full else cfg.detection_scale
        with self._cv:
            if self._closed:
                return False
            if self._job is not None:
                self.superseded += 1
                # a full-resolution search waiting is not replaced by a scaled one
                if self._job[2] >= 1.0 > scale:
                    return False
            self._job = (frame, tuple(tracked), scale)
            self._cv.notify_all()
        return True

    def take(self) -> SearchResult | None:
        """The newest finished search not taken yet, or None."""
        with self._cv:
            result, self._result = self._result, None
        return result

    def clear(self) -> None:
        """Forget the waiting frame and the finished search (an unrelated frame sequence follows)."""
        with self._cv:
            self._job = None
            self._result = None
            self._offered = 0
            self._generation += 1

    def idle(self, timeout_s: float) -> bool:
        """Wait until no search is waiting or under way (tests); True if so within ``timeout_s``."""
        with self._cv:
            return self._cv.wait_for(lambda: self._job is None and not self._busy, timeout_s)

    # ------------------------------------------------------------------ the worker

    def _run(self) -> None:
        cfg = self.config
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._job is not None or self._closed)
                if self._closed:
                    return
                assert self._job is not None
                (frame, tracked, scale), self._job = self._job, None
                self._busy = True
                generation = self._generation
            try:
                found = detect_markers(frame, cfg.border_px, scale, tracked)
            except Exception as error:  # reported; the loop's own searches go on
                self.error = f"{type(error).__name__}: {error}"
                log.warning("background marker search failed on frame %d: %s", frame.frame_number, self.error)
                found = None
            with self._cv:
                self._busy = False
                if found is not None and generation == self._generation:
                    if self._result is not None:
                        self.unused += 1
                    self._result = SearchResult(frame.frame_number, scale, tuple(found))
                    self.searches += 1
                    self.error = ""
                self._cv.notify_all()
