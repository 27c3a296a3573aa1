import json

import numpy as np
import pytest

from activescrew.geometry.camera import (
    Intrinsics,
    box_point_to_pixel,
    deproject,
    depth_to_points,
    pixel_to_box_point,
    project,
)


def test_d435_preset_matches_nominal_colour_stream():
    k = Intrinsics.d435()
    assert (k.width, k.height) == (640, 480)
    assert k.fx == pytest.approx(615.0)
    assert k.cx == pytest.approx(319.5) and k.cy == pytest.approx(239.5)
    hd = Intrinsics.d435(1280, 720)
    assert hd.fx == pytest.approx(922.5)
    with pytest.raises(ValueError, match="aspect"):
        Intrinsics.d435(1000, 480)


def test_project_deproject_round_trip():
    k = Intrinsics.d435()
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-0.2, 0.2, 50), rng.uniform(-0.15, 0.15, 50), rng.uniform(0.2, 1.0, 50)])
    uv = project(pts, k)
    back = deproject(uv[:, 0], uv[:, 1], pts[:, 2], k)
    np.testing.assert_allclose(back, pts, atol=1e-12)
    # the principal point is straight ahead
    np.testing.assert_allclose(project([0, 0, 1.0], k), [k.cx, k.cy])


def test_project_rejects_points_behind_camera():
    with pytest.raises(ValueError, match="in front"):
        project([[0, 0, -1.0]], Intrinsics.d435())


def test_depth_to_points_drops_invalid_depth():
    k = Intrinsics(fx=100, fy=100, cx=1.5, cy=1.0, width=4, height=3)
    depth = np.full((3, 4), 0.5)
    depth[0, 0] = 0
    depth[0, 1] = np.nan
    depth[0, 2] = np.inf
    depth[1, 0] = 0.05  # nearer than the minimum range
    depth[1, 1] = 20.0  # beyond the maximum range
    pts = depth_to_points(depth, k)
    assert len(pts) == 12 - 5
    assert np.all(np.isfinite(pts)) and np.allclose(pts[:, 2], 0.5)
    mask = np.zeros((3, 4), bool)
    mask[2, 3] = True
    only = depth_to_points(depth, k, mask=mask)
    np.testing.assert_allclose(only, [[(3 - 1.5) / 100 * 0.5, (2 - 1.0) / 100 * 0.5, 0.5]])
    with pytest.raises(ValueError, match="intrinsics"):
        depth_to_points(np.ones((2, 2)), k)


def test_box_edge_and_pixel_centre_conventions():
    # a box covering exactly pixel columns 10..19 has x1 = 10, x2 = 20, centre column 15.0 -> u = 14.5
    u, v = box_point_to_pixel((10 + 20) / 2, (4 + 8) / 2)
    assert float(u) == 14.5 and float(v) == 5.5
    x, y = pixel_to_box_point(u, v)
    assert float(x) == 15.0 and float(y) == 6.0


def test_intrinsics_from_open3d_json(tmp_path, shared_data):
    k = Intrinsics.from_json(shared_data / "realsense-d435-planes" / "cam_params_realsense.json")
    assert k.fx == pytest.approx(617.25) and k.cx == pytest.approx(317.392, abs=1e-3)
    assert k.fy == pytest.approx(617.5486, abs=1e-3) and k.cy == pytest.approx(245.980, abs=1e-3)
    bad = tmp_path / "cam.json"
    bad.write_text(json.dumps({"width": 640, "height": 480, "fx": 600, "fy": 600, "cx": 320}))
    with pytest.raises(ValueError, match=r"cam.json.*'cy'"):
        Intrinsics.from_json(bad)


def test_intrinsics_validation_and_scaling():
    with pytest.raises(ValueError, match="fx"):
        Intrinsics(fx=-1, fy=1, cx=0, cy=0, width=10, height=10)
    k = Intrinsics.d435()
    half = k.scaled(320, 240)
    assert half.fx == pytest.approx(k.fx / 2)
    # the same ray hits the same relative position
    p = np.array([0.05, -0.03, 0.4])
    np.testing.assert_allclose((project(p, half) + 0.5) * 2, project(p, k) + 0.5)
