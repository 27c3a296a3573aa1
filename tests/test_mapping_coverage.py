"""Coverage from captured depth and look-past views, on a ray-cast scene: a plate bridging a surface."""

import numpy as np
import pytest

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import look_along
from activescrew.mapping.coverage import (
    CoverageConfig,
    mark_detected,
    next_look_past_view,
    occluder_cloud,
    predicted_visible,
    sample_surfaces,
    update_coverage,
)
from activescrew.mapping.fusion import ViewRecord
from activescrew.mapping.plan import SurfacePatch

K = Intrinsics.d435(640, 480)
UP = np.array([0.0, 0.0, 1.0])
SURFACE = SurfacePatch("cover", np.zeros(3), UP, np.array([1.0, 0.0, 0.0]), (0.12, 0.12))
PLATE_Z, PLATE_HALF_X = 0.05, 0.03  # a busbar-like plate 5 cm above the surface, 6 cm wide, along y
STRIDE = 4


def render_depth(T_base_camera: np.ndarray, plate_z: float = PLATE_Z) -> np.ndarray:
    """Ray-cast depth (camera z, m) of the surface z = 0 and the plate |x| < 3 cm at z = plate_z (5 cm)."""
    v, u = np.mgrid[0 : K.height : STRIDE, 0 : K.width : STRIDE]
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=float)], axis=-1)
    R, o = T_base_camera[:3, :3], T_base_camera[:3, 3]
    d = rays @ R.T  # [h, w, 3] ray directions in the base frame, camera z = 1
    depth = np.zeros(u.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plate = (plate_z - o[2]) / d[..., 2]
        x_plate = o[0] + t_plate * d[..., 0]
        t_ground = -o[2] / d[..., 2]
    on_plate = (t_plate > 0) & (np.abs(x_plate) < PLATE_HALF_X)
    depth[:] = np.where(on_plate, t_plate, t_ground)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)


def capture(view_id: int, T: np.ndarray, plate_z: float = PLATE_Z) -> ViewRecord:
    return ViewRecord(view_id, T, K, render_depth(T, plate_z), STRIDE)


def under_plate(samples) -> np.ndarray:
    return np.abs(samples.points_m[:, 0]) < PLATE_HALF_X - 0.005


def test_samples_cover_the_tile_on_a_grid():
    s = sample_surfaces([SURFACE], 0.01)
    assert len(s.points_m) == 24 * 24
    assert np.allclose(s.points_m[:, 2], 0.0)
    assert np.abs(s.points_m[:, :2]).max() < 0.12
    assert not s.observed.any() and not s.hidden.any()


def test_a_view_from_above_leaves_the_surface_under_the_plate_hidden():
    cfg = CoverageConfig()
    s = sample_surfaces([SURFACE], 0.01)
    update_coverage(s, [capture(0, look_along(UP, np.zeros(3), 0.40))], cfg)
    under = under_plate(s)
    assert s.hidden[under].all()
    assert s.observed[np.abs(s.points_m[:, 0]) > PLATE_HALF_X + 0.01].all()
    assert not s.hidden[~under & (np.abs(s.points_m[:, 0]) > PLATE_HALF_X + 0.01)].any()


def test_a_busbar_a_centimetre_above_the_cover_hides_it_but_a_detected_screw_does_not():
    """A busbar stands 8-11 mm above a module cover; the tallest fastener head 13 mm above its surface."""
    view = capture(0, look_along(UP, np.zeros(3), 0.40), plate_z=0.010)
    s = sample_surfaces([SURFACE], 0.01)
    update_coverage(s, [view], CoverageConfig())
    under = under_plate(s)
    assert s.hidden[under].all()
    old = sample_surfaces([SURFACE], 0.01)
    update_coverage(old, [view], CoverageConfig(occlusion_tolerance_m=0.012))  # the earlier, looser tolerance
    assert not old.hidden[under].any()
    # the samples around a detection count as observed: its head is what stood in front of them
    screw = np.array([0.0, 0.0, 0.004])
    mark_detected(s, screw[None], CoverageConfig().detected_radius_m)
    near = np.linalg.norm(s.points_m - screw, axis=1) < CoverageConfig().detected_radius_m
    assert near.any() and s.observed[near].all() and not s.hidden[near].any()
    assert s.hidden[under & ~near].all()


def test_predicted_visibility_sees_past_the_plate_only_from_the_side():
    cfg = CoverageConfig()
    s = sample_surfaces([SURFACE], 0.01)
    views = [capture(0, look_along(UP, np.zeros(3), 0.40))]
    cloud = occluder_cloud(views, cfg.cloud_voxel_m)
    under = under_plate(s) & (np.abs(s.points_m[:, 1]) < 0.08)
    pts, nrm = s.points_m[under], s.normals[under]
    from_above = predicted_visible(look_along(UP, np.zeros(3), 0.38), K, pts, nrm, cloud, cfg)
    tilted = np.array([np.sin(np.radians(50)), 0.0, np.cos(np.radians(50))])
    from_side = predicted_visible(look_along(tilted, np.zeros(3), 0.38), K, pts, nrm, cloud, cfg)
    assert from_above.mean() < 0.05
    assert from_side.mean() > 0.3


def test_the_chosen_look_past_view_reveals_hidden_surface():
    cfg = CoverageConfig()
    s = sample_surfaces([SURFACE], 0.01)
    views = [capture(0, look_along(UP, np.zeros(3), 0.40))]
    update_coverage(s, views, cfg)
    hidden_before = int(s.hidden.sum())
    choice = next_look_past_view(s, [SURFACE], views, K, lambda T: True, cfg)
    assert choice is not None
    T, gain = choice
    tilt = np.degrees(np.arccos(-T[2, 2]))
    assert 20 < tilt < max(cfg.tilts_deg) + 1e-6  # from the side, not from above again
    views.append(capture(1, T))
    update_coverage(s, views[1:], cfg)
    revealed = hidden_before - int(s.hidden.sum())
    assert revealed >= cfg.min_gain_samples
    assert revealed >= 0.5 * gain  # the prediction is roughly what the new capture saw


def test_no_look_past_view_when_none_is_reachable_or_nothing_is_hidden():
    cfg = CoverageConfig()
    s = sample_surfaces([SURFACE], 0.01)
    views = [capture(0, look_along(UP, np.zeros(3), 0.40))]
    update_coverage(s, views, cfg)
    assert next_look_past_view(s, [SURFACE], views, K, lambda T: False, cfg) is None
    first = next_look_past_view(s, [SURFACE], views, K, lambda T: True, cfg)
    assert first is not None
    again = next_look_past_view(s, [SURFACE], views, K, lambda T: True, cfg, exclude=[first[0]])
    assert again is None or np.linalg.norm(again[0][:3, 3] - first[0][:3, 3]) > 0.02
    s.observed[:] = True
    assert next_look_past_view(s, [SURFACE], views, K, lambda T: True, cfg) is None


def test_look_past_views_keep_the_safety_standoff_from_the_surface():
    cfg = CoverageConfig()
    s = sample_surfaces([SURFACE], 0.01)
    views = [capture(0, look_along(UP, np.zeros(3), 0.40))]
    update_coverage(s, views, cfg)
    free = next_look_past_view(s, [SURFACE], views, K, lambda T: True, cfg)
    assert free is not None and free[0][2, 3] < 0.25  # the best view is a steep one, 0.38 m x cos(tilt) up
    kept = next_look_past_view(s, [SURFACE], views, K, lambda T: True, cfg, min_standoff_m=0.25)
    assert kept is not None and kept[0][2, 3] >= 0.25  # the surface is z = 0
    # the default limit (0.15 m) is below every tilt's distance (0.38 m x cos 65 deg = 0.16 m): nothing changes
    same = next_look_past_view(s, [SURFACE], views, K, lambda T: True, cfg, min_standoff_m=0.15)
    assert same is not None and np.array_equal(same[0], free[0]) and same[1] == free[1]


def test_bad_coverage_config_is_refused():
    with pytest.raises(ValueError, match="spacing_m"):
        CoverageConfig(spacing_m=0.0)
    with pytest.raises(ValueError, match="detected_radius_m"):
        CoverageConfig(detected_radius_m=-0.01)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_view_angle_deg": 100.0},
        {"max_view_angle_deg": -1.0},
        {"tilts_deg": (25.0, 95.0)},
        {"tilts_deg": (-10.0,)},
        {"image_margin": 0.6},
        {"azimuths": 0},
        {"min_gain_samples": 0},
        {"region_m": 0.0},
        {"region_radius_m": -0.25},
    ],
)
def test_nonsense_angles_counts_and_sizes_are_refused(kwargs):
    with pytest.raises(ValueError, match="CoverageConfig"):
        CoverageConfig(**kwargs)


def test_predicted_visibility_equals_a_full_z_buffer():
    """A sample is visible unless a cloud point in its z-buffer cell stands nearer by more than the tolerance."""
    cfg = CoverageConfig()
    rng = np.random.default_rng(7)
    cloud = rng.uniform(-0.15, 0.15, (5000, 3)) * [1, 1, 0.3] + [0, 0, 0.03]
    pts = rng.uniform(-0.12, 0.12, (400, 3)) * [1, 1, 0]
    nrm = np.tile(UP, (400, 1))
    for tilt in (0.0, 30.0, 55.0):
        d = np.array([np.sin(np.radians(tilt)), 0.0, np.cos(np.radians(tilt))])
        T = look_along(d, np.zeros(3), 0.38)
        got = predicted_visible(T, K, pts, nrm, cloud, cfg)
        # the reference: every cloud point in front of the camera and inside the image enters the buffer
        Tinv = np.linalg.inv(T)
        q = cloud @ Tinv[:3, :3].T + Tinv[:3, 3]
        p = pts @ Tinv[:3, :3].T + Tinv[:3, 3]
        cell = cfg.zbuffer_cell_px
        gw = int(np.ceil(K.width / cell))
        zbuf = {}
        for x, y, z in q:
            if z > 0.05:
                u, v = K.fx * x / z + K.cx, K.fy * y / z + K.cy
                if 0 <= u < K.width and 0 <= v < K.height:
                    key = int(v // cell) * gw + int(u // cell)
                    zbuf[key] = min(zbuf.get(key, np.inf), z)
        expected = np.zeros(len(pts), bool)
        for i, (x, y, z) in enumerate(p):
            u, v = K.fx * x / z + K.cx, K.fy * y / z + K.cy
            mu, mv = cfg.image_margin * K.width, cfg.image_margin * K.height
            facing = -(nrm[i] @ T[:3, 2]) >= np.cos(np.radians(cfg.max_view_angle_deg))
            if z > 0.1 and mu <= u <= K.width - 1 - mu and mv <= v <= K.height - 1 - mv and facing:
                key = int(v // cell) * gw + int(u // cell)
                expected[i] = zbuf.get(key, np.inf) >= z - cfg.occlusion_tolerance_m
        assert 0 < expected.sum() < len(pts)
        np.testing.assert_array_equal(got, expected)
