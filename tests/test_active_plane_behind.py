"""A head below the plane RANSAC took (a plate or busbar around it): the refit on the plane behind."""

import math

import numpy as np
import pytest

from activescrew.active.localize import fit_screw, refit_plane_behind
from activescrew.geometry.camera import Intrinsics, deproject
from activescrew.geometry.transforms import angle_between, look_along, transform_points
from activescrew.mapping.scan import MapConfig

from .active_fakes import one_view_mapper

K = Intrinsics(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5)


class _RecessScene:
    """A head on a floor at z = 0 in a round recess of a plate whose top is ``plate_m`` higher."""

    head = np.array([0.5, 0.0, 0.0])  # base centre, base frame, m

    def __init__(self, plate_m: float = 0.02, recess_radius_m: float = 0.009, head_height_m: float = 0.0045,
                 head_radius_m: float = 0.006) -> None:
        self.plate, self.recess, self.height, self.radius = plate_m, recess_radius_m, head_height_m, head_radius_m

    @property
    def top(self) -> np.ndarray:
        return self.head + [0.0, 0.0, self.height]

    def render(self, T_base_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB, z-depth (m) and the head's mask seen from ``T_base_camera``."""
        v, u = np.mgrid[0 : K.height, 0 : K.width]
        rays = deproject(u, v, np.ones_like(u, float), K) @ T_base_camera[:3, :3].T  # [H, W, 3], depth 1
        origin = T_base_camera[:3, 3]
        d, o = rays[..., :2], origin[:2] - self.head[:2]

        def level(z: float) -> tuple[np.ndarray, np.ndarray]:
            t = (z - origin[2]) / rays[..., 2]
            return t, np.linalg.norm(origin[:2] + rays[..., :2] * t[..., None] - self.head[:2], axis=-1)

        def wall(radius: float, low: float, high: float, far: bool) -> np.ndarray:
            qa, qb, qc = (d * d).sum(-1), 2 * (d * o).sum(-1), o @ o - radius**2
            disc = qb * qb - 4 * qa * qc
            t = (-qb + (1 if far else -1) * np.sqrt(np.maximum(disc, 0.0))) / (2 * qa)
            z = origin[2] + rays[..., 2] * t
            return np.where((disc > 0) & (z >= low) & (z <= high) & (t > 0), t, np.inf)

        t_plate, r = level(self.plate)
        t_plate = np.where(r > self.recess, t_plate, np.inf)
        t_floor, r = level(0.0)
        t_floor = np.where(r <= self.recess, t_floor, np.inf)
        t_top, r = level(self.height)
        t_head = np.minimum(np.where(r < self.radius, t_top, np.inf), wall(self.radius, 0.0, self.height, False))
        t_recess_wall = wall(self.recess, 0.0, self.plate, True)
        stack = np.stack([t_plate, t_floor, t_recess_wall, t_head])  # [4, H, W]
        first = stack.argmin(0)
        depth = stack.min(0)
        rgb = np.array([[70, 70, 75], [55, 55, 60], [50, 50, 50], [220, 220, 210]], np.uint8)[first]
        head = (first == 3) & np.isfinite(depth)
        return rgb, np.where(np.isfinite(depth), depth, 0.0).astype(np.float32), head


def _view(scene: _RecessScene, tilt_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    a = math.radians(tilt_deg)
    T = look_along(np.array([0.0, -math.sin(a), math.cos(a)]), scene.top, 0.35)
    rgb, depth, head = scene.render(T)
    rows, cols = np.nonzero(head)
    box = np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], float)
    return T, rgb, depth, box


@pytest.mark.parametrize("tilt", [0.0, 10.0])
def test_a_head_in_a_recess_is_placed_on_the_floor_behind_the_plate(tilt):
    scene = _RecessScene()
    T, rgb, depth, box = _view(scene, tilt)
    fit = fit_screw(rgb, depth, box, K)
    assert fit.head_height_points == 0  # the plate holds most of the crop: the head lies under its plane
    refit = refit_plane_behind(fit, depth, box, K)
    assert refit is not None
    floor_normal = np.linalg.inv(T)[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert math.degrees(angle_between(refit.plane.normal, floor_normal)) < 2.0  # a crescent of floor at 10 deg
    assert refit.head_height_m == pytest.approx(scene.height, abs=0.0005)
    assert refit.head_height_points > 0
    # the box-centre ray meets the head's top plane near its centre (seen straight on: at it)
    top_camera = transform_points(np.linalg.inv(T), scene.top)
    assert np.linalg.norm(refit.top_centre_m - top_camera) < (0.0005 if tilt == 0.0 else 0.0015)


def test_nothing_is_refitted_without_cause_or_without_support():
    open_floor = _RecessScene(plate_m=0.0001, recess_radius_m=0.0)  # a head on open ground
    _, rgb, depth, box = _view(open_floor, 0.0)
    fit = fit_screw(rgb, depth, box, K)
    assert fit.head_height_points > 0
    assert refit_plane_behind(fit, depth, box, K) is None  # the first plane is under the head already

    scene = _RecessScene()
    _, rgb, depth, box = _view(scene, 0.0)
    fit = fit_screw(rgb, depth, box, K)
    no_head_depth = depth.copy()
    x1, y1, x2, y2 = box.astype(int)
    no_head_depth[y1:y2, x1:x2][rgb[y1:y2, x1:x2, 0] > 200] = 0.0  # a shiny head with no depth on it
    assert refit_plane_behind(fit, no_head_depth, box, K) is None
    assert refit_plane_behind(fit, depth, box, K, min_points=100_000) is None  # too few points behind
    assert refit_plane_behind(fit, depth, box, K, height_range_m=(0.006, 0.015)) is None  # too low a head

    snug = _RecessScene(recess_radius_m=0.0061)  # the recess hugs the head: hardly any floor shows
    _, rgb, depth, box = _view(snug, 0.0)
    fit = fit_screw(rgb, depth, box, K)
    assert fit.head_height_points == 0
    assert refit_plane_behind(fit, depth, box, K) is None


def _mapper_estimate(scene: _RecessScene, tilt: float, config: MapConfig, depth_edit=None):
    T, rgb, depth, box = _view(scene, tilt)
    if depth_edit is not None:
        depth = depth_edit(depth, box)

    mapper = one_view_mapper(rgb, depth, T, box, K, config)
    mapper._capture_view("look_past")
    (observation,) = mapper.observations
    return observation


def test_the_mapper_places_a_recessed_head_on_the_plane_behind():
    scene = _RecessScene()
    on = _mapper_estimate(scene, 10.0, MapConfig())
    off = _mapper_estimate(scene, 10.0, MapConfig(plane_behind=False))
    assert np.linalg.norm(off.position_base_m - scene.top) > 0.01  # placed on the plate's plane
    assert off.head_height_m is None and off.truncated
    assert np.linalg.norm(on.position_base_m - scene.top) < 0.0015
    assert on.head_height_m == pytest.approx(scene.height, abs=0.0005)
    assert math.degrees(angle_between(on.axis_base, np.array([0.0, 0.0, 1.0]))) < 2.0


def test_the_mapper_keeps_the_first_plane_when_the_box_depth_agrees_with_it():
    def head_at_plate_level(depth: np.ndarray, box: np.ndarray) -> np.ndarray:
        x1, y1, x2, y2 = box.astype(int)
        out = depth.copy()
        out[y1:y2, x1:x2] -= 0.0145  # the box's depth now puts the head 1 mm under the plate's top
        return out

    scene = _RecessScene()
    kept = _mapper_estimate(scene, 0.0, MapConfig(), head_at_plate_level)
    assert kept.head_height_m is None  # no refit: the first estimate agreed with the depth in the box
