"""3-D position and axis of a screw from its box, the depth image and the background plane."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.geometry.camera import Intrinsics, box_point_to_pixel, deproject, depth_to_points, project
from activescrew.geometry.plane import PlaneFit, PlaneFitError, fit_plane_ransac
from activescrew.geometry.transforms import angle_between
from activescrew.perception.segment import ScrewSegmentation, segment_screw

FloatArray = NDArray[np.float64]


class TooFewPoints(ValueError):
    """The crop has too few valid background depth points for a plane fit."""


@dataclass(frozen=True)
class ScrewFit:
    """Segmentation, background plane and the top-centre estimate of one screw (camera frame)."""

    segmentation: ScrewSegmentation
    background_points: FloatArray  # [N, 3] camera frame, m
    plane: PlaneFit
    top_centre_m: FloatArray  # [3] camera frame, m
    head_height_m: float  # top of the screw part above the background plane, m (0 without depth on it)
    head_height_points: int = 0  # screw-part depth points above the plane it was taken from


# Height of a fastener's raised part above its surface, m: lower is a print, a hole or a flat part;
# higher means the box sees something above the screw (a cable, a bar).
FASTENER_HEAD_HEIGHT_RANGE_M = (0.0015, 0.015)


def plausible_head_height(head_height_m: float, points: int, height_range_m: tuple[float, float]) -> bool:
    """The raised part (m, above its plane) could be a fastener head; undecided, so plausible, when
    no depth point (``points``) covers the head."""
    return points == 0 or height_range_m[0] <= head_height_m <= height_range_m[1]


def box_centre_ray(box_xyxy: ArrayLike, intrinsics: Intrinsics) -> FloatArray:
    """Unit-z ray [3] (z = 1) through the box centre, with the half-pixel shift of CONVENTIONS.md."""
    x1, y1, x2, y2 = np.asarray(box_xyxy, dtype=float).reshape(4)
    u, v = box_point_to_pixel((x1 + x2) / 2, (y1 + y2) / 2)
    return deproject(u, v, 1.0, intrinsics)


def box_depth_m(depth_m: NDArray[np.floating], box_xyxy: ArrayLike, min_depth_m: float = 0.1) -> float:
    """Median valid depth in the central half of a box, else in the whole box, m (inf when it has none).

    Shiny heads seen head-on often have no depth at their centre (the D435 loses the pattern there).
    """
    x1, y1, x2, y2 = np.asarray(box_xyxy, dtype=float).reshape(4)
    w, h = x2 - x1, y2 - y1
    h_img, w_img = depth_m.shape
    for shrink in (0.25, 0.0):
        # clamped at 0 too: a negative end would index from the far side of the image
        c0, c1 = int(max(x1 + shrink * w, 0)), int(min(max(np.ceil(x2 - shrink * w), 0), w_img))
        r0, r1 = int(max(y1 + shrink * h, 0)), int(min(max(np.ceil(y2 - shrink * h), 0), h_img))
        patch = np.asarray(depth_m[r0:r1, c0:c1], dtype=float)
        valid = patch[np.isfinite(patch) & (patch >= min_depth_m)]
        if valid.size:
            return float(np.median(valid))
    return float("inf")


def fit_screw(
    rgb: NDArray[np.uint8],
    depth_m: NDArray[np.floating],
    box_xyxy: ArrayLike,
    intrinsics: Intrinsics,
    margin_px: int = 10,
    min_background_points: int = 60,
    threshold_m: float = 0.001,
    probability: float = 0.99,
    max_iterations: int = 1000,
    min_depth_m: float = 0.1,
    max_depth_m: float = 2.0,
    top_percentile: float = 90.0,
    max_incidence_deg: float = 85.0,
    seed: int | None = 0,
) -> ScrewFit:
    """Split, fit the background plane, and place the screw's top centre on the box-centre ray.

    The top is the ``top_percentile`` height (above the plane) of the screw part's points in the
    central half of the box (the whole hull when the centre has no depth); the top centre is where
    the ray through the box centre meets the plane raised by that height. Raises SegmentationError,
    TooFewPoints or PlaneFitError; the latter also when the plane's normal lies more than
    ``max_incidence_deg`` (deg) from the box-centre ray: a surface seen that nearly edge-on is no surface
    the camera measured around the screw (points along a vertical edge seen from above), and its
    intersection with the ray lies metres away.
    """
    seg = segment_screw(rgb, box_xyxy, margin_px)
    points = depth_to_points(depth_m, intrinsics, seg.background_mask, min_depth_m, max_depth_m)
    if len(points) < min_background_points:
        raise TooFewPoints(
            f"{len(points)} valid background depth points around box "
            f"{np.round(np.asarray(box_xyxy, float), 1).tolist()} with a {margin_px} px margin "
            f"(need {min_background_points})"
        )
    plane = fit_plane_ransac(
        points, threshold=threshold_m, probability=probability, max_iterations=max_iterations, seed=seed
    )
    screw_points = _head_points(seg, depth_m, box_xyxy, intrinsics, min_depth_m, max_depth_m)
    head_height, n_above = _head_height(plane, screw_points, top_percentile)
    ray = box_centre_ray(box_xyxy, intrinsics)
    incidence_deg = _incidence_deg(plane, ray)
    if incidence_deg > max_incidence_deg:
        raise PlaneFitError(
            f"background plane around box {np.round(np.asarray(box_xyxy, float), 1).tolist()} is seen edge-on: "
            f"its normal is {incidence_deg:.1f} deg from the box-centre ray (limit {max_incidence_deg} deg)"
        )
    top = _top_on_plane(plane, head_height, ray)
    return ScrewFit(seg, points, plane, top, head_height, n_above)


def _head_points(
    seg: ScrewSegmentation,
    depth_m: NDArray[np.floating],
    box_xyxy: ArrayLike,
    intrinsics: Intrinsics,
    min_depth_m: float,
    max_depth_m: float,
) -> FloatArray:
    """The screw part's depth points [N, 3] in the central half of the box, else in the whole hull (m)."""
    x1, y1, x2, y2 = np.asarray(box_xyxy, dtype=float).reshape(4)
    central = np.zeros(seg.screw_mask.shape, dtype=bool)
    w, h = x2 - x1, y2 - y1
    central[int(max(y1 + h / 4, 0)) : int(np.ceil(y2 - h / 4)), int(max(x1 + w / 4, 0)) : int(np.ceil(x2 - w / 4))] = (
        True
    )
    points = depth_to_points(depth_m, intrinsics, seg.screw_mask & central, min_depth_m, max_depth_m)
    if len(points) == 0:  # no depth at the head's centre (specular): use the rest of the hull
        points = depth_to_points(depth_m, intrinsics, seg.screw_mask, min_depth_m, max_depth_m)
    return points


def _head_height(plane: PlaneFit, screw_points: FloatArray, top_percentile: float) -> tuple[float, int]:
    """The ``top_percentile`` height of the points above the plane (m; 0 when none is) and their count."""
    heights = plane.distances(screw_points) if len(screw_points) else np.zeros(0)
    heights = heights[heights > 0]
    return (float(np.percentile(heights, top_percentile)) if heights.size else 0.0), int(heights.size)


def _incidence_deg(plane: PlaneFit, ray: FloatArray) -> float:
    """Angle between the plane's normal and the ray, deg, in [0, 90] (the normal's sign is arbitrary)."""
    angle = angle_between(plane.normal, ray)
    return float(np.degrees(min(angle, np.pi - angle)))


def _top_on_plane(plane: PlaneFit, head_height_m: float, ray: FloatArray) -> FloatArray:
    """Where the ray (camera frame, z = 1) meets the plane raised by the head height, m."""
    along = float(plane.normal @ ray)
    # a ray grazing the surface has no stable intersection; fall back to the plane's point
    if abs(along) < 1e-6:
        return plane.point.copy()
    return np.asarray(ray * (plane.offset_m + head_height_m) / along, dtype=float)


def refit_plane_behind(
    fit: ScrewFit,
    depth_m: NDArray[np.floating],
    box_xyxy: ArrayLike,
    intrinsics: Intrinsics,
    gap_m: float = 0.002,
    min_points: int = 30,
    threshold_m: float = 0.001,
    probability: float = 0.99,
    max_iterations: int = 1000,
    min_depth_m: float = 0.1,
    max_depth_m: float = 2.0,
    top_percentile: float = 90.0,
    max_incidence_deg: float = 85.0,
    height_range_m: tuple[float, float] = FASTENER_HEAD_HEIGHT_RANGE_M,
    seed: int | None = 0,
) -> ScrewFit | None:
    """The fit on a second plane behind the first, for a head whose depth lies below the first one.

    A busbar or cable over the head can hold most of the crop's background, so RANSAC takes its
    surface and the head's points lie under it (``fit.head_height_points == 0`` although the head has
    depth). The plane is then fitted again to the background points at least ``gap_m`` (m) behind the
    first one. Returns that fit when the head stands on it ``height_range_m`` (m) high, else None (no
    depth on the head, fewer than ``min_points`` points behind, no plane, one seen more than
    ``max_incidence_deg`` (deg) off the box-centre ray, an implausible height). The other arguments
    are ``fit_screw``'s.
    """
    if fit.head_height_points:
        return None
    screw_points = _head_points(fit.segmentation, depth_m, box_xyxy, intrinsics, min_depth_m, max_depth_m)
    if len(screw_points) == 0:
        return None
    behind = fit.background_points[fit.plane.distances(fit.background_points) < -gap_m]
    if len(behind) < min_points:
        return None
    try:
        plane = fit_plane_ransac(
            behind, threshold=threshold_m, probability=probability, max_iterations=max_iterations, seed=seed
        )
    except PlaneFitError:
        return None
    ray = box_centre_ray(box_xyxy, intrinsics)
    if _incidence_deg(plane, ray) > max_incidence_deg:
        return None
    head_height, n_above = _head_height(plane, screw_points, top_percentile)
    if n_above == 0 or not height_range_m[0] <= head_height <= height_range_m[1]:
        return None
    top = _top_on_plane(plane, head_height, ray)
    return ScrewFit(fit.segmentation, behind, plane, top, head_height, n_above)


# Box edges in xyxy order: left, top, right, bottom.
BOX_EDGES = ("left", "top", "right", "bottom")


def occluded_edges(
    depth_m: NDArray[np.floating],
    box_xyxy: ArrayLike,
    intrinsics: Intrinsics,
    plane: PlaneFit,
    head_height_m: float,
    strip_px: int = 3,
    above_head_m: float = 0.0015,
    min_fraction: float = 0.3,
    border_px: float = 2.0,
    min_depth_m: float = 0.1,
) -> tuple[bool, bool, bool, bool]:
    """Which box edges (left, top, right, bottom) may cut the head short: the image border lies within
    ``border_px`` (px), or at least ``min_fraction`` of the pixels of the ``strip_px`` wide strip just
    outside the edge stand more than ``above_head_m`` (m) above the head's top (``head_height_m`` over
    ``plane``, camera frame) or have no depth (closer than ``min_depth_m``, m, counts as none). A part in
    front of the head hides the rest of it there; dark cables and the edges of parts in front often
    have no depth."""
    x1, y1, x2, y2 = np.asarray(box_xyxy, dtype=float).reshape(4)
    w_img, h_img = intrinsics.width, intrinsics.height
    c0, c1 = int(max(np.floor(x1), 0)), int(min(np.ceil(x2), w_img))
    r0, r1 = int(max(np.floor(y1), 0)), int(min(np.ceil(y2), h_img))
    strips = (
        (r0, r1, c0 - strip_px, c0),
        (r0 - strip_px, r0, c0, c1),
        (r0, r1, c1, c1 + strip_px),
        (r1, r1 + strip_px, c0, c1),
    )
    at_border = (x1 <= border_px, y1 <= border_px, x2 >= w_img - border_px, y2 >= h_img - border_px)
    d = np.asarray(depth_m, dtype=float)
    cut = []
    for (ra, rb, ca, cb), border in zip(strips, at_border, strict=True):
        ra, rb, ca, cb = max(ra, 0), min(rb, h_img), max(ca, 0), min(cb, w_img)
        if border or ra >= rb or ca >= cb:
            cut.append(True)
            continue
        rows, cols = np.mgrid[ra:rb, ca:cb]
        z = d[ra:rb, ca:cb]
        ok = np.isfinite(z) & (z >= min_depth_m)
        points = deproject(cols[ok], rows[ok], z[ok], intrinsics)
        high = int(np.count_nonzero(plane.distances(points) > head_height_m + above_head_m))
        cut.append(high + int(np.count_nonzero(~ok)) >= min_fraction * z.size)
    return cut[0], cut[1], cut[2], cut[3]


def _cylinder_box(
    base_centre: FloatArray, normal: FloatArray, e1: FloatArray, e2: FloatArray, radius_m: float,
    height_m: float, intrinsics: Intrinsics, rim: NDArray[np.float64],
) -> FloatArray:
    """xyxy box (edge coordinates, px) of a cylinder standing on ``base_centre`` along ``normal`` (camera frame, m)."""
    ring = radius_m * (np.cos(rim)[:, None] * e1 + np.sin(rim)[:, None] * e2)  # [R, 3]
    points = np.vstack([base_centre + ring, base_centre + height_m * normal + ring])  # [2R, 3]
    points[:, 2] = np.maximum(points[:, 2], 1e-6)  # a fit wandering behind the camera stays projectable
    uv = project(points, intrinsics) + 0.5  # pixel centres to box edge coordinates (CONVENTIONS.md)
    return np.concatenate([uv.min(axis=0), uv.max(axis=0)])


def occluded_top_centre(
    box_xyxy: ArrayLike,
    cut: tuple[bool, bool, bool, bool],
    plane: PlaneFit,
    head_height_m: float,
    start_top_m: ArrayLike,
    intrinsics: Intrinsics,
    radius_prior_m: tuple[float, float] = (0.006, 0.003),
    radius_range_m: tuple[float, float] = (0.0025, 0.012),
    iterations: int = 20,
    max_shift_m: float = 0.015,
) -> FloatArray | None:
    """Top centre (camera frame, m) of a head whose box is cut short on the ``cut`` edges, or None.

    The head is taken as a cylinder of unknown radius standing on ``plane`` (``head_height_m`` tall):
    its base centre and radius are fitted so that its projected box meets the edges that are not cut
    and reaches at least as far as those that are, with a weak prior on the radius (mean, sigma; m).
    None when fewer than two edges are left to fit, or when no edge is cut (the box centre is then the
    better estimate: ``fit_screw``), or when the fit would move the head more than ``max_shift_m`` (m)
    from ``start_top_m`` (more than a head's width: the fit found nothing).
    """
    if not any(cut) or sum(not c for c in cut) < 2:
        return None
    box = np.asarray(box_xyxy, dtype=float).reshape(4)
    n = np.asarray(plane.normal, dtype=float)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    start = np.asarray(start_top_m, dtype=float).reshape(3) - head_height_m * n
    start = start - (float(n @ start) - plane.offset_m) * n  # onto the plane
    rim = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
    lo, hi = radius_range_m
    sign = np.array([1.0, 1.0, -1.0, -1.0])  # a cut min edge may lie further left/up, a cut max edge further right/down

    def residuals(x: FloatArray) -> FloatArray:
        centre = start + x[0] * e1 + x[1] * e2
        if centre[2] <= 1e-3:
            return np.full(5, 1e3)
        proj = _cylinder_box(centre, n, e1, e2, float(np.clip(x[2], lo, hi)), head_height_m, intrinsics, rim)
        r = proj - box
        for k in range(4):
            if cut[k]:
                r[k] = max(0.0, sign[k] * r[k])  # only a projected edge inside the cut one is wrong
        prior = (x[2] - radius_prior_m[0]) / radius_prior_m[1]
        return np.append(r, prior)

    x = np.array([0.0, 0.0, radius_prior_m[0]])
    step = 1e-4
    for _ in range(iterations):
        r = residuals(x)
        jac = np.column_stack([(residuals(x + step * np.eye(3)[i]) - r) / step for i in range(3)])  # [5, 3]
        lhs = jac.T @ jac + 1e-6 * np.eye(3)
        dx = np.linalg.solve(lhs, -jac.T @ r)
        x = x + dx
        x[2] = float(np.clip(x[2], lo, hi))
        if np.linalg.norm(dx[:2]) < 1e-6:
            break
    if not np.all(np.isfinite(x)) or float(np.linalg.norm(x[:2])) > max_shift_m:
        return None
    centre = start + x[0] * e1 + x[1] * e2
    return np.asarray(centre + head_height_m * n, dtype=float)
