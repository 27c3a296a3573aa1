"""Screw / background split inside a detection box (paper §2.1.1, §3.1, Fig. 16).

The box is cropped with a relaxed margin, thresholded with Otsu, and the part judged to be the
screw is wrapped in its convex hull; the rest of the crop is background, whose depth points lie on
the surface the screw sits on.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.geometry.camera import Intrinsics, depth_to_points

BoolArray = NDArray[np.bool_]

MIN_BOX_SIZE_PX = 4  # a box narrower or shorter than this has too few pixels for Otsu
RESPLITS = 2  # times the background side is split again when the first threshold leaves the box empty


class SegmentationError(ValueError):
    """The box cannot be split into screw and background; the message says why."""


@dataclass(frozen=True)
class ScrewSegmentation:
    """Every stage of the split, in full-image coordinates, for the loop's record and report."""

    crop_xyxy: tuple[int, int, int, int]  # relaxed crop in pixel indices [x0, x1) x [y0, y1), clipped to the image
    otsu_threshold: float  # grey level chosen by Otsu (0-255)
    screw_is_bright: bool  # polarity judged from the margin ring (or the box centre)
    otsu_mask: BoolArray  # [H, W] pixels on the screw's side of the threshold inside the crop
    screw_mask: BoolArray  # [H, W] convex hull of the screw part
    background_mask: BoolArray  # [H, W] crop minus the hull
    hull: NDArray[np.int32]  # [K, 2] hull vertices (u, v) in full-image pixels


def _crop_bounds(box_xyxy: ArrayLike, margin: int, width: int, height: int) -> tuple[int, int, int, int]:
    box = np.asarray(box_xyxy, dtype=float).reshape(-1)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise SegmentationError(f"box must be 4 finite numbers [x1, y1, x2, y2], got {box_xyxy!r}")
    x1, y1, x2, y2 = box
    if x2 - x1 < MIN_BOX_SIZE_PX or y2 - y1 < MIN_BOX_SIZE_PX:
        raise SegmentationError(
            f"box {box.round(1).tolist()} is {x2 - x1:.1f} x {y2 - y1:.1f} px; "
            f"at least {MIN_BOX_SIZE_PX} x {MIN_BOX_SIZE_PX} px is needed"
        )
    if x2 <= 0 or y2 <= 0 or x1 >= width or y1 >= height:
        raise SegmentationError(f"box {box.round(1).tolist()} lies outside the {width}x{height} image")
    if margin < 0:
        raise SegmentationError(f"margin must be >= 0 px, got {margin}")
    x0 = max(int(np.floor(x1)) - margin, 0)
    y0 = max(int(np.floor(y1)) - margin, 0)
    xe = min(int(np.ceil(x2)) + margin, width)
    ye = min(int(np.ceil(y2)) + margin, height)
    return x0, y0, xe, ye


def _to_gray(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return np.asarray(cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY), dtype=np.uint8)
    raise SegmentationError(f"image must be HxW grey or HxWx3 RGB, got shape {image.shape}")


def segment_screw(rgb: ArrayLike, box_xyxy: ArrayLike, margin: int = 10) -> ScrewSegmentation:
    """Split the relaxed crop around ``box_xyxy`` (edge coordinates, px) into screw and background.

    Polarity: the margin ring between the box and the crop edge is mostly background, so the Otsu
    class that dominates it is background and the other is the screw; when the crop has no ring
    (a box at the image border with the margin clipped away), the class at the box centre is the
    screw. If the box holds no screw-class pixel (another part's edge in the ring took the threshold),
    the background side is thresholded again, at most RESPLITS times. Of the screw-class
    components, those reaching the central half of the box (or else the one nearest the box
    centre) form the screw, wrapped in their convex hull.
    A box at the border is cropped to the image; a box smaller than MIN_BOX_SIZE_PX or outside the
    image raises SegmentationError.
    """
    image = np.asarray(rgb)
    if image.dtype != np.uint8:
        raise SegmentationError(f"image must be uint8, got {image.dtype}")
    gray_full = _to_gray(image)
    height, width = gray_full.shape
    x0, y0, xe, ye = _crop_bounds(box_xyxy, margin, width, height)
    x1, y1, x2, y2 = np.asarray(box_xyxy, dtype=float).reshape(4)
    crop = cv2.GaussianBlur(gray_full[y0:ye, x0:xe], (3, 3), 0)
    threshold, binary = cv2.threshold(crop, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    bright = binary > 0  # [h, w]

    # box interior in crop pixel indices (a pixel belongs if its centre is inside the box)
    cols = np.arange(x0, xe) + 0.5
    rows = np.arange(y0, ye) + 0.5
    in_box = ((cols >= x1) & (cols <= x2))[None, :] & ((rows >= y1) & (rows <= y2))[:, None]
    ring = ~in_box
    if np.count_nonzero(ring) >= max(8, 0.05 * ring.size):
        screw_is_bright = bool(np.mean(bright[ring]) < 0.5)
    else:
        cu, cv_ = (x1 + x2) / 2 - x0, (y1 + y2) / 2 - y0
        hw, hh = max((x2 - x1) / 4, 1), max((y2 - y1) / 4, 1)
        centre = bright[
            int(max(cv_ - hh, 0)) : int(np.ceil(cv_ + hh)), int(max(cu - hw, 0)) : int(np.ceil(cu + hw))
        ]
        screw_is_bright = bool(centre.mean() >= 0.5) if centre.size else True
    screw_class = (bright == screw_is_bright) & in_box
    screw_side = bright == screw_is_bright
    side = np.ones_like(bright)
    for _ in range(RESPLITS):
        if np.any(screw_class) or not np.count_nonzero(ring):
            break
        # the whole box fell on the background side: an edge of another part in the ring took the
        # threshold (a dark screw on a dark bracket below a bright flange); split that side again
        side = side & ~screw_side
        values = crop[side]
        if values.size < 2 or int(values.min()) == int(values.max()):
            break
        threshold, _ = cv2.threshold(values.reshape(1, -1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        bright = side & (crop > threshold)
        dark = side & ~bright
        ring_side = ring & side
        screw_is_bright = bool(np.count_nonzero(bright & ring_side) < np.count_nonzero(dark & ring_side))
        screw_side = bright if screw_is_bright else dark
        screw_class = screw_side & in_box

    n_labels, labels = cv2.connectedComponents(screw_class.astype(np.uint8), connectivity=8)
    if n_labels <= 1:
        raise SegmentationError(f"Otsu found no screw pixels in box {np.round([x1, y1, x2, y2], 1).tolist()}")
    centre_region = (
        ((cols >= x1 + (x2 - x1) / 4) & (cols <= x2 - (x2 - x1) / 4))[None, :]
        & ((rows >= y1 + (y2 - y1) / 4) & (rows <= y2 - (y2 - y1) / 4))[:, None]
    )
    keep = np.unique(labels[centre_region & (labels > 0)])
    if keep.size == 0:
        vs, us = np.nonzero(labels > 0)
        cu, cv_ = (x1 + x2) / 2 - x0 - 0.5, (y1 + y2) / 2 - y0 - 0.5
        keep = np.array([labels[vs, us][np.argmin((us - cu) ** 2 + (vs - cv_) ** 2)]])
    part = np.isin(labels, keep)
    vs, us = np.nonzero(part)
    hull = cv2.convexHull(np.column_stack([us, vs]).astype(np.int32))
    hull_mask_crop = np.zeros(crop.shape, dtype=np.uint8)
    cv2.fillConvexPoly(hull_mask_crop, hull, 1)
    hull_crop = hull_mask_crop.astype(bool)

    def full(mask_crop: BoolArray) -> BoolArray:
        out = np.zeros((height, width), dtype=bool)
        out[y0:ye, x0:xe] = mask_crop
        return out

    return ScrewSegmentation(
        crop_xyxy=(x0, y0, xe, ye),
        otsu_threshold=float(threshold),
        screw_is_bright=screw_is_bright,
        otsu_mask=full(screw_side),
        screw_mask=full(hull_crop),
        background_mask=full(~hull_crop),
        hull=(hull.reshape(-1, 2) + np.array([x0, y0])).astype(np.int32),
    )


def split_screw_background(rgb: ArrayLike, box_xyxy: ArrayLike, margin: int = 10) -> tuple[BoolArray, BoolArray]:
    """(screw_mask, background_mask), both HxW bool in full-image coordinates; see segment_screw."""
    seg = segment_screw(rgb, box_xyxy, margin)
    return seg.screw_mask, seg.background_mask


def background_points(
    rgb: ArrayLike,
    depth_m: ArrayLike,
    box_xyxy: ArrayLike,
    intrinsics: Intrinsics,
    margin: int = 10,
    min_depth_m: float = 0.1,
    max_depth_m: float = 10.0,
) -> NDArray[np.float64]:
    """Camera-frame 3-D points [N, 3] (m) of the background part around a screw, for fit_plane_ransac."""
    _, background = split_screw_background(rgb, box_xyxy, margin)
    return depth_to_points(depth_m, intrinsics, mask=background, min_depth_m=min_depth_m, max_depth_m=max_depth_m)
