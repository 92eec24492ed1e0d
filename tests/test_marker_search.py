"""The background marker search: periodic whole-frame searches off the control path.

Synthetic frames (tests/test_perception.py's ``synthetic``): markers at known places.
The tests wait for the worker (:meth:`BackgroundMarkerSearch.idle`) where they judge
what it found, so that they do not depend on how fast it runs.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest
from test_perception import square_centre, synthetic

import vscbf_service.perception.marker_search as marker_search_module
import vscbf_service.perception.markers as markers_module
import vscbf_service.perception.pipeline as perception_module
from vscbf_service.perception import Outcome, Perception, PerceptionConfig
from vscbf_service.perception.marker_search import BackgroundMarkerSearch


def _loop_searches(monkeypatch):
    """The whole-frame searches (:func:`detect_markers`) made by this (the loop's) thread."""
    calls = []
    real = perception_module.detect_markers
    me = threading.current_thread()

    def spy(*args, **kwargs):
        if threading.current_thread() is me:
            calls.append(args[2] if len(args) > 2 else kwargs.get("scale"))
        return real(*args, **kwargs)

    monkeypatch.setattr(perception_module, "detect_markers", spy)
    return calls


def _step(perception, searcher, frame):
    """One loop cycle: perception, then (its command sent) the frame offered; the worker done."""
    result = perception(frame)
    searcher.offer(frame, perception.tracked)
    assert searcher.idle(5.0), "the background search did not finish"
    return result


@pytest.mark.parametrize("search_every", [1, 3, 5])
def test_a_marker_that_enters_is_found_by_the_background_search_without_a_whole_frame_search_in_the_loop(
    monkeypatch, search_every
):
    calls = _loop_searches(monkeypatch)
    cfg = PerceptionConfig(full_detection_every=0, search_every=search_every)
    with BackgroundMarkerSearch(cfg) as searcher:
        perception = Perception(0, 1, (2,), cfg, searcher=searcher)
        for k in range(2):  # the target tracked, nothing else in view
            assert _step(perception, searcher, synthetic({0: (100 + k, 100)})).target.outcome is Outcome.OK
        assert len(calls) == 1  # only the first frame (nothing tracked yet) was searched in the loop
        found_at = None
        for k in range(2, 2 + search_every + 2):
            result = _step(perception, searcher, synthetic({0: (100 + k, 100), 2: (400, 250)}))
            if result.obstacles[0].outcome is not Outcome.LOST:
                found_at = k
                break
        assert found_at is not None, "the obstacle that entered was never found"
        # searched with the first due frame it is in, taken by the next frame
        first_due = next(k for k in range(2, 2 + search_every) if k % search_every == 0)
        assert found_at == first_due + 1
        assert result.obstacles[0].outcome is Outcome.OK
        assert np.linalg.norm(result.obstacles[0].detection.centre - square_centre(400, 250)) < 0.3
        assert len(calls) == 1, "the loop searched the whole frame although every tracked marker was found"
        assert searcher.searches >= 1 and searcher.error == ""


def test_with_nothing_tracked_the_loop_does_not_search_and_a_marker_that_comes_is_found_in_the_background(
    monkeypatch,
):
    calls = _loop_searches(monkeypatch)
    cfg = PerceptionConfig(full_detection_every=0, search_every=3)
    with BackgroundMarkerSearch(cfg) as searcher:
        perception = Perception(0, 1, (2,), cfg, searcher=searcher)
        for _ in range(4):  # nothing in view (near the object, say)
            assert _step(perception, searcher, synthetic({})).target.outcome is Outcome.LOST
        assert len(calls) == 1  # the first frame only
        results = [_step(perception, searcher, synthetic({0: (100 + k, 100)})) for k in range(4)]
        outcomes = [r.target.outcome for r in results]
        # frame 4 is not due (k % 3), frame 6 is: its search reaches frame 7
        assert outcomes == [Outcome.LOST, Outcome.LOST, Outcome.LOST, Outcome.OK], outcomes
        assert len(calls) == 1


def test_a_marker_that_jumps_or_leaves_is_still_handled_in_the_same_frame(monkeypatch):
    calls = _loop_searches(monkeypatch)
    cfg = PerceptionConfig(full_detection_every=0, search_every=100)
    with BackgroundMarkerSearch(cfg) as searcher:
        perception = Perception(0, 1, (2,), cfg, searcher=searcher)
        assert _step(perception, searcher, synthetic({0: (100, 100), 2: (400, 250)})).obstacles[0].outcome \
            is Outcome.OK
        far = _step(perception, searcher, synthetic({0: (150, 350), 2: (401, 250)}))  # out of its region
        assert far.target.outcome is Outcome.OK and len(calls) == 2  # searched whole, in this frame
        assert np.linalg.norm(far.target.observation.y_px - square_centre(150, 350)) < 0.3
        gone = _step(perception, searcher, synthetic({0: (151, 350)}))  # the obstacle left
        assert gone.obstacles[0].outcome is Outcome.LOST and gone.target.outcome is Outcome.OK
        assert len(calls) == 3


def test_full_resolution_and_scaled_searches_follow_the_configured_periods():
    cfg = PerceptionConfig(full_detection_every=4, search_every=3)
    frame = synthetic({0: (100, 100)})
    with BackgroundMarkerSearch(cfg) as searcher:
        due, scales = [], []
        for k in range(13):
            if searcher.offer(frame, ()):
                due.append(k)
                assert searcher.idle(5.0)
                result = searcher.take()
                assert result is not None and [d.marker_id for d in result.detections] == [0]
                scales.append(result.scale)
    assert due == [0, 3, 4, 6, 8, 9, 12]
    assert scales == [1.0, 0.5, 1.0, 0.5, 1.0, 0.5, 1.0]


def test_the_newest_due_frame_wins_while_the_worker_is_busy(monkeypatch):
    gate = threading.Event()
    real = marker_search_module.detect_markers
    searched = []

    def slow(frame, *args, **kwargs):
        gate.wait(5.0)
        searched.append(frame.frame_number)
        return real(frame, *args, **kwargs)

    monkeypatch.setattr(marker_search_module, "detect_markers", slow)
    cfg = PerceptionConfig(full_detection_every=0, search_every=1)
    frames = [synthetic({0: (100 + k, 100)}) for k in range(5)]
    frames = [dataclasses.replace(f, frame_number=k) for k, f in enumerate(frames)]
    with BackgroundMarkerSearch(cfg) as searcher:
        searcher.offer(frames[0], ())
        deadline = time.monotonic() + 5.0
        while searcher._job is not None and time.monotonic() < deadline:  # the worker took frame 0
            time.sleep(0.001)
        for f in frames[1:]:
            searcher.offer(f, ())
        gate.set()
        assert searcher.idle(5.0)
        result = searcher.take()
    assert searched == [0, 4], searched
    assert searcher.superseded == 3 and searcher.unused == 1
    assert result is not None and result.frame_number == 4


def test_a_waiting_full_resolution_search_is_not_replaced_by_a_scaled_one(monkeypatch):
    gate = threading.Event()
    real = marker_search_module.detect_markers
    scales = []

    def slow(frame, border, scale, hints):
        gate.wait(5.0)
        scales.append(scale)
        return real(frame, border, scale, hints)

    monkeypatch.setattr(marker_search_module, "detect_markers", slow)
    cfg = PerceptionConfig(full_detection_every=2, search_every=1)
    frame = synthetic({0: (100, 100)})
    with BackgroundMarkerSearch(cfg) as searcher:
        searcher.offer(frame, ())  # k = 0, full: taken by the worker
        deadline = time.monotonic() + 5.0
        while searcher._job is not None and time.monotonic() < deadline:
            time.sleep(0.001)
        searcher.offer(frame, ())  # k = 1, scaled: waits
        searcher.offer(frame, ())  # k = 2, full: replaces it
        searcher.offer(frame, ())  # k = 3, scaled: does not replace the waiting full one
        gate.set()
        assert searcher.idle(5.0)
    assert scales == [1.0, 1.0]


def test_a_search_that_raises_is_reported_and_the_next_one_runs(monkeypatch):
    real = marker_search_module.detect_markers
    failures = [RuntimeError("OpenCV error")]

    def flaky(*args, **kwargs):
        if failures:
            raise failures.pop()
        return real(*args, **kwargs)

    monkeypatch.setattr(marker_search_module, "detect_markers", flaky)
    cfg = PerceptionConfig(full_detection_every=0, search_every=1)
    frame = synthetic({0: (100, 100)})
    with BackgroundMarkerSearch(cfg) as searcher:
        searcher.offer(frame, ())
        assert searcher.idle(5.0)
        assert "OpenCV error" in searcher.error and searcher.take() is None
        searcher.offer(frame, ())
        assert searcher.idle(5.0)
        assert searcher.error == "" and searcher.take() is not None


def test_reset_forgets_a_finished_search():
    cfg = PerceptionConfig(full_detection_every=0, search_every=1)
    with BackgroundMarkerSearch(cfg) as searcher:
        perception = Perception(0, 1, (2,), cfg, searcher=searcher)
        searcher.offer(synthetic({0: (100, 100), 2: (400, 250)}), ())
        assert searcher.idle(5.0)
        perception.reset()
        assert searcher.take() is None


def test_a_search_under_way_when_cleared_is_not_delivered(monkeypatch):
    gate = threading.Event()
    real = marker_search_module.detect_markers

    def slow(*args, **kwargs):
        gate.wait(5.0)
        return real(*args, **kwargs)

    monkeypatch.setattr(marker_search_module, "detect_markers", slow)
    cfg = PerceptionConfig(full_detection_every=0, search_every=1)
    with BackgroundMarkerSearch(cfg) as searcher:
        searcher.offer(synthetic({0: (100, 100)}), ())
        deadline = time.monotonic() + 5.0
        while searcher._job is not None and time.monotonic() < deadline:  # under way
            time.sleep(0.001)
        searcher.clear()  # an unrelated frame sequence follows
        gate.set()
        assert searcher.idle(5.0)
        assert searcher.take() is None and searcher.searches == 0


def test_close_stops_the_worker_and_later_offers_are_refused():
    searcher = BackgroundMarkerSearch().start()
    searcher.close()
    assert not searcher._thread.is_alive()
    assert searcher.offer(synthetic({0: (100, 100)}), ()) is False


def test_each_thread_has_its_own_opencv_detectors():
    here = markers_module._detector("full")
    assert markers_module._detector("full") is here
    there = []
    t = threading.Thread(target=lambda: there.append(markers_module._detector("full")))
    t.start()
    t.join()
    assert there and there[0] is not here
