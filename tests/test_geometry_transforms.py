import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from activescrew.geometry.transforms import (
    angle_between,
    check_transform,
    compose,
    invert,
    look_along,
    make_transform,
    pose_from_ur,
    pose_to_ur,
    rotation_from_rotvec,
    rotvec_from_rotation,
    transform_points,
)

vec3 = st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=3, max_size=3)


@settings(max_examples=200, deadline=None)
@given(vec3)
@example([0.0, 2.0, 2.4227095114505275])  # 1e-5 below pi: found by CI, 1e-5 off before the fix
@example([1.24335909, -1.35834636, 2.54517768])  # just over 1e-4 below pi: arccos lost 1e-7 here
def test_rotvec_round_trip(rv):
    R = rotation_from_rotvec(rv)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation_from_rotvec(rotvec_from_rotation(R)), R, atol=1e-7)


def test_rotvec_near_pi_and_zero():
    for axis in (np.array([1.0, 0, 0]), np.array([0, 1.0, 1.0]) / np.sqrt(2)):
        R = rotation_from_rotvec(axis * np.pi)
        rv = rotvec_from_rotation(R)
        assert np.linalg.norm(rv) == pytest.approx(np.pi)
        np.testing.assert_allclose(rotation_from_rotvec(rv), R, atol=1e-9)
    np.testing.assert_allclose(rotvec_from_rotation(np.eye(3)), 0.0)


def test_ur_pose_round_trip_and_known_value():
    T = pose_from_ur([0.1, -0.2, 0.3, 0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(T[:3, 3], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(pose_to_ur(T), [0.1, -0.2, 0.3, 0, 0, np.pi / 2], atol=1e-12)
    with pytest.raises(ValueError, match="6 finite"):
        pose_from_ur([0, 0, 0, np.nan, 0, 0])


def test_compose_and_invert():
    T_a_b = make_transform(rotation_from_rotvec([0.3, -0.2, 0.9]), [0.5, 0.1, -0.2])
    T_b_c = make_transform(rotation_from_rotvec([-1.0, 0.4, 0.2]), [0.0, 0.3, 0.7])
    T_a_c = compose(T_a_b, T_b_c)
    p_c = np.array([0.1, 0.2, 0.3])
    np.testing.assert_allclose(transform_points(T_a_c, p_c), transform_points(T_a_b, transform_points(T_b_c, p_c)))
    np.testing.assert_allclose(invert(T_a_c) @ T_a_c, np.eye(4), atol=1e-12)
    check_transform(T_a_c, "T_a_c")
    bad = T_a_c.copy()
    bad[0, 0] += 0.1
    with pytest.raises(ValueError, match="T_bad rotation"):
        check_transform(bad, "T_bad")


@settings(max_examples=200, deadline=None)
@given(vec3, vec3, st.floats(0.05, 1.0))
def test_look_along_points_optical_axis_against_normal(normal, target, standoff):
    n = np.asarray(normal)
    if np.linalg.norm(n) < 1e-3:
        return
    T_base_camera = look_along(n, target, standoff)
    check_transform(T_base_camera)
    n_unit = n / np.linalg.norm(n)
    z_axis = T_base_camera[:3, 2]
    assert angle_between(z_axis, -n_unit) < 1e-6
    # the target is straight ahead at the standoff distance
    p_cam = transform_points(invert(T_base_camera), target)
    np.testing.assert_allclose(p_cam, [0.0, 0.0, standoff], atol=1e-9)


def test_look_along_roll_follows_up_hint():
    T = look_along([0, 0, 1.0], [0.5, 0, 0], 0.3, up_hint=[1.0, 0, 0])
    # image up (-y of the camera) is base +x
    np.testing.assert_allclose(-T[:3, 1], [1.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0.5, 0, 0.3])
    with pytest.raises(ValueError, match="standoff"):
        look_along([0, 0, 1.0], [0, 0, 0], 0.0)
