"""Obstacle memory: boxes from sightings, narrowed by intersection, replaced when disjoint."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from sim.kinematic import Q_START
from vscbf_service.config import load_config
from vscbf_service.control import camera_model as cm
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.control.memory import ObstacleMemory
from vscbf_service.errors import MeasurementError

BOX = ((0.0, 0.1), (-0.3, -0.2), (0.05, 0.15))


def test_first_sighting_is_remembered_with_an_event():
    mem = ObstacleMemory()
    event = mem.sight("o", BOX, 0.03, 1.0)
    assert event is not None and event.kind == "remembered" and event.name == "o"
    r = mem.get("o")
    np.testing.assert_array_equal(r.lo, [0.0, -0.3, 0.05])
    np.testing.assert_array_equal(r.hi, [0.1, -0.2, 0.15])
    assert r.sightings == 1 and r.radius_m == 0.03


def test_later_sightings_narrow_the_box_and_it_stays_out_of_view():
    mem = ObstacleMemory()
    mem.sight("o", BOX, 0.03, 1.0)
    assert mem.sight("o", ((0.05, 0.2), (-0.35, -0.25), (0.0, 0.1)), 0.02, 2.0) is None
    r = mem.get("o")
    np.testing.assert_array_equal(r.lo, [0.05, -0.3, 0.05])
    np.testing.assert_array_equal(r.hi, [0.1, -0.25, 0.1])
    assert r.sightings == 2 and r.radius_m == 0.02 and r.last_seen_s == 2.0
    # not sighted for a while: nothing is forgotten
    (obstacle,) = mem.obstacles()
    assert obstacle.name == "o" and obstacle.kind == "box" and obstacle.inflate_m == 0.02
    np.testing.assert_allclose(obstacle.xyz, [0.075, -0.275, 0.075])
    np.testing.assert_allclose(obstacle.size, [0.025, 0.025, 0.025])


def test_a_disjoint_sighting_replaces_the_box_and_says_the_obstacle_moved():
    mem = ObstacleMemory()
    mem.sight("o", BOX, 0.03, 1.0)
    mem.sight("o", BOX, 0.03, 1.5)
    moved = ((0.3, 0.4), (-0.3, -0.2), (0.05, 0.15))
    event = mem.sight("o", moved, 0.04, 2.0)
    assert event is not None and event.kind == "moved"
    assert "disjoint in x" in event.message and "replaced" in event.message
    r = mem.get("o")
    np.testing.assert_array_equal(r.lo, [0.3, -0.3, 0.05])
    assert r.sightings == 1 and r.radius_m == 0.04


def test_clear_forgets_one_or_all_with_events():
    mem = ObstacleMemory()
    mem.sight("a", BOX, 0.0, 0.0)
    mem.sight("b", BOX, 0.0, 0.0)
    (event,) = mem.clear(3.0, "a")
    assert event.kind == "cleared" and "a" not in mem and "b" in mem
    assert mem.clear(3.0, "nobody") == []
    assert [e.name for e in mem.clear(4.0)] == ["b"]
    assert len(mem) == 0 and mem.obstacles() == ()


@pytest.mark.parametrize(("box", "radius"), [
    (((0.0, 0.1), (0.0, 0.1)), 0.0),
    (((0.1, 0.0), (0.0, 0.1), (0.0, 0.1)), 0.0),
    (((0.0, np.nan), (0.0, 0.1), (0.0, 0.1)), 0.0),
    (BOX, -0.01),
])
def test_malformed_sightings_are_refused_and_change_nothing(box, radius):
    mem = ObstacleMemory()
    mem.sight("o", BOX, 0.03, 1.0)
    with pytest.raises(MeasurementError):
        mem.sight("o", box, radius, 2.0)
    r = mem.get("o")
    assert r.sightings == 1 and r.last_seen_s == 1.0


def test_sighting_boxes_of_a_fixed_point_hold_it_and_narrow_from_new_poses():
    """The boxes sighting_point_box gives hold the true point for a camera in the bounds."""
    cfg = load_config()
    bounds = cfg.camera.bounds
    kin = UR3Kinematics()
    rng = np.random.default_rng(4)
    # a true camera inside Assumption 1's box, unknown to the memory
    pick = lambda iv: float(rng.uniform(iv[0], iv[1]))  # noqa: E731
    truth = cm.CameraTruth(pick(bounds.fx_px), pick(bounds.fy_px), pick(bounds.cx_px), pick(bounds.cy_px),
                           np.array([pick(b) for b in bounds.mount_xyz_m]),
                           np.array([pick(b) for b in bounds.mount_rpy_rad]))
    flange = kin.state(Q_START)
    R_c, t_c = truth.extrinsic
    # the point 0.3 m along the true optical axis
    p_cam0 = np.array([0.02, 0.01, 0.3])
    point = flange.R @ (R_c.T @ (p_cam0 - t_c)) + flange.xi
    mem = ObstacleMemory()
    widths = []
    for k in range(6):
        q = Q_START + 0.08 * rng.normal(size=6) * (k > 0)
        fl = kin.state(q)
        p_cam = R_c @ (fl.R.T @ (point - fl.xi)) + t_c
        assert p_cam[2] > 0.1
        y = (truth.K @ p_cam)[:2] / p_cam[2]
        box = cm.sighting_point_box(bounds, fl, y, float(p_cam[2]), pixel_tol_px=0.5, depth_tol_m=0.002,
                                    depth_tol_rel=0.01)
        event = mem.sight("o", box, 0.02, float(k))
        assert event is None or event.kind == "remembered"  # never "moved": the point is fixed
        r = mem.get("o")
        assert (r.lo <= point).all() and (point <= r.hi).all()
        widths.append(float(np.prod(r.width_m)))
    assert all(b <= a for a, b in itertools.pairwise(widths))  # never grows
    assert widths[-1] < 0.95 * widths[0]  # and new poses narrow it (measured: to 86 % here)


def test_the_core_remembers_sighted_obstacles_and_keeps_their_rows_out_of_view():
    import dataclasses

    from sim.kinematic import PointObstacle, default_scenario, measure
    from vscbf_service.control.core import ControlCore

    base = load_config()
    cfg = dataclasses.replace(base, workspace=dataclasses.replace(base.workspace, remember_obstacles=True))
    core = ControlCore(cfg)
    sc = default_scenario(cfg, 0, with_obstacles=False)
    # two obstacles in view at the start, 0.25 m and 0.3 m in front of the (true) camera
    flange = core.kin.state(sc.q0)
    R_c, t_c = sc.camera.extrinsic
    points = []
    for pixel, depth in (((250.0, 300.0), 0.25), ((420.0, 200.0), 0.3)):
        ray = np.linalg.solve(sc.camera.K, np.array([*pixel, 1.0])) * depth
        points.append(flange.R @ (R_c.T @ (ray - t_c)) + flange.xi)
    sc = dataclasses.replace(sc, obstacles=tuple(PointObstacle(f"obstacle_{i}", p, 50.0)
                                                 for i, p in enumerate(points)))
    target, obstacles, _, _ = measure(sc, core.kin, sc.q0, core.image_size_px)
    assert obstacles
    step = core.step(sc.q0, 1 / 30, target, obstacles)
    assert step.ok
    assert sorted(e.name for e in step.memory_events if e.kind == "remembered") == sorted(obstacles)
    for ob in sc.obstacles:
        if ob.name in obstacles:  # the true point is in its remembered box
            r = core.memory.get(ob.name)
            assert (r.lo <= ob.point_m).all() and (ob.point_m <= r.hi).all()
            assert r.lo[2] == cfg.workspace.point_box_m[2][0]  # the body reaches the floor
            assert r.radius_m > 0
    # out of view: still remembered, and the h_geo rows see them
    step = core.step(sc.q0, 1 / 30, target, {})
    assert step.memory_events == ()
    assert len(core.memory) == len(obstacles)
    assert {o.name for o in core.memory.obstacles()} == set(obstacles)
    # cleared: gone
    assert len(core.clear_memory()) == len(obstacles) and len(core.memory) == 0
    # off (the default): nothing is remembered
    plain = ControlCore(base)
    plain.step(sc.q0, 1 / 30, target, obstacles)
    assert len(plain.memory) == 0


def test_the_radius_bound_holds_for_every_focal_length_in_the_bounds():
    from vscbf_service.control.cbf import ObstacleMeasurement
    from vscbf_service.control.core import ControlCore

    cfg = load_config()
    core = ControlCore(cfg)
    meas = ObstacleMeasurement(np.array([300.0, 200.0]), 40.0, 0.3, 0.3)
    bound = core.obstacle_radius_m(meas)
    for f in (cfg.camera.bounds.fx_px[0], cfg.camera.bounds.fy_px[0], 615.0):
        assert 40.0 * 0.3 / f <= bound
