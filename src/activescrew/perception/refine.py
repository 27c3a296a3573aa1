"""Tightening a detection box to the screw's raised depth region (post-detection, aligned view).

A screw head (with its washer) stands 1-10 mm proud of the surface it sits on. In the aligned view
the depth image shows that step sharply, so the pixels above the local background plane outline the
screw more precisely than a small network's box regression does (about 1.5 px per edge for a
20 px box, enough to lose IoU 0.75). Each edge moves only where the depth supports it: the move is
capped, and an edge is kept where its strip of the depth image has holes (specular heads, occlusion
edges), so a bad depth patch never makes a box worse by more than the cap.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.geometry.camera import Intrinsics, deproject, valid_depth_mask
from activescrew.geometry.plane import PlaneFitError, fit_plane_ransac

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class BoxRefineConfig:
    """Defaults chosen on simulated aligned views (seeds 11000-11024), not on the Table 2 packs."""

    height_threshold_m: float = 0.001  # pixels this far above the background plane are the screw part, m
    margin_px: int = 10  # crop around the box; its ring outside the box gives the background plane, px
    max_edge_shift: float = 0.2  # an edge moves at most this fraction of the box width (x) or height (y)
    min_edge_shift_px: float = 2.0  # ...but always up to this many pixels
    edge_band_px: int = 3  # half-width of the strip around a new edge whose depth must be measured, px
    min_edge_depth_fraction: float = 0.8  # an edge moves only where this fraction of its strip has depth
    min_ring_points: int = 30  # fewer valid background points than this: keep the box
    plane_threshold_m: float = 0.001  # RANSAC inlier distance for the background plane, m
    min_depth_m: float = 0.1  # nearer depth is invalid (D435 minimum range), m
    max_depth_m: float = 2.0  # farther depth is ignored, m

    def __post_init__(self) -> None:
        if self.height_threshold_m <= 0:
            raise ValueError(f"height_threshold_m must be positive, got {self.height_threshold_m}")
        if self.margin_px < 1 or self.edge_band_px < 1:
            raise ValueError(f"margin_px and edge_band_px must be >= 1, got {self.margin_px}, {self.edge_band_px}")
        if not 0 <= self.max_edge_shift <= 1 or not 0 <= self.min_edge_depth_fraction <= 1:
            raise ValueError("max_edge_shift and min_edge_depth_fraction must lie in [0, 1]")


@dataclass(frozen=True)
class RefinedBox:
    """A box after refinement, and which of its edges the depth moved."""

    box_xyxy: FloatArray  # [4] edge coordinates, px
    moved: NDArray[np.bool_]  # [4] x1, y1, x2, y2: True where the edge now follows the depth
    reason: str  # empty when the depth was used, else why the box was kept as detected


def _kept(box: FloatArray, reason: str) -> RefinedBox:
    return RefinedBox(box.copy(), np.zeros(4, dtype=bool), reason)


def refine_box(
    depth_m: ArrayLike,
    intrinsics: Intrinsics,
    box_xyxy: ArrayLike,
    config: BoxRefineConfig = BoxRefineConfig(),
    seed: int = 0,
) -> RefinedBox:
    """Move the edges of ``box_xyxy`` (edge coordinates, px) onto the screw's raised depth region.

    The background plane is fitted (RANSAC) to the crop's ring outside the box; the screw part is the
    connected region higher than ``height_threshold_m`` above it that reaches the box's central half.
    Returns the box unchanged (with the reason) when the depth cannot say more.
    """
    box = np.asarray(box_xyxy, dtype=float).reshape(-1)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise ValueError(f"box must be 4 finite numbers [x1, y1, x2, y2], got {box_xyxy!r}")
    depth = np.asarray(depth_m, dtype=float)
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth is {depth.shape}, the intrinsics say {(intrinsics.height, intrinsics.width)}")
    x1, y1, x2, y2 = box
    if x2 <= x1 or y2 <= y1:
        return _kept(box, "empty box")
    m = config.margin_px
    x0, y0 = max(int(np.floor(x1)) - m, 0), max(int(np.floor(y1)) - m, 0)
    xe, ye = min(int(np.ceil(x2)) + m, intrinsics.width), min(int(np.ceil(y2)) + m, intrinsics.height)
    if xe <= x0 or ye <= y0:
        return _kept(box, "box lies outside the image")
    z = depth[y0:ye, x0:xe]  # [h, w]
    valid = valid_depth_mask(z, config.min_depth_m, config.max_depth_m)
    us, vs = np.meshgrid(np.arange(x0, xe, dtype=float), np.arange(y0, ye, dtype=float))
    points = deproject(us, vs, np.where(valid, z, 0.0), intrinsics)  # [h, w, 3]
    # pixel indices are pixel centres; a pixel is inside the box when its centre is (CONVENTIONS.md)
    cols, rows = us + 0.5, vs + 0.5
    in_box = (cols >= x1) & (cols <= x2) & (rows >= y1) & (rows <= y2)
    ring = valid & ~in_box
    if np.count_nonzero(ring) < config.min_ring_points:
        return _kept(box, f"{np.count_nonzero(ring)} valid background points around the box")
    try:
        plane = fit_plane_ransac(points[ring], threshold=config.plane_threshold_m, seed=seed)
    except PlaneFitError as exc:
        return _kept(box, f"background plane: {exc}")
    height = plane.distances(points.reshape(-1, 3)).reshape(z.shape)
    raised = valid & (height > config.height_threshold_m)
    n_labels, labels = cv2.connectedComponents(raised.astype(np.uint8), connectivity=8)
    w, h = x2 - x1, y2 - y1
    central = (cols >= x1 + w / 4) & (cols <= x2 - w / 4) & (rows >= y1 + h / 4) & (rows <= y2 - h / 4)
    keep = np.unique(labels[central & (labels > 0)])
    if n_labels <= 1 or keep.size == 0:
        return _kept(box, "no raised region at the box centre")
    part_v, part_u = np.nonzero(np.isin(labels, keep))
    found = np.array([part_u.min() + x0, part_v.min() + y0, part_u.max() + x0 + 1, part_v.max() + y0 + 1], float)

    limit = np.maximum(config.min_edge_shift_px, config.max_edge_shift * np.array([w, h, w, h]))
    moved = np.abs(found - box) <= limit
    candidate = np.where(moved, found, box)
    # an edge is trusted only where the depth is measured on both sides of it
    b = config.edge_band_px
    c0, c1 = int(max(candidate[0] - x0, 0)), int(candidate[2] - x0)
    r0, r1 = int(max(candidate[1] - y0, 0)), int(candidate[3] - y0)
    for k in np.flatnonzero(moved):
        e = int(candidate[k] - (x0 if k in (0, 2) else y0))
        strip = valid[r0:r1, max(e - b, 0) : e + b] if k in (0, 2) else valid[max(e - b, 0) : e + b, c0:c1]
        if strip.size == 0 or strip.mean() < config.min_edge_depth_fraction:
            moved[k] = False
    return RefinedBox(np.where(moved, found, box), moved, "" if moved.any() else "no edge supported by the depth")


def refine_boxes(
    depth_m: ArrayLike,
    intrinsics: Intrinsics,
    boxes_xyxy: ArrayLike,
    config: BoxRefineConfig = BoxRefineConfig(),
    seed: int = 0,
) -> FloatArray:
    """refine_box for every row of ``boxes_xyxy`` [K, 4] (px); returns the refined boxes [K, 4]."""
    boxes = np.asarray(boxes_xyxy, dtype=float).reshape(-1, 4)
    depth = np.asarray(depth_m, dtype=float)
    return np.array(
        [refine_box(depth, intrinsics, b, config, seed + i).box_xyxy for i, b in enumerate(boxes)], dtype=float
    ).reshape(-1, 4)
