"""The pack's bounding box from one coarse depth view (`--pack-box view`)."""

from __future__ import annotations

import numpy as np
import pytest

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import look_along, rotation_from_rotvec
from activescrew.mapping.extent import PackExtentConfig, PackExtentError, pack_box_from_view

K = Intrinsics.d435(640, 480)


def render_depth(T_base_camera: np.ndarray, boxes: list[tuple[list[float], list[float]]],
                 table_tilt_rad: float = 0.0, noise_m: float = 0.0, seed: int = 0) -> np.ndarray:
    """Depth (m) of axis-aligned boxes standing on a table through the base origin (z up, optionally
    tilted about the base x axis), seen from T_base_camera. A ray-casting stand-in for the camera."""
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    rays_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=float)], -1)  # [H, W, 3]
    R, o = T_base_camera[:3, :3], T_base_camera[:3, 3]
    rays = rays_cam @ R.T  # base frame, z_cam = 1 per unit of t
    n = np.array([0.0, -np.sin(table_tilt_rad), np.cos(table_tilt_rad)])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_best = np.where((rays @ n) < 0, -(o @ n) / (rays @ n), np.inf)
        for lo, hi in boxes:
            lo_a, hi_a = np.asarray(lo), np.asarray(hi)
            t1, t2 = (lo_a - o) / rays, (hi_a - o) / rays
            t_near = np.minimum(t1, t2).max(-1)
            t_far = np.maximum(t1, t2).min(-1)
            hit = (t_near <= t_far) & (t_near > 0)
            t_best = np.where(hit & (t_near < t_best), t_near, t_best)
    depth = np.where(np.isfinite(t_best), t_best, 0.0)  # t is the camera-frame z (z_cam of each ray is 1)
    if noise_m:
        depth = depth + np.random.default_rng(seed).normal(0, noise_m, depth.shape) * (depth > 0)
    return depth.astype(np.float32)


OVERVIEW = look_along([0, 0, 1], [0.6, 0.0, 0.0], 1.0, [1, 0, 0])
PACK = ([0.42, -0.3, 0.0], [0.82, 0.32, 0.16])


def test_the_box_of_a_pack_on_a_table_is_found_with_its_margin():
    depth = render_depth(OVERVIEW, [PACK], noise_m=0.002)
    extent = pack_box_from_view(depth, K, OVERVIEW, PackExtentConfig(margin_m=0.02))
    np.testing.assert_allclose(extent.lo_m[:2], np.array(PACK[0][:2]) - 0.02, atol=0.006)
    np.testing.assert_allclose(extent.hi_m[:2], np.array(PACK[1][:2]) + 0.02, atol=0.006)
    assert abs(extent.lo_m[2] - 0.0) < 0.003 and abs(extent.table_z_m) < 0.003
    assert abs(extent.hi_m[2] - (0.16 + 0.02)) < 0.008
    assert extent.table_tilt_deg < 1.0
    lo, hi = np.array(extent.as_flag().split(","), dtype=float).reshape(2, 3)
    np.testing.assert_allclose(lo, extent.lo_m, atol=5e-4)
    np.testing.assert_allclose(hi, extent.hi_m, atol=5e-4)
    assert "pack box from the view" in extent.describe()


def test_parts_a_small_gap_apart_are_one_pack_and_far_clutter_is_not():
    left = ([0.42, -0.3, 0.0], [0.82, 0.0, 0.12])
    right = ([0.42, 0.025, 0.0], [0.82, 0.3, 0.15])  # 25 mm gap: one pack
    clutter = ([0.45, -0.52, 0.0], [0.5, -0.47, 0.05])  # a tool 17 cm beside it
    depth = render_depth(OVERVIEW, [left, right, clutter])
    extent = pack_box_from_view(depth, K, OVERVIEW, PackExtentConfig(margin_m=0.0))
    np.testing.assert_allclose(extent.lo_m[:2], [0.42, -0.3], atol=0.006)
    np.testing.assert_allclose(extent.hi_m, [0.82, 0.3, 0.15], atol=0.006)


def test_a_tilted_table_is_followed_up_to_the_limit():
    tilt = np.radians(4.0)
    R = rotation_from_rotvec([tilt, 0.0, 0.0])
    pack = [(R @ np.array(c)).tolist() for c in ([0.42, -0.3, 0.0], [0.82, 0.32, 0.0])]
    lo = np.minimum(*pack)
    hi = np.maximum(*pack)
    # a box resting on the tilted table, approximated by an axis-aligned one from its lowest corner up
    depth = render_depth(OVERVIEW, [(lo.tolist(), [hi[0], hi[1], hi[2] + 0.15])], table_tilt_rad=tilt)
    extent = pack_box_from_view(depth, K, OVERVIEW)
    assert abs(extent.table_tilt_deg - 4.0) < 0.5
    with pytest.raises(PackExtentError, match="tilted 4 deg"):
        pack_box_from_view(depth, K, OVERVIEW, PackExtentConfig(max_table_tilt_deg=2.0))


def test_a_pack_that_runs_out_of_the_view_is_refused():
    low = look_along([0, 0, 1], [0.6, 0.0, 0.0], 0.7, [1, 0, 0])  # sees the pack and the table beside it
    with pytest.raises(PackExtentError, match="image border"):
        pack_box_from_view(render_depth(low, [PACK]), K, low)
    too_low = look_along([0, 0, 1], [0.6, 0.0, 0.0], 0.5, [1, 0, 0])  # sees the pack's top only
    with pytest.raises(PackExtentError, match="nothing rises.*move the camera higher"):
        pack_box_from_view(render_depth(too_low, [PACK]), K, too_low)


def test_views_without_a_pack_or_a_table_are_refused():
    with pytest.raises(PackExtentError, match="nothing rises"):
        pack_box_from_view(render_depth(OVERVIEW, []), K, OVERVIEW)
    with pytest.raises(PackExtentError, match="depth pixels"):
        pack_box_from_view(np.zeros((480, 640), np.float32), K, OVERVIEW)
    with pytest.raises(PackExtentError, match="tilted 20 deg"):  # a wrong hand-eye calibration looks like this
        pack_box_from_view(render_depth(OVERVIEW, [PACK], table_tilt_rad=np.radians(20)), K, OVERVIEW)
    with pytest.raises(ValueError, match="T_base_camera"):
        pack_box_from_view(render_depth(OVERVIEW, [PACK]), K, np.eye(3))
    with pytest.raises(ValueError, match="depth is"):
        pack_box_from_view(np.zeros((10, 10), np.float32), K, OVERVIEW)


def test_the_simulated_pack_box_holds_every_screw():
    pytest.importorskip("mujoco")
    from activescrew.sim import SimCell

    with SimCell(11001) as cell:
        cx, cy = cell.config.pack_centre_m
        cell.teleport_camera(look_along([0, 0, 1], [cx, cy, 0.0], 1.0, [1, 0, 0]))
        frame = cell.capture()
        extent = pack_box_from_view(frame.depth_m, frame.intrinsics, frame.T_base_camera)
        screws = np.array([s.position_base_m for s in cell.screws])
    assert np.all(screws >= extent.lo_m) and np.all(screws <= extent.hi_m)
    # and not much more than the pack: the outermost screws sit on flanges within 6 cm of its edge
    assert np.all(screws.min(0)[:2] - extent.lo_m[:2] < 0.08)
    assert np.all(extent.hi_m[:2] - screws.max(0)[:2] < 0.08)
    assert abs(extent.table_z_m) < 0.003


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_table_tilt_deg": 95.0},
        {"max_table_tilt_deg": -1.0},
        {"merge_gap_m": -0.04},
        {"border_px": -1},
        {"min_depth_m": -0.1},
        {"min_depth_m": 3.0, "max_depth_m": 0.2},
    ],
)
def test_nonsense_settings_are_refused(kwargs):
    with pytest.raises(ValueError, match="PackExtentConfig"):
        PackExtentConfig(**kwargs)
