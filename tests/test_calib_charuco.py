"""ChArUco rendering, detection and board pose on rendered pinhole views with known poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from activescrew.calibration.charuco import BoardDetector, CharucoBoardSpec, render_board_image, render_view
from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import (
    invert,
    look_along,
    make_transform,
    rotation_angle,
    rotation_from_rotvec,
    transform_points,
)

SPEC = CharucoBoardSpec()
K = Intrinsics.d435()


def _view_pose(tilt: float, azimuth: float, distance: float, roll: float) -> np.ndarray:
    """T_camera_board for a camera looking at the board centre from the printed side (board -z)."""
    axis = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    direction = rotation_from_rotvec(axis * tilt) @ np.array([0.0, 0.0, -1.0])
    T_board_camera = look_along(direction, SPEC.center_board, distance, up_hint=[0.0, -1.0, 0.0])
    return invert(T_board_camera @ make_transform(rotation_from_rotvec([0.0, 0.0, roll])))


@pytest.mark.parametrize(
    ("tilt_deg", "azimuth", "distance", "roll_deg"),
    [(0.0, 0.0, 0.4, 0.0), (30.0, 1.0, 0.5, 25.0), (35.0, 4.0, 0.35, -40.0), (20.0, 2.5, 0.6, 90.0)],
)
def test_board_pose_from_rendered_view(tilt_deg: float, azimuth: float, distance: float, roll_deg: float) -> None:
    T_true = _view_pose(math.radians(tilt_deg), azimuth, distance, math.radians(roll_deg))
    img = render_view(SPEC, K, T_true, np.random.default_rng(0), noise_std=2.0)
    assert img.shape == (K.height, K.width, 3) and img.dtype == np.uint8
    obs = BoardDetector(SPEC).detect(img, K)
    assert obs is not None
    assert len(obs.corner_ids) >= 0.8 * SPEC.n_corners()
    # detected corners sit where the true pose projects them (pixel-centre convention end to end)
    pts = transform_points(T_true, obs.object_points_m)
    uv = pts[:, :2] / pts[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy]
    residual = np.linalg.norm(uv - obs.corners_px, axis=1)
    assert np.sqrt(np.mean(residual**2)) < 0.15  # a half-pixel convention slip would give ~0.7
    assert residual.max() < 0.5
    assert np.linalg.norm(obs.T_camera_board[:3, 3] - T_true[:3, 3]) < 1e-3  # m
    assert math.degrees(rotation_angle(obs.T_camera_board, T_true)) < 0.4  # one view; the solver averages
    assert obs.reprojection_rms_px < 0.3


def test_no_board_gives_none() -> None:
    rng = np.random.default_rng(1)
    noise = rng.integers(0, 255, (K.height, K.width, 3), dtype=np.uint8)
    assert BoardDetector(SPEC).detect(noise, K) is None
    away = make_transform(translation=[2.0, 0.0, 0.5])  # board far out of the field of view
    assert BoardDetector(SPEC).detect(render_view(SPEC, K, away), K) is None


def test_board_image_and_spec_validation() -> None:
    img = render_board_image(SPEC, 1000.0)
    assert img.shape == (200, 280)  # 5 x 40 mm by 7 x 40 mm at 1 px/mm
    assert img[0:30, 0:30].mean() < 30  # top-left square is black in OpenCV's layout
    for px_per_m in (2345.6, 4567.3, 7919.0):  # scales OpenCV cannot split evenly are snapped
        odd = render_board_image(SPEC, px_per_m)
        assert odd.shape[1] % SPEC.squares_x == 0 and odd.shape[0] % SPEC.squares_y == 0
        assert abs(odd.shape[1] / SPEC.size_m[0] - px_per_m) <= 0.5 / SPEC.square_length_m
    with pytest.raises(ValueError, match="marker_length_m"):
        CharucoBoardSpec(marker_length_m=0.05)
    with pytest.raises(ValueError, match="dictionary"):
        CharucoBoardSpec(dictionary="DICT_NOPE")
