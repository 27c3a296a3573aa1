import numpy as np
import pytest

from activescrew.geometry.camera import Intrinsics, deproject
from activescrew.perception.refine import BoxRefineConfig, refine_box, refine_boxes

K = Intrinsics(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)
NORMAL = np.array([0.25, -0.15, -1.0]) / np.linalg.norm([0.25, -0.15, -1.0])  # toward the camera
OFFSET = float(NORMAL @ np.array([0.0, 0.0, 0.30]))  # the plane passes 0.30 m in front of the camera
TRUTH = (300, 200, 324, 222)  # raised rectangle, pixel indices [x1, x2) x [y1, y2) = edge coordinates


def tilted_depth(raised: list[tuple[int, int, int, int]], height_m: float = 0.004) -> np.ndarray:
    """Depth (m) of a tilted plane with rectangles (pixel index bounds) standing height_m proud of it."""
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    along = deproject(u, v, 1.0, K) @ NORMAL  # [H, W]: n . ray for z = 1
    depth = OFFSET / along
    for x1, y1, x2, y2 in raised:
        depth[y1:y2, x1:x2] = (OFFSET + height_m) / along[y1:y2, x1:x2]
    return depth.astype(np.float32)


def test_edges_move_onto_the_raised_region():
    depth = tilted_depth([TRUTH])
    result = refine_box(depth, K, [301.6, 198.8, 322.7, 223.1])
    assert result.box_xyxy.tolist() == list(map(float, TRUTH))
    assert result.moved.all() and result.reason == ""
    # a tight box stays where it is
    assert refine_box(depth, K, TRUTH).box_xyxy.tolist() == list(map(float, TRUTH))


def test_an_edge_whose_depth_has_holes_is_kept():
    depth = tilted_depth([TRUTH])
    depth[:, 321:327] = 0.0  # no depth around the right edge (a specular rim)
    box = [301.6, 198.8, 322.7, 223.1]
    result = refine_box(depth, K, box)
    assert result.moved.tolist() == [True, True, False, True]
    assert result.box_xyxy.tolist() == [300.0, 200.0, 322.7, 222.0]


def test_moves_are_capped_when_the_raised_region_runs_on():
    # a neighbouring part touches the screw's right side: the region ends 18 px past the screw
    depth = tilted_depth([TRUTH, (324, 205, 342, 218)])
    box = [301.0, 199.0, 323.0, 223.0]
    result = refine_box(depth, K, box, BoxRefineConfig(max_edge_shift=0.2))
    assert not result.moved[2] and result.box_xyxy[2] == 323.0
    assert result.box_xyxy[[0, 1, 3]].tolist() == [300.0, 200.0, 222.0]


def test_flat_or_missing_depth_keeps_the_box_and_says_why():
    box = np.array([301.6, 198.8, 322.7, 223.1])
    flat = refine_box(tilted_depth([]), K, box)
    assert np.array_equal(flat.box_xyxy, box) and not flat.moved.any()
    assert "no raised region" in flat.reason
    missing = refine_box(np.full((480, 640), np.nan, np.float32), K, box)
    assert np.array_equal(missing.box_xyxy, box) and "0 valid background points" in missing.reason


def test_bad_inputs_are_named():
    depth = tilted_depth([TRUTH])
    with pytest.raises(ValueError, match="4 finite numbers"):
        refine_box(depth, K, [1.0, 2.0, np.nan, 4.0])
    with pytest.raises(ValueError, match=r"\(480, 640\)"):
        refine_box(depth[:100], K, TRUTH)
    with pytest.raises(ValueError, match="height_threshold_m"):
        BoxRefineConfig(height_threshold_m=0.0)
    assert refine_box(depth, K, [10.0, 10.0, 10.0, 20.0]).reason == "empty box"


def test_refine_boxes_keeps_the_order_and_shape():
    depth = tilted_depth([TRUTH, (100, 300, 120, 318)])
    boxes = np.array([[99.0, 301.0, 121.5, 317.0], [301.6, 198.8, 322.7, 223.1]])
    out = refine_boxes(depth, K, boxes)
    assert out.shape == (2, 4)
    assert out.tolist() == [[100.0, 300.0, 120.0, 318.0], list(map(float, TRUTH))]
    assert refine_boxes(depth, K, np.zeros((0, 4))).shape == (0, 4)


def test_a_box_at_the_image_border_is_cropped_not_rejected():
    depth = tilted_depth([(0, 100, 14, 122)])  # a head cut by the left border
    result = refine_box(depth, K, [0.0, 99.0, 15.5, 123.0])
    assert result.box_xyxy.tolist() == [0.0, 100.0, 14.0, 122.0]
    assert result.moved.all()  # x1 follows the depth too: the head ends at the border
