"""The zoomed-tile detector: tiles cover the frame, small boxes found only when zoomed join the frame's."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from activescrew.detection.detector import DetectionResult
from activescrew.detection.tiled import TileConfig, TiledDetector, tile_origins, tile_windows

INPUT_SIDE = 640  # the fake network's letterbox side, px


class _SquareFinder:
    """A stand-in network: finds red (class 0) and green (class 1) squares, but only those at least
    ``min_input_px`` wide at its input scale (each crop letterboxed to 640 px, as ``Detector`` does)."""

    nms_iou = 0.45
    max_detections = 300
    class_names = ["hex_screw", "hex_nut"]

    def __init__(self, min_input_px: float = 16.0) -> None:
        self.min_input_px = min_input_px
        self.batches: list[list[tuple[int, int]]] = []

    def detect_batch(self, images):
        self.batches.append([img.shape[:2] for img in images])
        return [self._find(img) for img in images]

    def _find(self, img):
        scale = INPUT_SIDE / max(img.shape[:2])
        boxes, scores, labels = [], [], []
        for label, (on, off) in enumerate(((0, 1), (1, 0))):  # red: R high, G low; green: the other way
            mask = ((img[..., on] > 200) & (img[..., off] < 50)).astype(np.uint8)
            n, _, stats, _ = cv2.connectedComponentsWithStats(mask)
            for x, y, w, h, _area in stats[1:n]:
                if max(w, h) * scale >= self.min_input_px:
                    boxes.append([x, y, x + w, y + h])
                    scores.append(0.5 + 0.001 * max(w, h))  # larger boxes score a little higher
                    labels.append(label)
        order = np.argsort(scores)[::-1]
        labels_arr = np.asarray(labels, np.int64)[order] if labels else np.zeros(0, np.int64)
        return DetectionResult(
            boxes_xyxy=np.asarray(boxes, np.float32).reshape(-1, 4)[order],
            scores=np.asarray(scores, np.float32)[order],
            labels=labels_arr,
            class_names=[self.class_names[int(i)] for i in labels_arr],
        )


def _frame(*squares):
    img = np.full((480, 640, 3), 90, np.uint8)
    for x, y, side, label in squares:
        img[y : y + side, x : x + side] = (255, 0, 0) if label == 0 else (0, 255, 0)
    return img


@pytest.mark.parametrize(
    ("length", "tile", "overlap"), [(640, 366, 44), (480, 274, 44), (640, 320, 44), (100, 150, 10)]
)
def test_tiles_cover_the_frame_and_overlap_by_at_least_the_largest_kept_box(length, tile, overlap):
    starts = tile_origins(length, tile, overlap)
    assert starts[0] == 0
    assert starts[-1] + tile >= length and (tile >= length or starts[-1] + tile == length)
    for a, b in zip(starts, starts[1:], strict=False):
        assert a + tile - b >= overlap  # any box up to `overlap` px lies wholly inside one of two neighbours
    windows = tile_windows(480, 640, TileConfig())
    assert len(windows) == 4 and all(x1 - x0 == 366 and y1 - y0 == 274 for x0, y0, x1, y1 in windows)


def test_a_small_head_found_only_in_a_zoomed_tile_joins_the_frames_boxes_once():
    # a 10 px square is 10 px at the frame's scale (below the finder's 16) and 17.5 px in a tile zoomed 1.75x;
    # the 60 px square is found in the frame and in tiles, but tiles keep only boxes up to 40 px
    finder = _SquareFinder()
    frame = _frame((300, 200, 10, 0), (60, 60, 60, 1))
    plain = finder.detect_batch([frame])[0]
    assert len(plain) == 1 and plain.class_names == ["hex_nut"]

    found = TiledDetector(finder).detect(frame)
    assert sorted(found.class_names) == ["hex_nut", "hex_screw"]
    small = found.boxes_xyxy[np.array(found.class_names) == "hex_screw"]
    np.testing.assert_allclose(small[0], [300, 200, 310, 210], atol=0.5)  # back in frame pixels
    assert list(found.scores) == sorted(found.scores, reverse=True)
    assert finder.batches[-1] == [(480, 640)] + [(274, 366)] * 4  # one batch: the frame, then four tiles


def test_a_box_cut_by_a_tile_edge_is_dropped_and_the_neighbouring_tile_gives_it_whole():
    # a 30 px square (found only zoomed: the finder needs 50 px) straddles x = 366, the right edge of the
    # left tiles, which see a 6 x 30 px sliver of it (overlapping the whole box too little for NMS to
    # remove it); the right tiles, from x = 274, hold it whole
    found = TiledDetector(_SquareFinder(50)).detect(_frame((360, 100, 30, 0)))
    assert len(found) == 1
    np.testing.assert_allclose(found.boxes_xyxy[0], [360, 100, 390, 130], atol=0.5)


class _ShiftingFinder(_SquareFinder):
    """Tiles (crops smaller than the frame) box each square 2 px further right and score it higher."""

    def _find(self, img):
        det = super()._find(img)
        if img.shape[:2] == (480, 640):
            return det
        return DetectionResult(det.boxes_xyxy + np.float32([2, 0, 2, 0]), det.scores + 0.2, det.labels,
                               det.class_names)


def test_a_head_the_frame_found_keeps_the_frames_box_and_weak_tile_boxes_are_left_out():
    frame = _frame((200, 200, 20, 0), (400, 100, 10, 1))
    found = TiledDetector(_ShiftingFinder()).detect(frame)
    assert found.class_names == ["hex_nut", "hex_screw"]  # the tile's nut scores 0.71, the frame's screw 0.52
    np.testing.assert_allclose(found.boxes_xyxy[1], [200, 200, 220, 220])  # the frame's box, not the tile's
    np.testing.assert_allclose(found.scores[1], 0.52, atol=1e-6)
    assert TiledDetector(_ShiftingFinder(), TileConfig(min_score=0.8)).detect(frame).class_names == ["hex_screw"]


def test_a_box_at_the_frame_border_is_kept_and_the_classes_are_kept_apart():
    finder = _SquareFinder()
    found = TiledDetector(finder).detect(_frame((0, 0, 12, 0), (628, 468, 12, 1)))
    assert sorted(found.class_names) == ["hex_nut", "hex_screw"]
    # the same place seen as two classes: class-aware NMS keeps both
    img = _frame((200, 150, 12, 0))
    img[150:162, 206:212] = (0, 255, 0)  # the right half green: a red and a green box side by side
    assert sorted(TiledDetector(finder).detect(img).class_names) == ["hex_nut", "hex_screw"]


def test_tile_config_rejects_a_zoom_that_does_not_zoom():
    with pytest.raises(ValueError, match="zoom must be > 1, got 1.0"):
        TileConfig(zoom=1.0)
    with pytest.raises(ValueError, match="max_box_px"):
        TileConfig(max_box_px=0)
    with pytest.raises(ValueError, match="new_head_max_iou in"):
        TileConfig(new_head_max_iou=1.0)


def test_tiles_add_only_boxes_up_to_the_size_limit():
    # a finder that needs 50 px at its input finds neither square in the frame, both in the 1.75x tiles
    frame = _frame((100, 100, 36, 0), (400, 300, 45, 1))
    assert len(_SquareFinder(50).detect_batch([frame])[0]) == 0
    assert TiledDetector(_SquareFinder(50)).detect(frame).class_names == ["hex_screw"]  # 45 px > 40 px left out
    assert len(TiledDetector(_SquareFinder(50), TileConfig(max_box_px=50)).detect(frame)) == 2


def test_a_detector_and_a_verified_detector_give_their_tiled_versions():
    from activescrew.detection.detector import Detector
    from activescrew.detection.models import build_model
    from activescrew.detection.verifier import VerifiedDetector

    detector = Detector(build_model("yolox-nano", 2).eval(), ["hex_screw", "hex_nut"], input_size=(64, 64))
    tiled = detector.tiled(2.0, 30.0)
    assert tiled.detector is detector and tiled.config == TileConfig(zoom=2.0, max_box_px=30.0)
    verifier = object()
    verified = VerifiedDetector(detector, verifier).tiled(2.0, 30.0)
    assert verified.verifier is verifier and isinstance(verified.detector, TiledDetector)
    assert verified.detector.config.zoom == 2.0
    result = tiled.detect(np.zeros((96, 128, 3), np.uint8))  # the whole frame and its tiles in one batch
    assert result.boxes_xyxy.shape[1] == 4 and len(result.scores) == len(result.class_names)
