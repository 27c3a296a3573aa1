"""UR10e kinematics: IK round trips, the 8 solution branches, reach and joint limits, move timing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from activescrew.geometry.transforms import make_transform
from activescrew.sim import ur10e


def test_forward_at_zero_matches_dh_geometry() -> None:
    # At q = 0 the arm lies along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5 (UR's published zero pose).
    T = ur10e.forward(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [-0.6127 - 0.57155, -(0.17415 + 0.11655), 0.1807 - 0.11985], atol=1e-9)


def test_ik_round_trip_random_poses() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.uniform(-math.pi, math.pi, 6)
        T = ur10e.forward(q)
        sols = ur10e.inverse(T, q)
        assert sols, f"no IK solution for a pose made by FK of {q}"
        np.testing.assert_allclose(sols[0], q, atol=1e-6)
        for s in sols:
            np.testing.assert_allclose(ur10e.forward(s), T, atol=1e-6)


def test_generic_pose_has_eight_distinct_solutions() -> None:
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.4, 0.5])
    sols = ur10e.inverse(ur10e.forward(q), q)
    assert len(sols) == 8
    wrapped = {tuple(np.round((s + math.pi) % (2 * math.pi) - math.pi, 6)) for s in sols}
    assert len(wrapped) == 8


def test_closest_solution_respects_joint_limits_and_hint() -> None:
    q = np.array([1.0, -1.0, 1.0, -1.5, -1.5, 0.0])
    hint = q + np.array([0, 0, 0, 0, 0, 2 * math.pi - 0.01])  # wrist 3 one turn away
    best = ur10e.ik_closest(ur10e.forward(q), hint)
    assert best is not None
    assert np.all(np.abs(best) <= ur10e.JOINT_LIMIT_RAD + 1e-9)
    assert abs(best[5] - hint[5]) < 0.02  # picked the branch near the hint, not q's


def test_reach_limit() -> None:
    down = np.diag([1.0, -1.0, -1.0])
    inside = make_transform(down, [0.9, 0.2, 0.4])
    assert ur10e.inverse(inside)
    for dist in (1.45, 2.0):
        outside = make_transform(down, [dist, 0.0, 0.2])
        assert ur10e.inverse(outside) == []
    # no pose's wrist centre is farther than the rated reach plus the last link from the shoulder
    rng = np.random.default_rng(1)
    for _ in range(100):
        T = ur10e.forward(rng.uniform(-math.pi, math.pi, 6))
        assert np.linalg.norm(T[:3, 3] - [0, 0, ur10e.D[0]]) < ur10e.REACH_M + 0.12


def test_joint_move_duration_uses_speed_limits() -> None:
    q0 = np.zeros(6)
    assert ur10e.joint_move_duration(q0, [math.radians(120), 0, 0, 0, 0, 0]) == pytest.approx(1.0)
    assert ur10e.joint_move_duration(q0, [0, 0, 0, 0, 0, math.radians(90)]) == pytest.approx(0.5)


def test_bad_joint_vector_is_rejected() -> None:
    with pytest.raises(ValueError, match="6 finite"):
        ur10e.forward([0.0, 1.0])


def test_joint_move_duration_rejects_bad_speed_scale() -> None:
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="speed_scale"):
            ur10e.joint_move_duration(np.zeros(6), np.ones(6), speed_scale=bad)


_JOINT = st.floats(-6.2, 6.2, allow_nan=False)  # within the +-2 pi limits, clear of their boundary
_JOINTS = st.lists(_JOINT, min_size=6, max_size=6).map(np.array)


@settings(max_examples=300, deadline=None)
@given(q=_JOINTS, hint=_JOINTS)
def test_ik_solutions_reproduce_reachable_poses_within_joint_limits(q: np.ndarray, hint: np.ndarray) -> None:
    T = ur10e.forward(q)
    for s in ur10e.inverse(T, hint) + ur10e.inverse(T, q):
        assert np.all(np.abs(s) <= ur10e.JOINT_LIMIT_RAD + 1e-12)
        np.testing.assert_allclose(ur10e.forward(s), T, atol=1e-6)
    sols = ur10e.inverse(T, q)
    wrist_regular, elbow_bent = abs(math.sin(q[4])) > 1e-3, abs(math.sin(q[2])) > 1e-3
    if wrist_regular or elbow_bent:  # a nearly singular wrist with a straight elbow can miss
        assert sols, f"no IK solution for a pose made by FK of {q.tolist()}"
    if wrist_regular and elbow_bent:
        np.testing.assert_allclose(sols[0], q, atol=1e-6)


@settings(max_examples=300, deadline=None)
@given(q=_JOINTS, q5=st.sampled_from([0.0, math.pi, -math.pi]))
@example(q=np.array([5.2, -3.6286166595299769, 1e-7, 5.8024836552338144, 0.0, -4.9078214734544545]), q5=0.0)
def test_ik_at_a_singular_wrist_keeps_the_hinted_wrist_3(q: np.ndarray, q5: float) -> None:
    # q5 = 0 or pi: joints 4 and 6 are aligned and only their sum matters; q6 comes from the hint. A cosine
    # of q5 rounded to 1 - 1 ulp used to give q5 = 1.5e-8, whose sine passed as regular: q6 then came from
    # rounding noise, a quarter of such poses got another wrist split than the arm's own joints (a turn of
    # joints 4 and 6 by up to 2 pi for no motion) and some, with the elbow near straight, no solution at all
    q = q.copy()
    q[4] = q5
    sols = ur10e.inverse(ur10e.forward(q), q)
    assert sols, f"no IK solution for a pose made by FK of {q.tolist()}"
    np.testing.assert_allclose(sols[0], q, atol=1e-6)
