"""The pack's bounding box from one coarse depth view: what the scan plan needs when no box is given.

The camera looks down at the pack from high enough to see all of it with some table around it. The
table is the lowest near-horizontal plane in view (RANSAC, ``activescrew.geometry.plane``); the pack
is the largest connected region that rises above it. The box is axis-aligned in the base frame, from
the table up to the pack's highest point, grown by a margin.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.geometry.camera import Intrinsics, deproject, valid_depth_mask
from activescrew.geometry.plane import PlaneFitError, fit_plane_ransac
from activescrew.geometry.transforms import check_transform, transform_points

FloatArray = NDArray[np.float64]


class PackExtentError(ValueError):
    """The view does not show a whole pack standing on a table."""


@dataclass(frozen=True)
class PackExtentConfig:
    """How the coarse view is read."""

    min_height_m: float = 0.012  # points this far above the table plane belong to the pack, m
    table_band_m: float = 0.03  # the table is sought among points this close to the lowest ones, m
    plane_threshold_m: float = 0.004  # RANSAC inlier distance of the table plane (D435 noise near 1 m), m
    max_table_tilt_deg: float = 10.0  # the table's normal is this close to the base +z axis, deg
    min_region_fraction: float = 0.02  # the pack covers at least this fraction of the valid pixels, -
    merge_gap_m: float = 0.04  # raised regions closer than this are parts of one pack, m
    border_px: int = 4  # a pack region this close to the image border runs out of the view, px
    margin_m: float = 0.02  # the box grows by this on each side and above, m
    top_percentile: float = 99.5  # the pack's top is this percentile of its heights (drops flying pixels), %
    min_depth_m: float = 0.2  # depth outside [min_depth_m, max_depth_m] is ignored, m
    max_depth_m: float = 3.0

    def __post_init__(self) -> None:
        if self.min_height_m <= 0 or self.table_band_m <= 0 or self.plane_threshold_m <= 0 or self.margin_m < 0:
            raise ValueError("PackExtentConfig: heights, band and threshold must be > 0 and the margin >= 0 (m)")
        if not 0 < self.min_region_fraction < 1 or not 50 < self.top_percentile <= 100:
            raise ValueError("PackExtentConfig: min_region_fraction in (0, 1), top_percentile in (50, 100]")
        if not 0.0 <= self.max_table_tilt_deg <= 90.0:
            raise ValueError(
                f"PackExtentConfig.max_table_tilt_deg must be in [0, 90] deg, got {self.max_table_tilt_deg}"
            )
        if self.merge_gap_m < 0 or self.border_px < 0:
            raise ValueError(
                f"PackExtentConfig: merge_gap_m (m) and border_px (px) must be >= 0, got {self.merge_gap_m} and "
                f"{self.border_px}"
            )
        if not 0.0 <= self.min_depth_m < self.max_depth_m:
            raise ValueError(
                "PackExtentConfig: need 0 <= min_depth_m < max_depth_m (m), got "
                f"{self.min_depth_m} and {self.max_depth_m}"
            )


@dataclass(frozen=True)
class PackExtent:
    """The pack's axis-aligned bounding box in the base frame and how it was found."""

    lo_m: FloatArray  # [3] box minimum (x, y, z), base frame, m
    hi_m: FloatArray  # [3] box maximum, base frame, m
    table_z_m: float  # height of the table plane below the pack's centre, base frame, m
    table_tilt_deg: float  # angle between the table's normal and base +z, deg
    pack_pixels: int  # pixels of the pack region in the view

    def describe(self) -> str:
        lo, hi = (", ".join(f"{v:.3f}" for v in a) for a in (self.lo_m, self.hi_m))
        return (f"pack box from the view: min ({lo}) m, max ({hi}) m; table at z = {self.table_z_m:.3f} m, "
                f"tilted {self.table_tilt_deg:.1f} deg; {self.pack_pixels} pack pixels")

    def as_flag(self) -> str:
        """The same box as a ``--pack-box`` value."""
        return ",".join(f"{v:.3f}" for v in (*self.lo_m, *self.hi_m))


def pack_box_from_view(
    depth_m: ArrayLike,
    intrinsics: Intrinsics,
    T_base_camera: ArrayLike,
    config: PackExtentConfig | None = None,
) -> PackExtent:
    """The pack's bounding box (base frame, m) from one depth image (m, 0 = none) taken at ``T_base_camera``.

    Raises PackExtentError, saying why, when no table is found, nothing rises above it, or the pack runs
    out of the image (then the box would be cut: raise the camera or give the box by hand).
    """
    cfg = config or PackExtentConfig()
    T = check_transform(T_base_camera, "T_base_camera")
    d = np.asarray(depth_m, dtype=float)
    if d.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"pack_box_from_view: depth is {d.shape}, intrinsics say {(intrinsics.height, intrinsics.width)}"
        )
    valid = valid_depth_mask(d, cfg.min_depth_m, cfg.max_depth_m)
    n_valid = int(valid.sum())
    if n_valid < 1000:
        raise PackExtentError(f"the view has only {n_valid} depth pixels within {cfg.min_depth_m}-{cfg.max_depth_m} m")
    v, u = np.nonzero(valid)
    points = transform_points(T, deproject(u, v, d[v, u], intrinsics).reshape(-1, 3))  # [N, 3] base frame

    normal, offset, tilt = _table_plane(points, cfg)
    height = points @ normal - offset  # [N] above the table, m
    above = np.zeros(d.shape, dtype=np.uint8)
    above[v[height > cfg.min_height_m], u[height > cfg.min_height_m]] = 1
    raised = cv2.morphologyEx(above, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    # Parts of one pack can look apart (a dark wall without depth, a gap between modules): regions
    # closer than merge_gap_m count as one.
    gap_px = int(np.ceil(cfg.merge_gap_m * intrinsics.fx / float(np.median(d[v, u]))))
    joined = cv2.morphologyEx(raised, cv2.MORPH_CLOSE, np.ones((2 * gap_px + 1, 2 * gap_px + 1), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(joined, connectivity=8)
    if count < 2:
        raise PackExtentError(
            f"nothing rises more than {cfg.min_height_m * 1000:.0f} mm above the lowest plane in view (the table, "
            "or the pack's top when no table is in view: then move the camera higher)"
        )
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region_area = int(stats[largest, cv2.CC_STAT_AREA])
    if region_area < cfg.min_region_fraction * n_valid:
        raise PackExtentError(
            f"the largest raised region has {region_area} pixels, under {cfg.min_region_fraction:.0%} of the view's "
            f"{n_valid}: no pack in view?"
        )
    x0, y0, w, h = (int(stats[largest, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                      cv2.CC_STAT_HEIGHT))
    b = cfg.border_px
    if x0 < b or y0 < b or x0 + w > intrinsics.width - b or y0 + h > intrinsics.height - b:
        raise PackExtentError(
            f"the pack region (pixels x {x0}-{x0 + w}, y {y0}-{y0 + h}) reaches the image border "
            f"({intrinsics.width}x{intrinsics.height}): the pack runs out of the view, so its box would be cut. "
            "Move the camera higher or farther back, or give --pack-box by hand"
        )
    in_pack = (labels[v, u] == largest) & (raised[v, u] > 0)
    pack_points = points[in_pack]
    lo = pack_points.min(axis=0) - cfg.margin_m
    hi = pack_points.max(axis=0) + cfg.margin_m
    centre = (lo + hi) / 2
    table_z = float((offset - normal[0] * centre[0] - normal[1] * centre[1]) / normal[2])
    top = float(np.percentile(pack_points[:, 2], cfg.top_percentile))
    lo[2] = table_z
    hi[2] = top + cfg.margin_m
    return PackExtent(lo, hi, table_z, tilt, int(in_pack.sum()))


def _table_plane(points: FloatArray, cfg: PackExtentConfig) -> tuple[FloatArray, float, float]:
    """Unit normal (pointing up), offset (n . p = offset) and tilt from base +z (deg) of the table."""
    lowest = float(np.percentile(points[:, 2], 1.0))
    band = points[points[:, 2] < lowest + cfg.table_band_m]
    if len(band) < 200:
        raise PackExtentError(f"only {len(band)} depth points near the lowest height in view: no table visible")
    step = max(1, len(band) // 20000)
    try:
        fit = fit_plane_ransac(band[::step], threshold=cfg.plane_threshold_m, seed=0, ray_fit=False)
    except PlaneFitError as e:
        raise PackExtentError(f"no table plane among the lowest points: {e}") from e
    normal = np.asarray(fit.normal, dtype=float)
    normal = normal if normal[2] >= 0 else -normal
    tilt = float(np.degrees(np.arccos(np.clip(normal[2], -1.0, 1.0))))
    if tilt > cfg.max_table_tilt_deg:
        raise PackExtentError(
            f"the lowest plane in view is tilted {tilt:.0f} deg from the base's z axis (at most "
            f"{cfg.max_table_tilt_deg:.0f}): is the table in view, and is the hand-eye calibration right?"
        )
    return normal, float(normal @ np.asarray(fit.point, dtype=float)), tilt
