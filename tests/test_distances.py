"""coal distances from the robot's shapes to obstacles: analytic cases, witness points, gradients."""

from __future__ import annotations

import numpy as np
import pytest

from vscbf_service.control.distances import Obstacle, RobotDistances
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.control.robot_geometry import RobotShape, robot_shapes
from vscbf_service.errors import KinematicsError

Q0 = np.array([0.3, -1.4, 1.6, -1.8, -1.57, 0.2])
R_BALL = 0.03


@pytest.fixture(scope="module")
def kin():
    return UR3Kinematics()


@pytest.fixture(scope="module")
def ball(kin):
    """A sphere on the flange's origin: distances to it are analytic."""
    return RobotDistances([RobotShape("ball", "tool0", "sphere", (R_BALL,))], kin)


def _one(model, q, obstacle):
    (p,) = model.distances(q, [obstacle])
    return p


def test_sphere_to_sphere_plane_box_cylinder_are_analytic(kin, ball):
    _, c = kin.flange_pose(Q0)
    # sphere
    centre = c + np.array([0.1, -0.05, 0.02])
    p = _one(ball, Q0, Obstacle("s", "sphere", (0.04,), tuple(centre)))
    gap = np.linalg.norm(c - centre)
    assert p.distance_m == pytest.approx(gap - R_BALL - 0.04, abs=1e-9)
    n = (c - centre) / gap
    np.testing.assert_allclose(p.normal, n, atol=1e-7)
    np.testing.assert_allclose(p.point_robot, c - R_BALL * n, atol=1e-7)
    np.testing.assert_allclose(p.point_obstacle, centre + 0.04 * n, atol=1e-7)
    # plane (the table top at z = 0, solid below)
    p = _one(ball, Q0, Obstacle("table", "plane", ()))
    assert p.distance_m == pytest.approx(c[2] - R_BALL, abs=1e-9)
    np.testing.assert_allclose(p.normal, [0, 0, 1], atol=1e-9)
    # a tilted plane through a point: distance along its normal
    rpy = (0.3, -0.2, 0.0)
    from vscbf_service.control.camera_model import rpy_matrix

    nz = rpy_matrix(np.array(rpy))[:, 2]
    point = c - 0.2 * nz
    p = _one(ball, Q0, Obstacle("wall", "plane", (), tuple(point), rpy))
    assert p.distance_m == pytest.approx(0.2 - R_BALL, abs=1e-9)
    # axis-aligned box beside the ball, offset in x and z: the closest point is an edge
    lo, hi = c + np.array([0.05, -0.1, 0.04]), c + np.array([0.15, 0.1, 0.2])
    p = _one(ball, Q0, Obstacle.from_box("b", lo, hi))
    assert p.distance_m == pytest.approx(np.hypot(0.05, 0.04) - R_BALL, abs=1e-9)
    # the same box inflated by a radius: the distance drops by it, the witness moves out
    q = _one(ball, Q0, Obstacle.from_box("b", lo, hi, inflate_m=0.01))
    assert q.distance_m == pytest.approx(p.distance_m - 0.01, abs=1e-9)
    np.testing.assert_allclose(q.point_obstacle, p.point_obstacle + 0.01 * p.normal, atol=1e-9)
    # a vertical cylinder beside the ball (within its height): radial gap
    axis_xy = c[:2] + np.array([0.12, 0.05])
    p = _one(ball, Q0, Obstacle("post", "cylinder", (0.02, 0.5), (axis_xy[0], axis_xy[1], c[2])))
    assert p.distance_m == pytest.approx(np.hypot(0.12, 0.05) - 0.02 - R_BALL, abs=1e-9)


def test_penetration_is_negative(kin, ball):
    _, c = kin.flange_pose(Q0)
    p = _one(ball, Q0, Obstacle("s", "sphere", (0.05,), tuple(c + np.array([0.06, 0.0, 0.0]))))
    assert p.distance_m == pytest.approx(0.06 - 0.05 - R_BALL, abs=1e-6)
    assert p.distance_m < 0
    np.testing.assert_allclose(p.normal, [-1, 0, 0], atol=1e-6)


def _shapes():
    return robot_shapes((0.0, -0.07, 0.02), (0.0, 0.0, 0.0))


@pytest.mark.parametrize(
    "obstacle",
    [
        Obstacle("table", "box", (0.6, 0.45, 0.02), (0.0, -0.2, -0.02)),
        Obstacle("post", "cylinder", (0.03, 0.2), (-0.15, -0.3, 0.2)),
        Obstacle("ball", "sphere", (0.05,), (-0.1, -0.35, 0.25)),
        Obstacle("wall", "plane", (), (0.0, -0.5, 0.0), (1.2, 0.0, 0.0)),
        Obstacle.from_box("seen", (-0.2, -0.45, 0.05), (-0.1, -0.35, 0.12), inflate_m=0.02),
    ],
)
def test_gradient_matches_finite_differences_of_coals_distance(kin, obstacle):
    model = RobotDistances(_shapes(), kin)
    rng = np.random.default_rng(2)
    u = rng.normal(size=6)
    eps = 1e-5
    base = {p.name: p for p in model.distances(Q0, [obstacle])}
    plus = {p.name: p.distance_m for p in model.distances(Q0 + eps * u, [obstacle])}
    minus = {p.name: p.distance_m for p in model.distances(Q0 - eps * u, [obstacle])}
    assert len(base) == len(model.shapes)
    checked = 0
    for name, p in base.items():
        fd = (plus[name] - minus[name]) / (2 * eps)
        assert p.gradient @ u == pytest.approx(fd, rel=1e-4, abs=1e-5), name
        checked += abs(fd) > 1e-3
    assert checked >= 3  # the motion changes most distances


def test_activation_keeps_exactly_the_pairs_under_it(kin):
    model = RobotDistances(_shapes(), kin)
    obstacles = [
        Obstacle("table", "box", (0.6, 0.45, 0.02), (0.0, -0.2, -0.02)),
        Obstacle("ball", "sphere", (0.05,), (-0.1, -0.35, 0.25)),
        Obstacle("far", "sphere", (0.05,), (2.0, 2.0, 2.0)),
    ]
    every = model.distances(Q0, obstacles)
    assert len(every) == len(model.shapes) * len(obstacles)
    activation = float(np.median([p.distance_m for p in every]))
    near = model.distances(Q0, obstacles, activation)
    assert {p.name for p in near} == {p.name for p in every if p.distance_m < activation}
    assert 0 < len(near) < len(every)


def test_bad_obstacles_and_shapes_are_refused(kin):
    model = RobotDistances(_shapes(), kin)
    with pytest.raises(KinematicsError, match=r"'b'.*3 sizes"):
        Obstacle("b", "box", (0.1, 0.1))
    with pytest.raises(KinematicsError, match="unknown shape 'cone'"):
        Obstacle("c", "cone", (0.1,))  # type: ignore[arg-type]
    with pytest.raises(KinematicsError, match="lo <= hi"):
        Obstacle.from_box("x", (0, 0, 1), (1, 1, 0))
    with pytest.raises(KinematicsError, match="no frame 'nowhere'"):
        RobotDistances([RobotShape("s", "nowhere", "sphere", (0.1,))], kin)
    with pytest.raises(KinematicsError, match="joint vector"):
        model.distances(np.full(6, np.nan), [])
