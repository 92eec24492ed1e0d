"""h_geo rows: d(q) − geometry_margin_m in the safety filter's QP, through ControlCore."""

from __future__ import annotations

import numpy as np
import pytest

from sim.kinematic import Q_START
from vscbf_service.config import config_from_mapping
from vscbf_service.control.core import ControlCore
from vscbf_service.control.distances import Obstacle
from vscbf_service.control.safety_filter import GeometryRow

DT = 1 / 30
MARGIN = 0.01


def _core(**filter_overrides):
    table = {"name": "block", "shape": "box", "size_m": [0.3, 0.3, 0.1], "xyz_m": [0.0, 0.0, 0.0]}
    cfg = config_from_mapping(
        {
            "filter": {"geometry_margin_m": MARGIN, **filter_overrides},
            "workcell": {"obstacles": [table]},
        }
    )
    return ControlCore(cfg)


def _placed_under_the_gripper(core, q, gap_m):
    """Move the workcell block right under the robot's lowest shape at ``q``, ``gap_m`` below it."""
    poses = core.distances.shape_poses(q)
    lowest = min(
        range(len(poses)), key=lambda i: poses[i].translation[2] - core.robot_shapes[i].bounding_radius_m
    )
    floor = Obstacle("probe", "plane", (), (0.0, 0.0, -10.0))
    (d_floor,) = [
        p for p in core.distances.distances(q, [floor]) if p.shape == core.robot_shapes[lowest].name
    ]
    bottom_z = d_floor.point_robot[2]
    xy = d_floor.point_robot[:2]
    block = Obstacle(
        "block", "box", (0.15, 0.15, 0.05), (float(xy[0]), float(xy[1]), bottom_z - gap_m - 0.05)
    )
    core.workcell = (block,)
    return block


def _closest(core, q):
    return min(p.distance_m for p in core.distances.distances(q, core.workcell))


def _down_command(core, q, speed_m_s=0.08):
    """Joint rates that move the flange straight down (damped least squares)."""
    st = core.kin.state(q)
    Jv = st.R @ st.J_v
    return Jv.T @ np.linalg.solve(Jv @ Jv.T + 1e-4 * np.eye(3), np.array([0.0, 0.0, -speed_m_s]))


def test_row_derivative_matches_finite_differences_of_coals_distance():
    core = _core()
    # a generic pose: no robot face parallel to the block's (where d has a kink; see the README)
    q = Q_START + np.array([0.05, -0.04, 0.06, 0.09, -0.07, 0.3])
    _placed_under_the_gripper(core, q, 0.04)
    rows = core.geometry_rows(q)
    assert len(rows) >= 3
    u = np.random.default_rng(3).normal(size=6)
    eps = 1e-5
    plus = {r.name: r.distance_m for r in core.geometry_rows(q + eps * u)}
    minus = {r.name: r.distance_m for r in core.geometry_rows(q - eps * u)}
    for r in rows:
        fd = (plus[r.name] - minus[r.name]) / (2 * eps)
        assert r.gradient @ u == pytest.approx(fd, rel=1e-4, abs=1e-5), r.name
    # the filter's h_geo is the distance less the margin
    h_geo, lin = core.filter.geometry_data(rows)
    np.testing.assert_allclose(h_geo, [r.distance_m - MARGIN for r in rows])
    np.testing.assert_allclose(lin, [r.gradient for r in rows])


def _approach(core, q0, judge, seconds=3.0):
    q = q0.copy()
    closest = np.inf
    for _ in range(int(seconds / DT)):
        step = core.step(q, DT, None, {}, u_reference=_down_command(core, q))
        assert step.ok, step.reason
        q = q + DT * step.u
        closest = min(closest, _closest(judge, q))
    return closest, step


def test_filter_keeps_the_margin_on_an_approach_that_collides_unfiltered():
    q0 = Q_START.copy()
    safe = _core()
    _placed_under_the_gripper(safe, q0, 0.06)
    closest, last = _approach(safe, q0, safe)
    assert closest >= MARGIN - 1e-4
    assert closest <= MARGIN + 0.01  # it did come close: the rows bound the motion, not a stop
    assert any(c.active for c in last.geometry)
    # without the rows the same command drives the gripper into the block
    bare = _core(geometry=False)
    assert bare.distances is None
    closest_bare, last_bare = _approach(bare, q0, safe)
    assert closest_bare < 0.0
    assert last_bare.geometry == ()


def test_inside_the_margin_the_row_asks_no_worse_than_now():
    q0 = Q_START.copy()
    core = _core()
    _placed_under_the_gripper(core, q0, 0.004)  # under the 10 mm margin
    d0 = _closest(core, q0)
    step = core.step(q0, DT, None, {}, u_reference=_down_command(core, q0))
    assert step.ok
    assert "h_geo < 0" in step.reason
    q1 = q0 + 1e-3 * step.u  # a short step along the command: first order
    assert _closest(core, q1) >= d0 - 1e-7


def test_too_many_pairs_fail_closed():
    core = _core(max_geometry_rows=2)
    _placed_under_the_gripper(core, Q_START, 0.02)
    step = core.step(Q_START, DT, None, {}, u_reference=_down_command(core, Q_START))
    assert not step.ok
    assert np.all(step.u == 0.0)
    assert "filter.max_geometry_rows" in step.reason


def test_bad_rows_and_geometry_errors_fail_closed():
    core = _core()
    u_nom = np.full(6, 0.1)
    P = np.zeros((13, 6))
    res = core.filter.solve(u_nom, P, [], [GeometryRow("x/y", float("nan"), np.zeros(6))])
    assert not res.ok and np.all(res.u == 0) and "x/y" in res.reason
    res = core.filter.solve(u_nom, P, [], [GeometryRow("x/y", 0.05, np.zeros(5))])
    assert not res.ok and np.all(res.u == 0)

    class Broken:
        def distances(self, *args, **kwargs):
            from vscbf_service.errors import KinematicsError

            raise KinematicsError("coal returned a non-finite distance")

    core.distances = Broken()
    step = core.step(Q_START, DT, None, {}, u_reference=np.full(6, 0.1))
    assert not step.ok and np.all(step.u == 0) and "robot geometry" in step.reason


def test_remembered_obstacles_get_rows_too():
    core = _core()
    core.workcell = ()
    q = Q_START.copy()
    assert core.geometry_rows(q) == []
    _, xi = core.kin.flange_pose(q)
    box = Obstacle.from_box(
        "seen_2", xi - [0.02, 0.02, 0.2], xi + np.array([0.02, 0.02, -0.15]), inflate_m=0.01
    )
    rows = core.geometry_rows(q, [box])
    assert rows and all(r.name.endswith("/seen_2") for r in rows)


def test_without_a_workcell_or_memory_the_qp_keeps_the_papers_size():
    from vscbf_service.config import load_config

    plain = ControlCore(load_config())
    cell = _core()
    assert plain.filter.g_max == 0 and cell.filter.g_max == cell.cfg.filter.max_geometry_rows
    assert cell.filter.nx == plain.filter.nx + cell.filter.g_max
    # boxes passed to such a core cannot get rows: it fails closed and says why
    _, xi = plain.kin.flange_pose(Q_START)
    box = Obstacle.from_box("b", xi - np.array([0.05, 0.05, 0.2]), xi - np.array([-0.05, -0.05, 0.12]))
    step = plain.step(Q_START, DT, None, {}, u_reference=np.full(6, 0.1), remembered=[box])
    assert not step.ok and np.all(step.u == 0) and "built without h_geo rows" in step.reason


def test_the_rows_and_the_clearance_are_in_the_state_message():
    from vscbf_service.telemetry.messages import STATE_FIELDS, state_message, strict_jsonable

    core = _core()
    _placed_under_the_gripper(core, Q_START, 0.03)
    step = core.step(Q_START, DT, None, {}, u_reference=np.zeros(6))
    msg = state_message(step, t_s=1.0, task_state="servo", q=Q_START, y=None, y_d=None, loop_latency_s=0.01)
    assert set(msg) == set(STATE_FIELDS)
    strict_jsonable(msg)
    assert len(msg["geometry"]) == len(step.geometry) >= 3
    closest = min(r.distance_m for r in core.geometry_rows(Q_START))
    assert msg["clearance_m"] == pytest.approx(closest)
    assert min(g["h_m"] for g in msg["geometry"]) == pytest.approx(closest - MARGIN)
    core.workcell = ()
    far = core.step(Q_START, DT, None, {}, u_reference=np.zeros(6))
    msg = state_message(far, t_s=1.0, task_state="servo", q=Q_START, y=None, y_d=None, loop_latency_s=0.01)
    assert msg["geometry"] == [] and msg["clearance_m"] is None
