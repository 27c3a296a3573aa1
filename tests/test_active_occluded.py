"""A head whose box a part in front cuts short: which edges are cut, and where the head is."""

import math

import numpy as np
import pytest

from activescrew.active.localize import BOX_EDGES, _cylinder_box, occluded_edges, occluded_top_centre
from activescrew.geometry.camera import Intrinsics, deproject
from activescrew.geometry.plane import PlaneFit
from activescrew.geometry.transforms import look_along
from activescrew.mapping.scan import MapConfig

from .active_fakes import one_view_mapper

K = Intrinsics(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5)


def tilted_plane(tilt_deg: float, depth_m: float = 0.4) -> PlaneFit:
    """A surface through (0, 0, depth) whose normal (toward the camera) is tilt_deg off the optical axis."""
    a = math.radians(tilt_deg)
    normal = np.array([0.0, -math.sin(a), -math.cos(a)])
    return PlaneFit(normal, np.array([0.0, 0.0, depth_m]), np.ones(1, bool), 0, 0.0)


def plane_depth(plane: PlaneFit) -> np.ndarray:
    """HxW depth (m) of the plane in every pixel."""
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    rays = deproject(u, v, np.ones_like(u, float), K)  # [H, W, 3], z = 1
    return plane.offset_m / (rays @ plane.normal)


def plane_axes(plane: PlaneFit) -> tuple[np.ndarray, np.ndarray]:
    n = plane.normal
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def head_box(plane: PlaneFit, centre: np.ndarray, radius_m: float, height_m: float) -> np.ndarray:
    e1, e2 = plane_axes(plane)
    rim = np.linspace(0.0, 2 * np.pi, 360, endpoint=False)
    return _cylinder_box(centre, plane.normal, e1, e2, radius_m, height_m, K, rim)


def test_an_edge_is_cut_where_something_stands_above_the_head_or_has_no_depth():
    plane = tilted_plane(0.0)
    depth = plane_depth(plane)
    box = np.array([300.0, 220.0, 330.0, 250.0])
    raised = depth.copy()
    raised[210:220, 290:340] -= 0.012  # a bar 12 mm above the surface just above the box
    assert occluded_edges(depth, box, K, plane, 0.004) == (False, False, False, False)
    assert occluded_edges(raised, box, K, plane, 0.004) == (False, True, False, False)
    # a bar as low as the head is no occluder
    low = depth.copy()
    low[210:220, 290:340] -= 0.004
    assert occluded_edges(low, box, K, plane, 0.004) == (False, False, False, False)
    dark = depth.copy()
    dark[:, 330:340] = np.nan  # a dark cable right of the box has no depth
    assert occluded_edges(dark, box, K, plane, 0.004) == (False, False, True, False)
    at_border = np.array([0.0, 220.0, 30.0, 250.0])
    assert occluded_edges(depth, at_border, K, plane, 0.004)[0]
    assert BOX_EDGES[1] == "top"


@pytest.mark.parametrize("tilt", [0.0, 40.0, 60.0])
@pytest.mark.parametrize("cut_edge", [0, 1, 2, 3])
def test_a_head_cut_short_on_one_side_is_placed_by_its_other_edges(tilt, cut_edge):
    plane = tilted_plane(tilt)
    e1, e2 = plane_axes(plane)
    centre = plane.point + 0.01 * e1 - 0.005 * e2  # base centre on the surface
    radius, height = 0.0055, 0.004
    top = centre + height * plane.normal
    full = head_box(plane, centre, radius, height)
    box = full.copy()
    inward = np.array([1.0, 1.0, -1.0, -1.0])
    size = full[2:] - full[:2]
    box[cut_edge] += inward[cut_edge] * 0.45 * size[cut_edge % 2]  # a part in front hides 45 % of the head
    cut = tuple(k == cut_edge for k in range(4))
    # start from the box-centre estimate, as the mapper does
    ray = deproject((box[0] + box[2]) / 2 - 0.5, (box[1] + box[3]) / 2 - 0.5, 1.0, K)
    start = ray * (plane.offset_m + height) / float(plane.normal @ ray)
    placed = occluded_top_centre(box, cut, plane, height, start, K)
    assert placed is not None
    assert np.linalg.norm(placed - top) < 0.0006
    assert np.linalg.norm(placed - top) < np.linalg.norm(start - top) / 2  # better than the box centre


def test_nothing_to_correct_or_too_little_left_gives_none():
    plane = tilted_plane(30.0)
    centre = plane.point
    box = head_box(plane, centre, 0.006, 0.004)  # the radius prior's mean: two edges are enough
    top = centre + 0.004 * plane.normal
    assert occluded_top_centre(box, (False, False, False, False), plane, 0.004, top, K) is None
    assert occluded_top_centre(box, (True, True, True, False), plane, 0.004, top, K) is None
    both = occluded_top_centre(box, (True, False, False, True), plane, 0.004, top, K)
    assert both is not None and np.linalg.norm(both - top) < 0.001  # uncut box: its own edges hold


class _BarScene:
    """A level surface at z = 0 with one cylindrical head, and a bar 10 mm up whose edge overhangs it."""

    head = np.array([0.5, 0.0, 0.0])  # base centre, base frame, m
    radius, height = 0.006, 0.004  # head, m
    bar_height, bar_edge_y = 0.010, -0.009  # bar top above the surface; the bar covers y > bar_edge_y, m

    def render(self, T_base_camera: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v, u = np.mgrid[0 : k.height, 0 : k.width]
        rays = deproject(u, v, np.ones_like(u, float), k) @ T_base_camera[:3, :3].T  # [H, W, 3], depth 1
        origin = T_base_camera[:3, 3]

        def level(z: float) -> tuple[np.ndarray, np.ndarray]:
            t = (z - origin[2]) / rays[..., 2]
            return t, origin + rays * t[..., None]

        t_surface, _ = level(0.0)
        depth = np.where(t_surface > 0, t_surface, np.inf)
        rgb = np.full((k.height, k.width, 3), 60, np.uint8)
        # the head: its top disk and its side wall (the nearer root of the ray-cylinder quadratic)
        t_top, p = level(self.height)
        t_head = np.where(np.linalg.norm(p[..., :2] - self.head[:2], axis=-1) < self.radius, t_top, np.inf)
        d, o = rays[..., :2], origin[:2] - self.head[:2]
        qa, qb, qc = (d * d).sum(-1), 2 * (d * o).sum(-1), o @ o - self.radius**2
        disc = qb * qb - 4 * qa * qc
        t_wall = (-qb - np.sqrt(np.maximum(disc, 0.0))) / (2 * qa)
        z_wall = origin[2] + rays[..., 2] * t_wall
        wall = (disc > 0) & (z_wall >= 0) & (z_wall <= self.height) & (t_wall > 0)
        t_head = np.where(wall, np.minimum(t_head, t_wall), t_head)
        head = np.isfinite(t_head)
        depth[head] = t_head[head]
        rgb[head] = (220, 220, 210)
        t_bar, p = level(self.bar_height)
        bar = (p[..., 1] > self.bar_edge_y) & (np.abs(p[..., 0] - 0.5) < 0.05) & (t_bar > 0)
        depth[bar] = t_bar[bar]
        rgb[bar] = (190, 110, 60)
        return rgb, depth.astype(np.float32), head & ~bar


def test_the_mapper_places_a_head_under_a_bar_edge_by_its_uncut_edges():
    scene = _BarScene()
    # 55 deg off the axis, from the side away from the bar: the view passes under the bar's edge, which
    # hides the head's far part
    a = math.radians(55.0)
    top = scene.head + [0.0, 0.0, scene.height]
    T = look_along(np.array([0.0, -math.sin(a), math.cos(a)]), top, 0.35)
    rgb, depth, visible = scene.render(T, K)
    rows, cols = np.nonzero(visible)
    box = np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], np.float32)

    errors = {}
    for on in (False, True):
        mapper = one_view_mapper(rgb, depth, T, box, K, MapConfig(occluded_box_fit=on))
        mapper._capture_view("look_past")
        (observation,) = mapper.observations
        errors[on] = float(np.linalg.norm(observation.position_base_m - top))
    assert errors[False] > 0.0025  # the visible part's box centre lies toward the camera
    assert errors[True] < 0.001


def test_a_fit_that_runs_off_is_refused():
    plane = tilted_plane(30.0)
    centre = plane.point
    box = head_box(plane, centre, 0.006, 0.004)
    top = centre + 0.004 * plane.normal
    far = top + 0.05 * plane_axes(plane)[0]  # starting 5 cm away: the fit must move further than a head
    assert occluded_top_centre(box, (False, True, False, False), plane, 0.004, far, K) is None
    near = occluded_top_centre(box, (False, True, False, False), plane, 0.004, top + 0.003 * plane_axes(plane)[0], K)
    assert near is not None and np.linalg.norm(near - top) < 0.001


def test_a_head_height_that_cannot_be_is_refused():
    with pytest.raises(ValueError, match="occluded_head_height_m"):
        MapConfig(occluded_head_height_m=0.0)
