"""Gaps in the map's screw patterns and the views aimed at them, on constructed maps and point clouds."""

import math

import numpy as np
import pytest

from activescrew.geometry.camera import Intrinsics
from activescrew.mapping.pattern import (
    PatternConfig,
    PatternGap,
    gap_view,
    looks_hidden,
    one_surface,
    open_share,
    pattern_gaps,
    supported,
)

K = Intrinsics.d435(640, 480)
UP = np.array([0.0, 0.0, 1.0])
CFG = PatternConfig()
# a cover's screw pattern: four corners and the middle of two opposite edges, tops at z = 0
COVER = np.array([[-0.1, -0.15, 0.0], [0.1, -0.15, 0.0], [-0.1, 0.15, 0.0], [0.1, 0.15, 0.0],
                  [0.0, -0.15, 0.0], [0.0, 0.15, 0.0]])


def gaps_of(points: np.ndarray, classes: list[str] | None = None, axes: np.ndarray | None = None):
    axes = np.tile(UP, (len(points), 1)) if axes is None else axes
    return pattern_gaps(points, axes, classes or ["hex_screw"] * len(points), CFG)


@pytest.mark.parametrize("missing", range(len(COVER)))
def test_the_missing_screw_of_a_cover_pattern_is_the_one_gap(missing):
    gaps = gaps_of(np.delete(COVER, missing, axis=0))
    assert len(gaps) == 1
    assert np.allclose(gaps[0].position_m, COVER[missing], atol=1e-9)
    assert gaps[0].class_name == "hex_screw" and np.allclose(gaps[0].axis, UP)


def test_a_complete_pattern_has_no_gap_and_nor_do_screws_too_few_or_too_close():
    assert gaps_of(COVER) == []
    assert gaps_of(COVER[:2]) == []
    close = np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, 0.02, 0.0]])  # sides below min_side_m
    assert gaps_of(close) == []


def test_three_screws_predict_nothing_unless_they_share_class_plane_axis_and_a_right_angle():
    three = COVER[[0, 1, 2]]  # corner 0 with its two neighbours: the fourth corner is predicted
    assert len(gaps_of(three)) == 1
    assert gaps_of(three, ["hex_screw", "hex_nut", "hex_screw"]) == []
    raised = three.copy()
    raised[1, 2] += 0.01  # 10 mm off the others' plane
    assert gaps_of(raised) == []
    tilted = np.tile(UP, (3, 1))
    tilted[2] = [math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))]
    assert gaps_of(three, axes=tilted) == []
    skew = three.copy()
    skew[2, 0] += 0.03  # the corner's angle 84 deg instead of 90
    assert gaps_of(skew) == []


def test_bad_settings_and_inputs_are_refused():
    with pytest.raises(ValueError, match="views"):
        PatternConfig(views=-1)
    with pytest.raises(ValueError, match="min_side_m"):
        PatternConfig(min_side_m=0.5, max_side_m=0.4)
    with pytest.raises(ValueError, match="right_angle_tol_deg"):
        PatternConfig(right_angle_tol_deg=50.0)
    with pytest.raises(ValueError, match="min_visible"):
        PatternConfig(min_visible=0.0)
    with pytest.raises(ValueError, match="3 positions, 3 axes and 2 classes"):
        pattern_gaps(COVER[:3], np.tile(UP, (3, 1)), ["hex_screw"] * 2, CFG)


def grid(x: tuple[float, float], y: tuple[float, float], z: float, step: float = 0.002) -> np.ndarray:
    X, Y = np.meshgrid(np.arange(x[0], x[1], step), np.arange(y[0], y[1], step), indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])


GAP = PatternGap(np.zeros(3), UP, "hex_screw", (0, 1, 2))
COVER_SURFACE = grid((-0.15, 0.15), (-0.2, 0.2), -0.005)  # the cover under 5 mm tall heads
BAR_HALF_X = 0.008
BAR = grid((-BAR_HALF_X, BAR_HALF_X), (-0.07, 0.07), 0.0035)  # the top of a 3 mm bar resting on the head


def test_a_gap_is_hidden_under_a_part_or_without_depth_and_open_surface_is_not():
    assert looks_hidden(GAP, np.vstack([COVER_SURFACE, BAR]), CFG)
    assert looks_hidden(GAP, np.zeros((0, 3)), CFG)
    assert looks_hidden(GAP, COVER_SURFACE[np.linalg.norm(COVER_SURFACE[:, :2], axis=1) > 0.05], CFG)
    assert not looks_hidden(GAP, COVER_SURFACE, CFG)  # seen open: surface, no screw


def test_a_gap_needs_depth_at_or_over_it_and_one_surface_inside_its_rectangle():
    assert supported(GAP, COVER_SURFACE, CFG)
    assert not supported(GAP, COVER_SURFACE - [0.0, 0.0, 0.03], CFG)  # 3 cm below: off the part's edge
    corners = np.array([[0.1, 0.1, 0.0], [-0.1, 0.1, 0.0], [0.1, -0.1, 0.0]])
    gap = PatternGap(np.array([-0.1, -0.1, 0.0]), UP, "hex_screw", (0, 1, 2))
    assert one_surface(gap, corners, COVER_SURFACE, CFG)
    assert one_surface(gap, corners, np.vstack([COVER_SURFACE, BAR]), CFG)
    # two rims at one height with lower modules between them: the inside lies 2 cm under the heads' bases
    assert not one_surface(gap, corners, COVER_SURFACE - [0.0, 0.0, 0.02], CFG)


def test_the_gap_view_looks_past_the_bar_across_it_and_straight_down_when_nothing_is_over_it():
    cloud = np.vstack([COVER_SURFACE[np.abs(COVER_SURFACE[:, 0]) > BAR_HALF_X], BAR])
    T, share = gap_view(GAP, cloud, K, lambda T: True, CFG)
    view = -T[:3, 2]  # from the gap towards the camera
    tilt = math.degrees(math.acos(view @ UP))
    assert tilt >= 40.0 and share >= CFG.min_visible
    assert abs(view[1]) < 0.5 * abs(view[0])  # across the bar (x), not along it (y)
    assert np.allclose(np.linalg.norm(T[:3, 3] - GAP.position_m), CFG.standoff_m)
    T_open, share_open = gap_view(GAP, COVER_SURFACE, K, lambda T: True, CFG)
    assert np.allclose(T_open[:3, 2], -UP) and share_open == 1.0  # the least tilted among equals
    assert gap_view(GAP, cloud, K, lambda T: False, CFG) is None  # nothing in reach
    # a bar wide enough to hide the head from every tilt leaves no view
    wide = grid((-0.06, 0.06), (-0.07, 0.07), 0.0035)
    assert gap_view(GAP, wide, K, lambda T: True, CFG) is None


def test_a_taller_part_beside_the_gap_blocks_steep_views_far_along_the_ray():
    from dataclasses import replace

    from activescrew.mapping.pattern import _head_points

    # a module 7 cm taller than the cover, from 10 cm beside the gap on: a 60 deg view over it meets its
    # top about 14 cm along the ray
    module_top = grid((0.1, 0.25), (-0.1, 0.1), 0.07, step=0.003)
    cloud = np.vstack([COVER_SURFACE, module_top])
    head = _head_points(GAP, CFG.disc_radius_m)
    over = 0.38 * np.array([math.sin(math.radians(60)), 0.0, math.cos(math.radians(60))])
    away = over * [-1.0, 1.0, 1.0]
    assert open_share(head, over, cloud, CFG) < 0.1
    assert open_share(head, away, cloud, CFG) == 1.0
    assert open_share(head, over, cloud, replace(CFG, ray_span_m=(0.0015, 0.12))) == 1.0  # a span too short
    # under a bar across x the gap shows only to views tilted along x: the one over the module is blocked
    barred = np.vstack([COVER_SURFACE[np.abs(COVER_SURFACE[:, 0]) > BAR_HALF_X], BAR, module_top])
    T, share = gap_view(GAP, barred, K, lambda T: True, CFG)
    assert -T[2, 2] > 0.3 and T[0, 2] > 0.5 and share >= CFG.min_visible  # from -x, looking towards +x
    T_short, _ = gap_view(GAP, barred, K, lambda T: True, replace(CFG, ray_span_m=(0.0015, 0.12)))
    assert T_short[0, 2] < -0.5  # the short span chose the view over the module


def test_the_ray_test_gives_what_every_ray_against_every_point_gives():
    from activescrew.mapping.pattern import _head_points

    def brute_force(head, camera, cloud):
        u = camera - head
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        d = cloud[None] - head[:, None]
        t = np.einsum("hmk,hk->hm", d, u)
        off2 = np.einsum("hmk,hmk->hm", d, d) - t * t
        blocked = (t > CFG.ray_span_m[0]) & (t < CFG.ray_span_m[1]) & (off2 < CFG.ray_radius_m**2)
        return 1.0 - blocked.any(axis=1).mean()

    rng = np.random.default_rng(3)
    head = _head_points(GAP, CFG.disc_radius_m)
    shares = []
    for _ in range(40):
        cloud = rng.uniform([-0.15, -0.15, -0.005], [0.15, 0.15, 0.15], size=(int(rng.integers(1, 20000)), 3))
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2]) + 0.5
        camera = 0.38 * direction / np.linalg.norm(direction)
        shares.append(open_share(head, camera, cloud, CFG))
        assert shares[-1] == brute_force(head, camera, cloud)
    assert min(shares) < 0.5 < max(shares)  # blocked and open cases both occurred


def test_the_mapper_takes_one_view_at_a_hidden_gap_and_keeps_only_what_it_sees_there():
    from activescrew.geometry.transforms import angle_between, look_along
    from activescrew.hardware.safety import SafetyLimits
    from activescrew.mapping.fusion import ViewRecord
    from activescrew.mapping.plan import ScanPlan
    from activescrew.mapping.scan import MapConfig, PackMapper

    from .active_fakes import FakeArm
    from .test_mapping_confirm import _BlankCamera, _NoBoxes
    from .test_mapping_fusion import obs

    corners = [np.array([0.2, -0.1, 0.1]), np.array([0.4, -0.1, 0.1]), np.array([0.2, 0.1, 0.1])]
    gap = np.array([0.4, 0.1, 0.1])
    T_top = look_along(UP, np.array([0.3, 0.0, 0.1]), 0.4, np.array([1.0, 0.0, 0.0]))
    # depth from above: the cover 5 mm under the heads' tops, and a bar 16 mm wide along y resting on the gap
    v, u = np.mgrid[0 : K.height : 4, 0 : K.width : 4]
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], axis=-1) @ T_top[:3, :3].T
    o = T_top[:3, 3]
    t_bar = (0.1035 - o[2]) / rays[..., 2]
    on_bar = (np.abs(o[0] + t_bar * rays[..., 0] - gap[0]) < 0.008) & (np.abs(o[1] + t_bar * rays[..., 1]) < 0.2)
    depth = np.where(on_bar, t_bar, (0.095 - o[2]) / rays[..., 2])  # camera z: the rays have z = 1
    arm = FakeArm(T_top, SafetyLimits())
    plan = ScanPlan(viewpoints=[], base_positions=[np.eye(4)], tiles=[])
    mapper = PackMapper(_NoBoxes(), _BlankCamera(), arm, plan, MapConfig(), reachable=lambda T: True)  # type: ignore[arg-type]
    mapper.view_records.append(ViewRecord(0, T_top, K, depth.astype(np.float32), 4))
    for i, c in enumerate(corners):
        mapper.observations += [obs(c, 10 + i, tilt=0.0, score=0.95), obs(c, 20 + i, tilt=10.0, score=0.95)]
    assert len(mapper._fuse()) == 3
    assert mapper._pattern_gaps() == 1
    assert [row["phase"] for row in mapper.views] == ["gap"] and mapper.meter.motion_s["gap"] > 0
    T = arm.camera_pose()
    assert np.degrees(angle_between(T[:3, 2], gap - T[:3, 3])) < 1e-3  # looking at the gap
    view = -T[:3, 2]
    assert np.degrees(angle_between(view, UP)) >= 40.0 and abs(view[1]) < 0.5 * abs(view[0])  # past the bar
    # of that view's detections, only those near a gap are fused; the others only excuse misses
    view_id = mapper.views[-1]["id"]
    near, far = obs(gap + [0.003, 0.0, 0.0], view_id), obs(corners[0] + [0.0, 0.0, 0.008], view_id)
    mapper.observations += [near, far]
    mapper._set_aside_away_from(view_id, [gap])
    kept = [o for o in mapper.observations if o.view_id == view_id]
    assert len(kept) == 1 and kept[0] is near
    assert len(mapper.set_aside) == 1 and np.allclose(mapper.set_aside[0][1], far.position_base_m)
