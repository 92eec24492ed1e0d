"""The task sequencer: phases, transitions with causes, timeouts, and what each cycle asks for."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.kinematic import Q_START
from vscbf_service.config import load_config
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.perception import (
    MarkerDetection,
    Outcome,
    PerceptionResult,
    PointObservation,
    PointResult,
)
from vscbf_service.task.sequencer import FINAL_PHASES, PHASES, TaskSequencer

DT = 1.0 / 30.0


def make_cfg(**task):
    cfg = load_config()
    return dataclasses.replace(
        cfg,
        loop=dataclasses.replace(cfg.loop, excitation_s=0.5),
        task=dataclasses.replace(cfg.task, **task),
    )


def point(marker_id: int, y, depth: float = 0.3) -> PointResult:
    y = np.asarray(y, dtype=float)
    corners = y + np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0]])
    det = MarkerDetection(marker_id, corners, y, True)
    return PointResult(marker_id, Outcome.OK, det, PointObservation(marker_id, y, depth, 100))


def lost(marker_id: int) -> PointResult:
    return PointResult(marker_id, Outcome.LOST)


def result(target: PointResult, place: PointResult | None = None) -> PerceptionResult:
    return PerceptionResult(0, 0.0, target, place or lost(1), (), (), None)


@pytest.fixture(scope="module")
def kin():
    return UR3Kinematics()


def run(seq: TaskSequencer, res: PerceptionResult, cycles: int, t0: float = 0.0, q=Q_START):
    steps = []
    t = t0
    for _ in range(cycles):
        t += DT
        steps.append(seq.step(t, np.asarray(q, dtype=float), res, None))
        if seq.finished:
            break
    return steps, t


def test_excitation_asks_for_reference_velocities_then_moves_on_to_the_grasp_servo(kin):
    seq = TaskSequencer(make_cfg(), kin, (640, 480))
    steps, _ = run(seq, result(point(0, (300, 300))), 10)
    assert all(s.phase == "excite" and s.u_reference_rad_s is not None and s.y_d_px is None for s in steps)
    assert any(np.any(s.u_reference_rad_s) for s in steps)  # it moves
    steps, _ = run(seq, result(point(0, (300, 300))), 10, t0=10 * DT)
    assert seq.phase == "servo_grasp"
    events = seq.drain_events()
    assert [e.phase for e in events] == ["excite", "servo_grasp"]
    assert "excitation of 0.5 s done" in events[1].cause
    servo = [s for s in steps if s.phase == "servo_grasp"]
    assert servo and all(s.needs_target and s.y_d_px is not None for s in servo)
    np.testing.assert_allclose(servo[0].y_d_px, [461.0, 460.0])


def test_a_servo_phase_converges_only_after_holding_the_goal(kin):
    cfg = make_cfg(hold_s=0.2)
    seq = TaskSequencer(cfg, kin, (640, 480))
    run(seq, result(point(0, (300, 300))), 20)  # through the excitation
    assert seq.phase == "servo_grasp"
    seq.drain_events()
    # without a frame the feature point is the marker's centre: put it on y_d1
    at_goal = point(0, (461.0, 460.0))
    far = point(0, (420.0, 420.0))
    _, t = run(seq, result(far), 20, t0=1.0)
    assert seq.phase == "servo_grasp"
    _, t = run(seq, result(at_goal), 3, t0=t)  # 0.1 s < hold 0.2 s
    assert seq.phase == "servo_grasp"
    _, t = run(seq, result(at_goal), 10, t0=t)
    assert seq.phase == "approach"
    ev = seq.drain_events()[-1]
    assert ev.previous == "servo_grasp" and "for 0.2 s at y_d1" in ev.cause
    assert seq.servo_results["servo_grasp"][0] < cfg.task.goal_px


def test_a_target_out_of_sight_longer_than_the_timeout_fails_the_task(kin):
    seq = TaskSequencer(make_cfg(lost_timeout_s=0.3), kin, (640, 480))
    run(seq, result(point(0, (300, 300))), 20)
    steps, t = run(seq, result(lost(0)), 5, t0=1.0)
    assert seq.phase == "servo_grasp"
    assert all(s.target is None and s.needs_target for s in steps)  # no valid input: the service stops
    run(seq, result(lost(0)), 20, t0=t)
    assert seq.phase == "failed"
    assert "target out of sight for more than 0.3 s" in seq.failure
    assert seq.drain_events()[-1].kind == "failed"


def test_a_servo_that_does_not_converge_times_out(kin):
    seq = TaskSequencer(make_cfg(servo_timeout_s=0.5), kin, (640, 480))
    run(seq, result(point(0, (300, 300))), 20)
    run(seq, result(point(0, (300, 300))), 40, t0=1.0)
    assert seq.phase == "failed"
    assert "not converged in 0.5 s" in seq.failure


def test_approach_grasp_lift_are_reference_motions_with_a_gripper_action(kin):
    cfg = make_cfg(hold_s=0.0, move_timeout_s=0.3)
    seq = TaskSequencer(cfg, kin, (640, 480))
    steps, t = run(seq, result(point(0, (461.0, 460.0))), 17)  # converged at once (hold 0 s)
    assert seq.phase == "approach"
    steps, t = run(seq, result(point(0, (461.0, 460.0))), 3, t0=t)
    assert seq.phase == "approach"
    assert all(s.u_reference_rad_s is not None and s.y_d_px is None for s in steps)
    assert np.any(steps[0].u_reference_rad_s)  # heading for the object
    # the joints do not move in this test: the move times out
    run(seq, result(point(0, (461.0, 460.0))), 30, t0=t)
    assert seq.phase == "failed" and "approach: did not arrive within 0.3 s" in seq.failure


def test_the_gripper_phase_holds_still_and_closes(kin):
    seq = TaskSequencer(make_cfg(gripper_s=0.2), kin, (640, 480))
    seq._go("grasp", "test", 0.0)
    steps, _ = run(seq, result(lost(0)), 3)
    assert all(s.gripper is True and not np.any(s.u_reference_rad_s) for s in steps)
    run(seq, result(lost(0)), 10, t0=0.1)
    assert seq.phase == "lift"


def test_after_the_lift_the_place_marker_is_tracked_excited_then_servoed(kin):
    seq = TaskSequencer(make_cfg(place_excitation_s=0.3), kin, (640, 480))
    seq._go("lift", "test", 0.0)
    seq._move = None
    # a lift that has arrived already: goal = where the flange is
    seq.settings = dataclasses.replace(seq.settings, lift_m=0.0)
    place = result(lost(0), point(1, (359.0, 258.0)))
    steps, t = run(seq, place, 2)
    assert seq.phase == "excite_place"
    assert any(s.reset_target for s in steps)
    assert seq.features.which == "place"
    s = steps[-1]
    assert s.y_d_px is None and s.u_reference_rad_s is not None  # excitation motions
    np.testing.assert_allclose(s.target.y_px, [359.0, 258.0])  # with the place marker measured
    steps, _ = run(seq, place, 12, t0=t)
    assert seq.phase == "servo_place"
    np.testing.assert_allclose(steps[-1].y_d_px, [359.0, 258.0])
    assert "excitation of 0.3 s done" in seq.drain_events()[-1].cause


def test_the_first_excitation_measures_the_target_along(kin):
    seq = TaskSequencer(make_cfg(), kin, (640, 480))
    steps, _ = run(seq, result(point(0, (300.0, 300.0))), 3)
    assert all(s.target is not None and not s.needs_target for s in steps)


def test_failing_from_outside_ends_the_task_once(kin):
    seq = TaskSequencer(make_cfg(), kin, (640, 480))
    seq.fail("protective stop", 1.0)
    seq.fail("something else", 2.0)
    assert seq.phase == "failed" and seq.failure == "protective stop" and seq.finished
    assert [e.kind for e in seq.drain_events()] == ["failed"]
    assert set(FINAL_PHASES) <= {*PHASES, "failed", "stopped"}
    seq = TaskSequencer(make_cfg(), kin, (640, 480))
    seq.stop("stop command", 1.0)
    assert seq.phase == "stopped" and seq.finished and seq.drain_events()[-1].kind == "stopped"
