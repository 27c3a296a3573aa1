"""Gaps in the screw patterns of the map, and views aimed at them.

Covers, lids and brackets are fastened in rectangular patterns: four corners, often with the middle of
two opposite edges. A screw hidden under a busbar or cable leaves a gap in its pattern that the map
can see: three screws of one class on one plane, at a right angle, predict the fourth. After the
look-past views each such gap with no map screw near it gets one view, from the side the captured
depth leaves most open (``gap_view``). The prediction only chooses where to look: a screw enters the
map only when a view detects it. Only the map and the captured depth are used, so this runs the same
on the real cell.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import look_along
from activescrew.mapping.coverage import CoverageConfig, predicted_visible
from activescrew.mapping.plan import Reachable, ScanConfig, reachable_roll

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PatternConfig:
    """Which gaps in the map's screw patterns get a view, and how that view is chosen."""

    views: int = 6  # at most this many views at pattern gaps per pack (0: off)
    min_side_m: float = 0.03  # a pattern's sides are at least this long (closer screws are no pattern), m
    max_side_m: float = 0.6  # ...and at most this long (a module cover of the largest packs), m
    right_angle_tol_deg: float = 3.0  # the two sides meet at 90 deg within this, deg
    plane_tol_m: float = 0.004  # the three screws lie on one plane within this (along the axis), m
    axis_tol_deg: float = 10.0  # ...and their axes agree within this, deg
    gap_radius_m: float = 0.010  # a predicted position with a map screw (any class) this close is no gap, m
    # a gap view's detections farther than this from every gap are kept out of the map (they still excuse
    # misses): it looks past a bar, and heads it sees elsewhere under that bar are placed on the bar, m
    keep_radius_m: float = 0.02
    # the captured depth must hold a point this close to the gap across the axis (the surface, or a part
    # over it): a corner predicted off the pack's edge has nothing there, m
    support_radius_m: float = 0.02
    support_above_m: float = 0.05  # ...from this far above the gap along its axis, m
    support_below_m: float = 0.008  # ...to this far below it, m
    # the gap must look hidden: the captured depth within support_radius_m of it holds a point at least
    # this far above its top (a busbar or cable over it), or nothing near it at all; a gap seen open is
    # surface without a screw, m
    occluder_min_m: float = 0.003
    # the rectangle's inside must be one surface: of the points on a grid inside it that the captured
    # depth covers (a point within interior_radius_m across the axis), at least this share has depth no
    # lower than surface_below_m under the heads' tops (the plane of their bases, or parts over it), -
    min_interior_on_plane: float = 0.6
    surface_below_m: float = 0.009  # ...that plane: at most this far under the tops along the axis, m
    interior_radius_m: float = 0.008  # ...and the grid point's reach across the axis, m
    disc_radius_m: float = 0.006  # the view is scored on points of a head this wide at the gap, m
    min_visible: float = 0.25  # the chosen view must see at least this share of them, -
    tilts_deg: tuple[float, ...] = (0.0, 25.0, 40.0, 50.0, 60.0, 65.0)  # view directions off the axis, deg
    azimuths: int = 8  # ...at this many turns about it
    standoff_m: float = 0.38  # ...from this distance to the gap, m (the look-past views')
    # a head point is hidden when a captured point lies this close to its ray to the camera (the cloud
    # holds every 4th depth pixel in 4 mm voxels: about 3 mm apart at 0.4 m), m
    ray_radius_m: float = 0.0025
    # ...between this far from the point (the surface at the head's foot is not in the way; a bar resting
    # on the head is: its top stands 3 mm over the head's) and this far (nearly to the camera: a module
    # 7 cm taller than a cover 11 cm beside it blocks a 60 deg view 13 cm along the ray), m
    ray_span_m: tuple[float, float] = (0.0015, 0.35)

    def __post_init__(self) -> None:
        if self.views < 0 or self.azimuths < 1:
            raise ValueError(
                f"PatternConfig: views must be >= 0 and azimuths >= 1, got {self.views} and {self.azimuths}"
            )
        if self.ray_radius_m <= 0 or not 0 <= self.ray_span_m[0] < self.ray_span_m[1]:
            raise ValueError(
                "PatternConfig: ray_radius_m must be > 0 and ray_span_m (near, far) with 0 <= near < far (m), got "
                f"{self.ray_radius_m} and {self.ray_span_m}"
            )
        if not 0 < self.min_side_m < self.max_side_m:
            raise ValueError(
                f"PatternConfig: need 0 < min_side_m < max_side_m (m), got {self.min_side_m} and {self.max_side_m}"
            )
        positive = (self.plane_tol_m, self.gap_radius_m, self.keep_radius_m, self.support_radius_m, self.disc_radius_m,
                    self.standoff_m)
        if min(positive) <= 0 or self.support_above_m < 0 or self.support_below_m < 0:
            raise ValueError(
                "PatternConfig: plane_tol_m, gap_radius_m, keep_radius_m, support_radius_m, disc_radius_m and "
                "standoff_m must be "
                "> 0 and support_above_m, support_below_m >= 0 (m)"
            )
        if not 0 < self.right_angle_tol_deg < 45 or not 0 < self.axis_tol_deg < 90:
            raise ValueError(
                "PatternConfig: right_angle_tol_deg must be in (0, 45) and axis_tol_deg in (0, 90) (deg), got "
                f"{self.right_angle_tol_deg} and {self.axis_tol_deg}"
            )
        if not 0 < self.min_visible <= 1 or not all(0 <= t < 90 for t in self.tilts_deg):
            raise ValueError(
                "PatternConfig: min_visible must be in (0, 1] and tilts_deg each in [0, 90) (deg), got "
                f"{self.min_visible} and {self.tilts_deg}"
            )


@dataclass(frozen=True)
class PatternGap:
    """A position where three map screws predict a fourth that the map lacks."""

    position_m: FloatArray  # [3] predicted top centre, reference frame, m
    axis: FloatArray  # [3] unit axis: the mean of the three screws'
    class_name: str  # the three screws' class
    support: tuple[int, int, int]  # indices of the corner screw and its two neighbours


def pattern_gaps(
    positions_m: FloatArray, axes: FloatArray, classes: Sequence[str], cfg: PatternConfig
) -> list[PatternGap]:
    """Fourth corners of the rectangles three map screws form (same class, one plane, a right angle)
    with no map screw within ``gap_radius_m``; one gap per position (m, reference frame)."""
    p = np.asarray(positions_m, dtype=float).reshape(-1, 3)  # [N, 3]
    a = np.asarray(axes, dtype=float).reshape(-1, 3)
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)  # [N, 3]
    if len(classes) != len(p) or len(a) != len(p):
        raise ValueError(f"pattern_gaps: {len(p)} positions, {len(a)} axes and {len(classes)} classes")
    names = np.asarray(classes)
    cos_axis = math.cos(math.radians(cfg.axis_tol_deg))
    max_cos_corner = math.sin(math.radians(cfg.right_angle_tol_deg))
    gaps: list[PatternGap] = []
    for j in range(len(p)):
        d = p - p[j]  # [N, 3]
        length = np.linalg.norm(d, axis=1)
        near = np.flatnonzero(
            (names == names[j])
            & (a @ a[j] >= cos_axis)
            & (np.abs(d @ a[j]) <= cfg.plane_tol_m)
            & (length >= cfg.min_side_m)
            & (length <= cfg.max_side_m)
        )
        for x in range(len(near)):
            for y in range(x + 1, len(near)):
                i, k = int(near[x]), int(near[y])
                if abs(float(d[i] @ d[k])) > max_cos_corner * length[i] * length[k]:
                    continue
                q = p[j] + d[i] + d[k]
                if np.min(np.linalg.norm(p - q, axis=1)) <= cfg.gap_radius_m:
                    continue
                if any(np.linalg.norm(g.position_m - q) <= cfg.gap_radius_m for g in gaps):
                    continue
                axis = a[j] + a[i] + a[k]
                gaps.append(PatternGap(q, axis / np.linalg.norm(axis), str(names[j]), (j, i, k)))
    return gaps


def supported(gap: PatternGap, cloud_m: FloatArray, cfg: PatternConfig) -> bool:
    """Whether the captured point cloud (reference frame, m) has a point over or at the gap: the
    surface it would stand on, or a part above it."""
    if not len(cloud_m):
        return False
    along, across = _along_across(cloud_m, gap.position_m, gap.axis)
    return bool(np.any((across <= cfg.support_radius_m) & (along <= cfg.support_above_m)
                       & (along >= -cfg.support_below_m)))


def _along_across(cloud_m: FloatArray, origin_m: FloatArray, axis: FloatArray) -> tuple[FloatArray, FloatArray]:
    d = np.asarray(cloud_m, dtype=float) - origin_m  # [M, 3]
    along = d @ axis
    return along, np.linalg.norm(d - along[:, None] * axis, axis=1)


def looks_hidden(gap: PatternGap, cloud_m: FloatArray, cfg: PatternConfig) -> bool:
    """Whether the captured depth (reference frame, m) leaves the gap hidden: a part over it, or no depth
    near it. A gap the captures saw open shows surface without a screw."""
    if not len(cloud_m):
        return True
    along, across = _along_across(cloud_m, gap.position_m, gap.axis)
    near = across <= cfg.support_radius_m
    if not near.any():
        return True
    return bool(np.any(near & (along >= cfg.occluder_min_m) & (along <= cfg.support_above_m)))


def one_surface(gap: PatternGap, positions_m: FloatArray, cloud_m: FloatArray, cfg: PatternConfig) -> bool:
    """Whether the rectangle of ``gap.support`` and the gap encloses one surface in the captured depth
    (reference frame, m): a rectangle spanning two parts at other heights (two flanges across the modules
    between them) does not."""
    j, i, k = gap.support
    p = np.asarray(positions_m, dtype=float)
    a, b = p[i] - p[j], p[k] - p[j]
    grid = np.linspace(0.15, 0.85, 5)
    pts = np.array([p[j] + u * a + v * b for u in grid for v in grid])  # [25, 3] at the heads' tops
    lo, hi = pts.min(axis=0) - 0.05, pts.max(axis=0) + 0.05
    cloud = np.asarray(cloud_m, dtype=float).reshape(-1, 3)
    near_cloud = cloud[np.all((cloud >= lo) & (cloud <= hi), axis=1)]
    known = on = 0
    for x in pts:
        along, across = _along_across(near_cloud, x, gap.axis)
        close = across <= cfg.interior_radius_m
        if not close.any():
            continue
        known += 1
        on += bool(np.any(close & (along >= -cfg.surface_below_m)))
    return known > 0 and on >= cfg.min_interior_on_plane * known


def _head_points(gap: PatternGap, radius_m: float) -> FloatArray:
    """[29, 3] points on a head at the gap: its top centre, a ring on its top, and two rings round its
    side (1 and 2 mm below the top: the lowest heads stand 3 mm), m. A head under a bar shows only its
    side, and only sideways."""
    e1 = np.cross(gap.axis, [1.0, 0.0, 0.0] if abs(gap.axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(gap.axis, e1)
    pts = [gap.position_m]
    for r, drop in ((radius_m / 2, 0.0), (radius_m, 0.001), (radius_m, 0.002)):
        for t in np.arange(4 if drop == 0.0 else 12) * 2 * math.pi / (4 if drop == 0.0 else 12):
            pts.append(gap.position_m + r * (math.cos(t) * e1 + math.sin(t) * e2) - drop * gap.axis)
    return np.array(pts)


def open_share(head_m: FloatArray, camera_m: FloatArray, cloud_m: FloatArray, cfg: PatternConfig) -> float:
    """Share of the head points (m) whose straight ray to the camera position (m) passes no captured
    point (reference frame, m) within ``ray_radius_m``, counted from ``ray_span_m[0]`` to ``ray_span_m[1]``
    along the ray."""
    if not len(cloud_m):
        return 1.0
    cloud_m = _near_rays(head_m, camera_m, cloud_m, cfg)
    u = camera_m - head_m
    u /= np.linalg.norm(u, axis=1, keepdims=True)  # [H, 3] towards the camera
    d = cloud_m[None, :, :] - head_m[:, None, :]  # [H, M, 3]
    t = np.einsum("hmk,hk->hm", d, u)  # [H, M] along each ray
    off2 = np.einsum("hmk,hmk->hm", d, d) - t * t  # squared distance off the ray
    blocked = (t > cfg.ray_span_m[0]) & (t < cfg.ray_span_m[1]) & (off2 < cfg.ray_radius_m**2)
    return float(1.0 - blocked.any(axis=1).mean())


def _near_rays(head_m: FloatArray, camera_m: FloatArray, cloud_m: FloatArray, cfg: PatternConfig) -> FloatArray:
    """The cloud points (m) that can block a ray from a head point to the camera: those within the head's
    radius plus ``ray_radius_m`` of the segment from the head's centre to the camera (every ray lies
    inside that cylinder), so that ``open_share`` compares each ray with these alone."""
    centre = head_m.mean(axis=0)
    axis = camera_m - centre
    length = float(np.linalg.norm(axis))
    axis = axis / length
    radius = float(np.max(np.linalg.norm(head_m - centre, axis=1))) + cfg.ray_radius_m
    d = np.asarray(cloud_m, dtype=float) - centre  # [M, 3]
    t = d @ axis
    off2 = np.einsum("mk,mk->m", d, d) - t * t
    return cloud_m[(t > -radius) & (t < length + radius) & (off2 < radius * radius)]


def gap_view(
    gap: PatternGap,
    cloud_m: FloatArray,
    intrinsics: Intrinsics,
    reachable: Reachable,
    cfg: PatternConfig,
    scan: ScanConfig | None = None,
    T_ref_base: FloatArray | None = None,
    floor_z_m: float = -math.inf,
    min_standoff_m: float = 0.0,
    coverage: CoverageConfig | None = None,
) -> tuple[FloatArray, float] | None:
    """The reachable view (T_ref_camera) whose rays to the head at the gap pass the captured point cloud
    (reference frame, m) best, and the share of head points it sees; the least tilted among equals.
    None when no view sees ``min_visible`` of them. Views lower than ``floor_z_m`` or closer than
    ``min_standoff_m`` to the gap's plane (m; ``SafetyLimits.min_standoff_m``) are left out; the head must
    lie inside the image (``coverage``'s margin and steepest view)."""
    head = _head_points(gap, cfg.disc_radius_m)  # [29, 3]
    normals = np.broadcast_to(gap.axis, head.shape)
    reach = cfg.ray_span_m[1] + cfg.disc_radius_m
    cloud = np.asarray(cloud_m, dtype=float).reshape(-1, 3)
    near_cloud = cloud[np.linalg.norm(cloud - gap.position_m, axis=1) < reach]
    e1 = np.cross(gap.axis, [0.0, 0.0, 1.0] if abs(gap.axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(gap.axis, e1)
    base = np.eye(4) if T_ref_base is None else np.asarray(T_ref_base, dtype=float)
    cov = coverage or CoverageConfig()
    scored: list[tuple[float, float, FloatArray]] = []
    for tilt in cfg.tilts_deg:
        t = math.radians(tilt)
        if cfg.standoff_m * math.cos(t) < min_standoff_m:
            continue
        for j in range(cfg.azimuths if tilt > 0 else 1):
            phi = 2 * math.pi * j / cfg.azimuths
            direction = math.cos(t) * gap.axis + math.sin(t) * (math.cos(phi) * e1 + math.sin(phi) * e2)
            T0 = look_along(direction, gap.position_m, cfg.standoff_m)
            if T0[2, 3] < floor_z_m:
                continue
            # in the image and not too steep: the visibility test with nothing in the way
            if not predicted_visible(T0, intrinsics, head, normals, np.zeros((0, 3)), cov).all():
                continue
            share = open_share(head, T0[:3, 3], near_cloud, cfg)
            if share >= cfg.min_visible:
                scored.append((share, tilt, T0))
    # most of the head first, then the least tilted: fusion trusts views near the axis most
    for share, _, T0 in sorted(scored, key=lambda s: (-s[0], s[1])):
        T = reachable_roll(T0, base, scan or ScanConfig(), reachable)
        if T is not None:
            return T, share
    return None
