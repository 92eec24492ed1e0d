"""vscbf_service.control.kinematics: Pinocchio's UR3 against standard DH and finite differences."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vscbf_service.control.kinematics import FlangeState, UR3Kinematics, ur3_urdf_path
from vscbf_service.errors import KinematicsError, VscbfError

# UR3 standard DH (FACTS.md; robotics-toolbox-python models/DH/UR3.py)
DH_D = (0.1519, 0.0, 0.0, 0.11235, 0.08535, 0.0819)
DH_A = (0.0, -0.24365, -0.21325, 0.0, 0.0, 0.0)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)


@functools.cache
def kin() -> UR3Kinematics:
    return UR3Kinematics()


def dh_pose(q: np.ndarray) -> np.ndarray:
    """T_0^6 from the standard DH table: Π Rz(q_i) Tz(d_i) Tx(a_i) Rx(α_i)."""
    T = np.eye(4)
    for qi, d, a, alpha in zip(q, DH_D, DH_A, DH_ALPHA, strict=True):
        ct, st_, ca, sa = math.cos(qi), math.sin(qi), math.cos(alpha), math.sin(alpha)
        T = T @ np.array(
            [
                [ct, -st_ * ca, st_ * sa, a * ct],
                [st_, ct * ca, -ct * sa, a * st_],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return T


def skew_part(M: np.ndarray) -> np.ndarray:
    """The vector w of sk(w) = M (M skew-symmetric)."""
    return np.array([M[2, 1], M[0, 2], M[1, 0]])


joints = st.lists(
    st.floats(-math.pi, math.pi, allow_nan=False, allow_infinity=False), min_size=6, max_size=6
).map(np.array)

SETTINGS = settings(max_examples=50, deadline=None)


def test_urdf_is_found_and_model_has_six_joints():
    assert ur3_urdf_path().is_file()
    assert kin().nq == 6
    assert kin().lower_limits_rad.shape == (6,) and kin().upper_limits_rad.shape == (6,)


def test_zero_configuration_matches_dh():
    q = np.zeros(6)
    R, xi = kin().flange_pose(q)
    T = dh_pose(q)
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)
    np.testing.assert_allclose(xi, T[:3, 3], atol=1e-9)
    # the arm stretched out along base x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5
    expected = [-0.24365 - 0.21325, -0.11235 - 0.0819, 0.1519 - 0.08535]
    np.testing.assert_allclose(xi, expected, atol=1e-9)


@SETTINGS
@given(joints)
def test_flange_pose_matches_standard_dh(q):
    R, xi = kin().flange_pose(q)
    T = dh_pose(q)
    np.testing.assert_allclose(R, T[:3, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(xi, T[:3, 3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


@SETTINGS
@given(joints)
def test_state_pose_equals_flange_pose(q):
    s = kin().state(q)
    assert isinstance(s, FlangeState)
    R, xi = kin().flange_pose(q)
    np.testing.assert_array_equal(s.R, R)
    np.testing.assert_array_equal(s.xi, xi)
    np.testing.assert_array_equal(s.q, q)
    assert s.J_local.shape == (6, 6)
    np.testing.assert_array_equal(s.J_v, s.J_local[:3])
    np.testing.assert_array_equal(s.J_w, s.J_local[3:])


@SETTINGS
@given(joints)
def test_local_jacobian_matches_finite_differences(q):
    """v_local = Rᵀ dξ/dt and sk(ω_local) = Rᵀ dR/dt, column by column (central differences)."""
    s = kin().state(q)
    h = 1e-6
    J_fd = np.zeros((6, 6))
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        Rp, xp = kin().flange_pose(q + e)
        Rm, xm = kin().flange_pose(q - e)
        dR = (Rp - Rm) / (2 * h)
        dxi = (xp - xm) / (2 * h)
        J_fd[:3, i] = s.R.T @ dxi
        W = s.R.T @ dR
        np.testing.assert_allclose(W, -W.T, atol=1e-8)  # Rᵀ dR is skew
        J_fd[3:, i] = skew_part(W)
    np.testing.assert_allclose(s.J_local, J_fd, rtol=0, atol=1e-8)


def test_jacobian_is_not_the_world_jacobian():
    """The LOCAL Jacobian differs from the base-frame one by R (guards a frame mix-up)."""
    q = np.array([0.3, -1.2, 1.0, -0.5, 0.7, 0.2])
    s = kin().state(q)
    J_world_v = s.R @ s.J_v
    assert not np.allclose(J_world_v, s.J_v, atol=1e-3)


@pytest.mark.parametrize(
    "q",
    [
        np.zeros(5),
        np.zeros(7),
        np.zeros((6, 1)),
        np.zeros((2, 6)),
        np.array([0.0, 0.0, np.nan, 0.0, 0.0, 0.0]),
        np.array([0.0, np.inf, 0.0, 0.0, 0.0, 0.0]),
        np.array([0.0, 0.0, 0.0, 0.0, 0.0, -np.inf]),
    ],
)
@pytest.mark.parametrize("method", ["flange_pose", "state"])
def test_bad_joint_vector_raises_kinematics_error(q, method):
    with pytest.raises(KinematicsError) as info:
        getattr(kin(), method)(q)
    assert isinstance(info.value, VscbfError)


def test_unknown_frame_raises_kinematics_error():
    with pytest.raises(KinematicsError, match="no frame"):
        UR3Kinematics(flange_frame="no_such_frame")
