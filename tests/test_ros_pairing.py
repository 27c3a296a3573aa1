"""Colour/depth pairing by stamp and the pose helpers of the ROS node (pure Python, no ROS needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from activescrew.geometry.transforms import rotation_from_rotvec
from activescrew.ros.pairing import FramePairer
from activescrew.ros.pipeline import LocatedScrew, axis_rotation, quaternion_xyzw


def test_pairs_within_slop_in_either_arrival_order():
    p = FramePairer[str](slop_s=0.01)
    assert p.add_colour(1.000, "c1") is None
    pair = p.add_depth(1.004, "d1")
    assert pair is not None and (pair.colour, pair.depth, pair.stamp_s) == ("c1", "d1", 1.000)
    assert p.add_depth(2.000, "d2") is None
    pair = p.add_colour(1.995, "c2")
    assert pair is not None and (pair.colour, pair.depth, pair.stamp_s) == ("c2", "d2", 1.995)
    assert p.latest is pair


def test_no_pair_beyond_slop_and_each_frame_pairs_once():
    p = FramePairer[str](slop_s=0.01)
    assert p.add_colour(1.0, "c1") is None
    assert p.add_depth(1.05, "d_far") is None  # 50 ms apart: not the same frame
    assert p.latest is None
    pair = p.add_colour(1.05, "c2")
    assert pair is not None and pair.depth == "d_far"
    assert p.add_depth(1.0, "d_late") is None  # c1 is older than the pair c2 + d_far and was dropped
    assert p.add_colour(1.05, "c3") is None  # d_far was used by c2


def test_nearest_stamp_wins_and_older_frames_are_dropped():
    p = FramePairer[str](slop_s=0.02)
    for i, t in enumerate((1.00, 1.01, 1.02)):
        p.add_colour(t, f"c{i}")
    pair = p.add_depth(1.012, "d")
    assert pair is not None and pair.colour == "c1"
    # c0 is older than the pair and gone; c2 remains for the next depth
    assert p.add_depth(0.995, "d_old") is None  # would pair with c0, which is gone
    pair = p.add_depth(1.021, "d_next")
    assert pair is not None and pair.colour == "c2"


def test_capacity_bounds_the_queues():
    p = FramePairer[int](slop_s=0.001, capacity=3)
    for i in range(10):
        p.add_colour(float(i), i)
    assert p.add_depth(0.0, 0) is None  # colour 0 was pushed out
    assert p.add_depth(9.0, 9) is not None


def test_bad_pairer_settings_are_refused():
    with pytest.raises(ValueError, match="slop_s"):
        FramePairer(slop_s=-1.0)
    with pytest.raises(ValueError, match="capacity"):
        FramePairer(capacity=0)


def _rotation_from_quaternion(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@pytest.mark.parametrize(
    "rotvec", [[0, 0, 0], [math.pi, 0, 0], [0, math.pi, 0], [0, 0, math.pi], [0.3, -1.2, 2.5], [1.9, 1.9, 0.1]]
)
def test_quaternion_reproduces_the_rotation(rotvec):
    R = rotation_from_rotvec(rotvec)
    q = quaternion_xyzw(R)
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0
    np.testing.assert_allclose(_rotation_from_quaternion(*q), R, atol=1e-12)


@pytest.mark.parametrize("axis", [[0, 0, -1], [0, 0, 1], [1, 0, 0], [0.2, -0.5, -0.8], [-0.95, 0.1, 0.05]])
def test_axis_rotation_has_z_along_the_axis(axis):
    R = axis_rotation(axis)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], np.asarray(axis) / np.linalg.norm(axis), atol=1e-12)


def test_screw_json_has_the_cli_keys():
    s = LocatedScrew("hex_nut", 0.87654, np.array([1.0, 2.0, 30.0, 40.0]), np.array([0.01, -0.02, 0.3]),
                     np.array([0.0, 0.0, -1.0]))
    assert s.to_json() == {
        "class": "hex_nut",
        "score": 0.8765,
        "box_xyxy": [1.0, 2.0, 30.0, 40.0],
        "position_camera_m": [0.01, -0.02, 0.3],
        "axis_camera": [0.0, 0.0, -1.0],
    }


@pytest.mark.parametrize(("name", "value", "text"), [
    ("slop_s", -0.01, "slop_s = -0.01: must be >= 0"),
    ("max_pair_age_s", float("nan"), "max_pair_age_s = nan"),
    ("depth_scale_m", 0.0, "depth_scale_m = 0.0: must be > 0"),
    ("margin_px", -1, "margin_px = -1"),
    ("min_background_points", 2, "min_background_points = 2: must be >= 3"),
    ("ransac_threshold_m", 0.0, "ransac_threshold_m = 0.0"),
    ("marker_length_m", -0.03, "marker_length_m = -0.03"),
])
def test_unusable_node_parameters_are_named(name, value, text):
    from activescrew.ros.node import PARAMETERS, parameter_problem

    assert parameter_problem(name, PARAMETERS[name][0]) is None  # the defaults are fine
    assert text in (parameter_problem(name, value) or "")
    assert parameter_problem("max_pair_age_s", 0.0) is None and parameter_problem("margin_px", 0) is None
