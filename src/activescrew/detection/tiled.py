"""``TiledDetector``: the whole frame plus overlapping zoomed tiles of it; the tiles add the heads the frame missed.

Heads seen 50-65 deg off their axis from 0.4 m are 5-16 px boxes, below what the network finds
reliably at its input scale; the same heads in a tile that the letterbox scales up by 1.75 are
found more often (docs/detector.md, "Zoomed tiles").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torchvision.ops import batched_nms, box_iou

from activescrew.detection.detector import DetectionResult


@dataclass(frozen=True)
class TileConfig:
    """How a frame is cut into zoomed tiles."""

    zoom: float = 1.75  # each tile spans 1/zoom of the frame's width and height; the letterbox scales it up
    max_box_px: float = 40.0  # a tile's box is kept only when its longer side is at most this (frame px)
    edge_px: float = 2.0  # a tile's box this close to a tile edge inside the frame is cut by it: dropped
    min_score: float = 0.25  # a tile's box needs at least this score (the detector's own threshold applies too)
    new_head_max_iou: float = 0.0  # a tile's box overlapping a frame box by more IoU than this is that box's head

    def __post_init__(self) -> None:
        if not self.zoom > 1.0:
            raise ValueError(f"TileConfig.zoom must be > 1, got {self.zoom}")
        if not self.max_box_px > 0 or self.edge_px < 0:
            raise ValueError(
                f"TileConfig: need max_box_px > 0 and edge_px >= 0, got {self.max_box_px}, {self.edge_px}"
            )
        if not (0 <= self.min_score <= 1 and 0 <= self.new_head_max_iou < 1):
            raise ValueError(
                f"TileConfig: need min_score in [0, 1] and new_head_max_iou in [0, 1), got {self.min_score}, "
                f"{self.new_head_max_iou}"
            )


def tile_origins(length: int, tile: int, min_overlap: float) -> list[int]:
    """Start pixels of tiles of ``tile`` px that cover ``length`` px, each overlapping the next by at
    least ``min_overlap`` px (a box that size fits wholly in one tile); first at 0, last at the end."""
    if tile >= length:
        return [0]
    count = max(2, math.ceil((length - min_overlap) / max(tile - min_overlap, 1.0)))
    return [round(i * (length - tile) / (count - 1)) for i in range(count)]


def tile_windows(height: int, width: int, config: TileConfig) -> list[tuple[int, int, int, int]]:
    """The tiles of a ``height`` x ``width`` frame as (x0, y0, x1, y1) px windows, row by row."""
    tile_w, tile_h = round(width / config.zoom), round(height / config.zoom)
    overlap = config.max_box_px + 2 * config.edge_px
    xs = tile_origins(width, tile_w, overlap)
    ys = tile_origins(height, tile_h, overlap)
    return [(x, y, x + tile_w, y + tile_h) for y in ys for x in xs]


@dataclass
class TiledDetector:
    """A ``Detector`` (``detect_batch``, ``nms_iou``, ``max_detections``, ``class_names``) run on the
    whole frame and on its zoomed tiles in one batch; small boxes from the tiles of heads the frame did
    not find join the frame's."""

    detector: Any
    config: TileConfig = TileConfig()

    @property
    def class_names(self) -> list[str]:
        return list(self.detector.class_names)

    def detect(self, rgb: np.ndarray) -> DetectionResult:
        """Detect in one H x W x 3 uint8 RGB image; boxes in its pixels, scores sorted decreasing. The
        frame's own boxes stay as they are; a tile adds only boxes that overlap none of them."""
        height, width = rgb.shape[:2]
        windows = tile_windows(height, width, self.config)
        frame, *tiles = self.detector.detect_batch([rgb] + [rgb[y0:y1, x0:x1] for x0, y0, x1, y1 in windows])
        kept = [self._kept_tile_boxes(det, window, height, width) for window, det in zip(windows, tiles, strict=True)]
        tile_boxes = torch.from_numpy(np.concatenate([b for b, _, _ in kept]).reshape(-1, 4))  # [T, 4] frame px
        if len(tile_boxes) == 0:
            return frame
        tile_scores = torch.from_numpy(np.concatenate([s for _, s, _ in kept]))  # [T]
        tile_labels = torch.from_numpy(np.concatenate([c for _, _, c in kept]))  # [T]
        keep = batched_nms(tile_boxes, tile_scores, tile_labels, float(self.detector.nms_iou))  # tiles overlap
        frame_boxes = np.asarray(frame.boxes_xyxy, np.float32).reshape(-1, 4)  # [K, 4]
        if len(frame_boxes):
            # a head the frame found keeps the frame's box (the localisation was tuned on those); any
            # overlap with a frame box, of either class, means the frame has that head
            new = box_iou(tile_boxes[keep], torch.from_numpy(frame_boxes)).amax(dim=1) <= self.config.new_head_max_iou
            keep = keep[new]
        boxes = np.concatenate([frame_boxes, tile_boxes[keep].numpy()])
        scores = np.concatenate([np.asarray(frame.scores, np.float32), tile_scores[keep].numpy()])
        labels = np.concatenate([np.asarray(frame.labels, np.int64), tile_labels[keep].numpy()])
        order = np.argsort(-scores, kind="stable")[: int(self.detector.max_detections)]
        names = self.class_names
        return DetectionResult(
            boxes_xyxy=boxes[order],
            scores=scores[order],
            labels=labels[order],
            class_names=[names[int(i)] for i in labels[order]],
        )

    def _kept_tile_boxes(
        self, det: DetectionResult, window: tuple[int, int, int, int], height: int, width: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One tile's boxes (frame px, float32), scores and labels that may join the frame's: small, not
        cut by a tile edge inside the frame, scoring at least ``min_score``."""
        x0, y0, x1, y1 = window
        b = np.asarray(det.boxes_xyxy, np.float32).reshape(-1, 4) + np.array([x0, y0, x0, y0], np.float32)  # [K, 4]
        e = self.config.edge_px
        cut = (
            ((b[:, 0] < x0 + e) & (x0 > 0))
            | ((b[:, 1] < y0 + e) & (y0 > 0))
            | ((b[:, 2] > x1 - e) & (x1 < width))
            | ((b[:, 3] > y1 - e) & (y1 < height))
        )
        small = np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) <= self.config.max_box_px
        scores = np.asarray(det.scores, np.float32).reshape(-1)
        keep = small & ~cut & (scores >= self.config.min_score)
        return b[keep], scores[keep], np.asarray(det.labels, np.int64).reshape(-1)[keep]
