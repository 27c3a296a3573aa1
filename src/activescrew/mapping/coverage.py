"""Surface coverage from the captured depth, and look-past views for what stayed hidden.

The scan plan checks that each tile lies inside some image, not that nothing lies in between:
cables and busbars draped over a module cover hide the screws under them from the planned views.
After the scan, every screw-bearing surface is sampled on a grid; a sample counts as observed when
some capture saw the surface there (its measured depth reaches the surface within a tolerance),
and as hidden when every capture that had it in view measured something nearer. Candidate views
look at the hidden regions from the side (tilted off the surface normal, several azimuths); each is
scored by how many hidden samples it would see past the point cloud of everything captured so far
(a coarse z-buffer), and the best reachable one is taken. Only the captured depth and the surface
list are used, so this works on the real cell as well as in the simulator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import invert, look_along, transform_points
from activescrew.mapping.fusion import ViewRecord
from activescrew.mapping.plan import Reachable, ScanConfig, SurfacePatch, reachable_roll

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CoverageConfig:
    """Where the surfaces count as observed, and how look-past views are chosen."""

    spacing_m: float = 0.01  # grid spacing of the surface samples, m
    # depth this much nearer than the surface = something in front: below a busbar's 8-11 mm above a
    # module cover, above a cover screw's head (up to 6 mm with its washer; taller heads are detected and
    # detected_radius_m covers them; 12 mm would take a busbar for the cover it hides), m
    occlusion_tolerance_m: float = 0.006
    # a capture sees a sample only this close to its normal: fusion maps heads seen well only this
    # steeply (FusionConfig.steep_only_max_view_angle_deg), deg
    max_view_angle_deg: float = 66.0
    image_margin: float = 0.03  # ...and this far (image fraction) inside the image
    detected_radius_m: float = 0.012  # samples this close to a detection count as observed (0 = off), m
    # look-past views: angles off the surface normal; the steepest just inside
    # FusionConfig.steep_only_max_view_angle_deg (66), deg
    tilts_deg: tuple[float, ...] = (25.0, 40.0, 50.0, 60.0, 65.0)
    azimuths: int = 8  # ...at this many directions around it
    standoff_m: float = 0.38  # ...at this distance from the hidden region's centre, m
    min_gain_samples: int = 6  # a look-past view must newly see this many hidden samples (~cm^2 at 1 cm)
    zbuffer_cell_px: int = 8  # z-buffer cell of the visibility prediction, px
    cloud_voxel_m: float = 0.004  # the occluder point cloud is thinned to one point per voxel, m
    region_m: float = 0.09  # hidden samples are grouped into regions this size per tile, m
    region_radius_m: float = 0.25  # occluders and hidden samples this close to a region's centre are scored, m

    def __post_init__(self) -> None:
        if self.spacing_m <= 0 or self.standoff_m <= 0 or self.zbuffer_cell_px < 1 or self.cloud_voxel_m <= 0:
            raise ValueError("CoverageConfig: spacing_m, standoff_m, zbuffer_cell_px and cloud_voxel_m must be > 0")
        if self.occlusion_tolerance_m < 0 or self.detected_radius_m < 0:
            raise ValueError(
                "CoverageConfig: occlusion_tolerance_m and detected_radius_m must be >= 0, got "
                f"{self.occlusion_tolerance_m} and {self.detected_radius_m}"
            )
        if not 0.0 < self.max_view_angle_deg <= 90.0 or not all(0.0 <= a < 90.0 for a in self.tilts_deg):
            raise ValueError(
                "CoverageConfig: max_view_angle_deg must be in (0, 90] and tilts_deg each in [0, 90) (deg), got "
                f"{self.max_view_angle_deg} and {self.tilts_deg}"
            )
        if not 0.0 <= self.image_margin < 0.5:
            raise ValueError(f"CoverageConfig.image_margin must be in [0, 0.5), got {self.image_margin}")
        if self.azimuths < 1 or self.min_gain_samples < 1 or self.region_m <= 0 or self.region_radius_m <= 0:
            raise ValueError(
                "CoverageConfig: azimuths and min_gain_samples must be >= 1 and region_m, region_radius_m > 0 (m), got "
                f"{self.azimuths}, {self.min_gain_samples}, {self.region_m} and {self.region_radius_m}"
            )


@dataclass
class SurfaceSamples:
    """Grid points on the screw-bearing surfaces (reference frame) and what the captures saw there."""

    points_m: FloatArray  # [N, 3] sample positions, m
    normals: FloatArray  # [N, 3] unit outward surface normals
    tile: NDArray[np.int64]  # [N] index of the tile each sample lies on
    observed: NDArray[np.bool_]  # [N] some capture measured the surface here
    occluded: NDArray[np.bool_]  # [N] some capture had it in view and measured something nearer

    @property
    def hidden(self) -> NDArray[np.bool_]:
        """[N] never observed although something was in front of it in at least one capture."""
        return self.occluded & ~self.observed


def sample_surfaces(tiles: Sequence[SurfacePatch], spacing_m: float) -> SurfaceSamples:
    """A grid of samples at the cell centres of each tile, nothing observed yet: ``round(side / spacing_m)``
    cells along each side (at least 1): on a side n cells long the spacing is within ``spacing_m / (2 n)``
    of ``spacing_m`` (m)."""
    pts, nrm, idx = [], [], []
    for i, t in enumerate(tiles):
        y = np.cross(t.normal, t.x_axis)
        hx, hy = t.half_extent_m
        nx, ny = max(1, round(2 * hx / spacing_m)), max(1, round(2 * hy / spacing_m))
        a = (np.arange(nx) + 0.5) / nx * 2 * hx - hx
        b = (np.arange(ny) + 0.5) / ny * 2 * hy - hy
        A, B = np.meshgrid(a, b, indexing="ij")
        p = t.centre_m + A.reshape(-1, 1) * t.x_axis + B.reshape(-1, 1) * y  # [n, 3]
        pts.append(p)
        nrm.append(np.broadcast_to(t.normal, p.shape))
        idx.append(np.full(len(p), i, dtype=np.int64))
    if not pts:
        empty = np.zeros((0, 3))
        return SurfaceSamples(empty, empty, np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0, bool))
    n = sum(len(p) for p in pts)
    return SurfaceSamples(
        np.vstack(pts), np.vstack(nrm).astype(float), np.concatenate(idx), np.zeros(n, bool), np.zeros(n, bool)
    )


def _project(
    T_ref_camera: FloatArray, k: Intrinsics, points: FloatArray, normals: FloatArray, cfg: CoverageConfig
) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """Pixel u, v and depth z of ``points`` in this camera, and whether each is in view (margin, angle)."""
    p = transform_points(invert(T_ref_camera), points)  # [N, 3]
    z = p[:, 2]
    safe = np.where(z > 1e-6, z, 1.0)
    u = k.fx * p[:, 0] / safe + k.cx
    v = k.fy * p[:, 1] / safe + k.cy
    mu, mv = cfg.image_margin * k.width, cfg.image_margin * k.height
    facing = -(normals @ T_ref_camera[:3, 2])  # cos of the angle between the optical axis and -normal
    in_view = (
        (z > 0.1)
        & (u >= mu) & (u <= k.width - 1 - mu) & (v >= mv) & (v <= k.height - 1 - mv)
        & (facing >= math.cos(math.radians(cfg.max_view_angle_deg)))
    )
    return u, v, z, in_view


def update_coverage(samples: SurfaceSamples, views: Sequence[ViewRecord], cfg: CoverageConfig) -> None:
    """Mark samples observed / occluded from each capture's (subsampled) depth, in place."""
    for rec in views:
        u, v, z, ok = _project(rec.T_base_camera, rec.intrinsics, samples.points_m, samples.normals, cfg)
        if not ok.any():
            continue
        s = rec.depth_stride
        h, w = rec.depth_m.shape
        rows = np.clip((v[ok] // s).astype(int), 0, h - 1)
        cols = np.clip((u[ok] // s).astype(int), 0, w - 1)
        measured = np.asarray(rec.depth_m, dtype=float)[rows, cols]
        valid = np.isfinite(measured) & (measured > 0)
        nearer = valid & (measured < z[ok] - cfg.occlusion_tolerance_m)
        idx = np.flatnonzero(ok)
        samples.observed[idx[valid & ~nearer]] = True
        samples.occluded[idx[nearer]] = True


def mark_detected(samples: SurfaceSamples, positions_m: FloatArray, radius_m: float) -> None:
    """Mark samples within ``radius_m`` of a detected fastener (reference frame, m) observed, in place:
    the fastener itself stands above the surface and reads as something in front of it."""
    if radius_m <= 0 or not len(positions_m) or not len(samples.points_m):
        return
    p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    for chunk in np.array_split(np.arange(len(p)), max(1, len(p) // 256)):
        d = np.linalg.norm(samples.points_m[:, None, :] - p[None, chunk, :], axis=2)  # [N, c]
        samples.observed |= (d < radius_m).any(axis=1)


def occluder_cloud(views: Sequence[ViewRecord], voxel_m: float) -> FloatArray:
    """[M, 3] every captured depth point in the reference frame, one per ``voxel_m`` voxel, m."""
    clouds = []
    for rec in views:
        d = np.asarray(rec.depth_m, dtype=float)
        s = rec.depth_stride
        r, c = np.nonzero(np.isfinite(d) & (d > 0))
        if not len(r):
            continue
        z = d[r, c]
        k = rec.intrinsics
        u, v = c * s + (s - 1) / 2, r * s + (s - 1) / 2
        p = np.column_stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z])
        clouds.append(transform_points(rec.T_base_camera, p))
    if not clouds:
        return np.zeros((0, 3))
    cloud = np.vstack(clouds)
    keys = np.floor(cloud / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]  # one int per voxel: 1-D unique is fast
    _, first = np.unique(flat, return_index=True)
    return cloud[np.sort(first)]


def predicted_visible(
    T_ref_camera: FloatArray,
    k: Intrinsics,
    points: FloatArray,
    normals: FloatArray,
    cloud: FloatArray,
    cfg: CoverageConfig,
) -> NDArray[np.bool_]:
    """[N] points this camera would see: in view and not behind a cloud point (coarse z-buffer)."""
    u, v, z, ok = _project(T_ref_camera, k, points, normals, cfg)
    out = np.zeros(len(points), bool)
    idx = np.flatnonzero(ok)
    if not len(idx):
        return out
    cell = cfg.zbuffer_cell_px
    gw, gh = math.ceil(k.width / cell), math.ceil(k.height / cell)
    query = (v[idx] // cell).astype(int) * gw + (u[idx] // cell).astype(int)  # the points' z-buffer cells
    zbuf = np.full(gw * gh, np.inf)
    if len(cloud):
        qx, qy, qz = transform_points(invert(T_ref_camera), cloud).T  # [M] each
        # masks on the columns, not rows taken out of [M, 3]: selecting rows copies them, 5x slower here
        front = qz > 0.05
        safe = np.where(front, qz, 1.0)
        cu = k.fx * qx / safe + k.cx
        cv = k.fy * qy / safe + k.cy
        inside = front & (cu >= 0) & (cu < k.width) & (cv >= 0) & (cv < k.height)
        # u, v >= 0 here, so truncating first and dividing as integers gives floor(u / cell), as u // cell
        # does on the floats (3x slower)
        flat = (cv[inside].astype(np.intp) // cell) * gw + cu[inside].astype(np.intp) // cell
        # only the points' cells are read: the z-buffer is filled there alone (np.minimum.at is ~60 ns a point)
        wanted = np.zeros(gw * gh, bool)
        wanted[query] = True
        keep = wanted[flat]
        np.minimum.at(zbuf, flat[keep], qz[inside][keep])
    out[idx] = zbuf[query] >= z[idx] - cfg.occlusion_tolerance_m
    return out


def look_past_candidates(
    samples: SurfaceSamples, tiles: Sequence[SurfacePatch], cfg: CoverageConfig, min_standoff_m: float = 0.0
) -> list[tuple[FloatArray, list[FloatArray]]]:
    """Per hidden region (``region_m`` squares of a tile): its centre (m) and camera poses
    (reference frame, roll free) looking at it from the side, none closer than ``min_standoff_m`` (m) to
    the tile's plane (``SafetyLimits.min_standoff_m``)."""
    hidden = samples.hidden
    out: list[tuple[FloatArray, list[FloatArray]]] = []
    for i in np.unique(samples.tile[hidden]):
        t = tiles[int(i)]
        idx = np.flatnonzero(hidden & (samples.tile == i))
        d = samples.points_m[idx] - t.centre_m  # [n, 3]
        cells = np.floor(np.column_stack([d @ t.x_axis, d @ np.cross(t.normal, t.x_axis)]) / cfg.region_m)
        _, region = np.unique(cells, axis=0, return_inverse=True)
        region = region.reshape(-1)
        for r in range(int(region.max()) + 1):
            members = idx[region == r]
            if len(members) >= cfg.min_gain_samples:
                centre = samples.points_m[members].mean(axis=0)
                out.append((centre, _side_views(t, centre, cfg, min_standoff_m)))
    return out


def _side_views(
    t: SurfacePatch, centre: FloatArray, cfg: CoverageConfig, min_standoff_m: float = 0.0
) -> list[FloatArray]:
    """Camera poses looking at ``centre`` on tile t from ``cfg.tilts_deg`` off its normal, ``cfg.azimuths`` around,
    leaving out the tilts that bring the camera closer than ``min_standoff_m`` (m) to the tile's plane."""
    e1 = np.cross(t.normal, t.x_axis)
    poses = []
    for tilt in cfg.tilts_deg:
        a = math.radians(tilt)
        if cfg.standoff_m * math.cos(a) < min_standoff_m:
            continue
        for j in range(cfg.azimuths):
            phi = 2 * math.pi * j / cfg.azimuths
            d = math.cos(a) * t.normal + math.sin(a) * (math.cos(phi) * t.x_axis + math.sin(phi) * e1)
            poses.append(look_along(d, centre, cfg.standoff_m))
    return poses


def next_look_past_view(
    samples: SurfaceSamples,
    tiles: Sequence[SurfacePatch],
    views: Sequence[ViewRecord],
    intrinsics: Intrinsics,
    reachable: Reachable,
    cfg: CoverageConfig,
    scan: ScanConfig | None = None,
    T_ref_base: FloatArray | None = None,
    floor_z_m: float = -math.inf,
    exclude: Sequence[FloatArray] = (),
    min_standoff_m: float = 0.0,
) -> tuple[FloatArray, int] | None:
    """The reachable view (T_ref_camera) that would newly see most hidden samples, and how many; or None.

    ``T_ref_base`` is the robot base position taking the view (identity: where the robot stands);
    views lower than ``floor_z_m`` (reference frame, m) and views like one in ``exclude`` (tried
    already) are not considered, nor views closer than ``min_standoff_m`` (m; ``SafetyLimits.min_standoff_m``)
    to the surface they look at.
    """
    hidden = samples.hidden
    if int(hidden.sum()) < cfg.min_gain_samples:
        return None
    base = np.eye(4) if T_ref_base is None else np.asarray(T_ref_base, dtype=float)
    scan_cfg = scan or ScanConfig()
    cloud = occluder_cloud(views, cfg.cloud_voxel_m)
    best: tuple[FloatArray, int] | None = None
    for centre, poses in look_past_candidates(samples, tiles, cfg, min_standoff_m):
        # a view at the standoff sees little beyond the region: score only what lies near it
        near_cloud = cloud[np.linalg.norm(cloud - centre, axis=1) < cfg.region_radius_m]
        near = hidden & (np.linalg.norm(samples.points_m - centre, axis=1) < cfg.region_radius_m)
        pts, nrm = samples.points_m[near], samples.normals[near]
        for T0 in poses:
            if T0[2, 3] < floor_z_m or any(_same_view(T0, T) for T in exclude):
                continue
            # the roll changes only what falls near the image's short sides: rank unrolled, then confirm
            gain = int(predicted_visible(T0, intrinsics, pts, nrm, near_cloud, cfg).sum())
            if gain < cfg.min_gain_samples or (best is not None and gain <= best[1]):
                continue
            T = reachable_roll(T0, base, scan_cfg, reachable)
            if T is None:
                continue
            gain = int(predicted_visible(T, intrinsics, pts, nrm, near_cloud, cfg).sum())
            if gain >= cfg.min_gain_samples and (best is None or gain > best[1]):
                best = (T, gain)
    return best


def _same_view(a: FloatArray, b: FloatArray, position_m: float = 0.02, angle_deg: float = 5.0) -> bool:
    """Two camera poses that differ only by a roll and a little else."""
    close = float(np.linalg.norm(a[:3, 3] - b[:3, 3])) < position_m
    return close and float(a[:3, 2] @ b[:3, 2]) > math.cos(math.radians(angle_deg))
