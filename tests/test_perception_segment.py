import cv2
import numpy as np
import pytest

from activescrew.geometry.camera import Intrinsics, deproject
from activescrew.geometry.plane import fit_plane_ransac
from activescrew.geometry.transforms import angle_between
from activescrew.perception.segment import (
    SegmentationError,
    background_points,
    segment_screw,
    split_screw_background,
)


def hex_screw_scene(screw_level, background_level, size=(120, 160), centre=(80, 60), radius=14, seed=0):
    """Grey background with a hexagonal head (and a washer ring a bit lighter/darker), plus noise."""
    rng = np.random.default_rng(seed)
    h, w = size
    img = np.full((h, w), background_level, np.float64)
    cx, cy = centre
    angles = np.linspace(0, 2 * np.pi, 7)[:-1] + 0.3
    hexagon = np.column_stack([cx + radius * np.cos(angles), cy + radius * np.sin(angles)]).astype(np.int32)
    washer_level = (screw_level * 3 + background_level) / 4
    cv2.circle(img, (cx, cy), int(radius * 1.35), washer_level, -1)
    cv2.fillConvexPoly(img, hexagon, screw_level)
    img += rng.normal(0, 4, img.shape)
    grey = np.clip(img, 0, 255).astype(np.uint8)
    box = (cx - radius * 1.4, cy - radius * 1.4, cx + radius * 1.4, cy + radius * 1.4)
    return np.repeat(grey[..., None], 3, axis=2), box, (cx, cy, radius)


@pytest.mark.parametrize(("screw", "background"), [(210, 60), (40, 190)], ids=["bright", "dark"])
def test_screw_part_is_found_for_either_polarity(screw, background):
    rgb, box, (cx, cy, r) = hex_screw_scene(screw, background)
    seg = segment_screw(rgb, box, margin=10)
    assert seg.screw_is_bright == (screw > background)
    yy, xx = np.mgrid[: rgb.shape[0], : rgb.shape[1]]
    head = (xx - cx) ** 2 + (yy - cy) ** 2 <= (0.8 * r) ** 2
    assert seg.screw_mask[head].all()  # the whole head is inside the hull
    far = (xx - cx) ** 2 + (yy - cy) ** 2 >= (1.6 * r) ** 2
    crop = np.zeros_like(head)
    x0, y0, x1, y1 = seg.crop_xyxy
    crop[y0:y1, x0:x1] = True
    assert seg.background_mask[far & crop].all()
    assert not (seg.screw_mask & seg.background_mask).any()
    assert ((seg.screw_mask | seg.background_mask) == crop).all()


def test_dark_screw_on_dark_part_below_a_bright_edge_is_split_again():
    # a black bracket screw: the bright flange edge in the ring takes the first threshold
    rgb, box, (cx, cy, r) = hex_screw_scene(8, 30, centre=(80, 60), radius=10)
    y1 = int(box[1])
    rgb[: y1 - 6] = 140  # bright edge in the top of the margin ring only
    first, _ = cv2.threshold(cv2.GaussianBlur(rgb[..., 0], (3, 3), 0), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    assert 30 < first < 140  # a plain Otsu puts screw and bracket on the same side
    seg = segment_screw(rgb, box, margin=10)
    assert not seg.screw_is_bright
    yy, xx = np.mgrid[: rgb.shape[0], : rgb.shape[1]]
    head = (xx - cx) ** 2 + (yy - cy) ** 2 <= (0.8 * r) ** 2
    assert seg.screw_mask[head].all()
    assert seg.screw_mask.sum() < 4 * head.sum()  # the bracket stays background
    assert not seg.screw_mask[: y1 - 6].any()


def test_crop_has_the_relaxed_margin_and_is_clipped_at_the_border():
    rgb, _, _ = hex_screw_scene(220, 50, centre=(20, 60))
    seg = segment_screw(rgb, (2.0, 40.0, 40.0, 80.0), margin=10)
    assert seg.crop_xyxy == (0, 30, 50, 90)
    colour = np.dstack([rgb[..., 0], rgb[..., 0] // 2, rgb[..., 0] // 3])
    screw, background = split_screw_background(colour, (2.0, 40.0, 40.0, 80.0))
    assert screw.any() and background.any()


def test_box_without_ring_uses_centre_polarity():
    rgb, _, (cx, cy, r) = hex_screw_scene(30, 200, size=(40, 40), centre=(20, 20), radius=10)
    seg = segment_screw(rgb, (0, 0, 40, 40), margin=10)
    assert not seg.screw_is_bright
    assert seg.screw_mask[cy, cx]


@pytest.mark.parametrize(
    ("box", "message"),
    [
        ((10, 10, 12, 30), "at least"),
        ((500, 500, 540, 540), "outside"),
        ((10, np.nan, 30, 30), "finite"),
    ],
)
def test_bad_boxes_raise(box, message):
    rgb, _, _ = hex_screw_scene(200, 50)
    with pytest.raises(SegmentationError, match=message):
        segment_screw(rgb, box)


def test_flat_crop_raises_clear_error():
    with pytest.raises(SegmentationError, match="no screw pixels"):
        segment_screw(np.full((100, 100, 3), 128, np.uint8), (40, 40, 60, 60))


def test_background_points_lie_on_the_surface_not_the_screw():
    k = Intrinsics.d435()
    rgb = np.full((k.height, k.width, 3), 70, np.uint8)
    cx, cy, r = 320, 240, 18
    cv2.circle(rgb, (cx, cy), r, (220, 220, 220), -1)
    n = np.array([0.0, 0.5, -1.0])
    n /= np.linalg.norm(n)
    u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
    rays = deproject(u, v, 1.0, k)
    depth = (n @ [0, 0, 0.35]) / (rays @ n)
    head = (u - cx) ** 2 + (v - cy) ** 2 <= r**2
    depth[head] -= 0.008  # the head stands 8 mm proud of the surface
    box = (cx - r - 2, cy - r - 2, cx + r + 3, cy + r + 3)
    pts = background_points(rgb, depth.astype(np.float32), box, k)
    assert len(pts) > 500
    fit = fit_plane_ransac(pts, seed=0)
    assert fit.inliers.all()
    assert np.degrees(angle_between(fit.normal, n)) < 0.01
