"""Learned box refinement: a small CNN moves each box edge onto the screw's outline from an RGB-D crop.

The detector's boxes are good enough for IoU 0.5 but often 1-2 px off an edge, which at the
20-25 px heads of an aligned view costs IoU 0.75 (the paper's key metric, Table 2). The refiner
sees the box with some context (colour, depth relative to the crop, depth validity) and predicts
the four edge offsets as fractions of the box size, like the second stage of a two-stage detector.
It is trained on the shipped detector's own boxes (``activescrew train-refiner``), so it learns
that detector's errors.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from activescrew.detection.checkpoint import load_crop_net, save_crop_net
from activescrew.detection.refiner_config import CropSpec, RefinerConfig

FORMAT = "activescrew-box-refiner"
FORMAT_VERSION = 1
CHANNELS = 5  # R, G, B, relative depth, depth valid


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def crop_features(widths: tuple[int, int, int]) -> nn.Sequential:
    """[N, 5, S, S] crops -> [N, widths[2], S / 8, S / 8]: three stages of two 3x3 conv blocks and a max-pool
    (the box refiner's and the detection verifier's trunk)."""
    w1, w2, w3 = widths
    return nn.Sequential(
        _block(CHANNELS, w1), _block(w1, w1), nn.MaxPool2d(2),
        _block(w1, w2), _block(w2, w2), nn.MaxPool2d(2),
        _block(w2, w3), _block(w3, w3), nn.MaxPool2d(2),
    )


class BoxRefinerNet(nn.Module):
    """[N, 5, S, S] crops -> [N, 4] edge offsets (x1, y1, x2, y2) as fractions of box width/height."""

    def __init__(self, config: RefinerConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or RefinerConfig()
        self.features = crop_features(cfg.widths)
        side = cfg.crop_px // 8
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(cfg.widths[2] * side * side, cfg.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(cfg.hidden, 4),
        )

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(crops))  # [N, 4]


def build_box_refiner(config: RefinerConfig | None = None) -> BoxRefinerNet:
    return BoxRefinerNet(config)


def crop_rgbd(
    rgb: ArrayLike, depth_m: ArrayLike, boxes_xyxy: ArrayLike, config: CropSpec | None = None
) -> NDArray[np.float32]:
    """Network inputs [N, 5, S, S] for boxes (xyxy edge coordinates, px) in an RGB image and its aligned depth (m).

    Each crop spans the box plus ``context`` of its size on every side, resampled bilinearly to
    S x S; depth is interpolated from valid pixels only, and a crop pixel touching invalid depth
    (<= 0.1 m or not finite) is 0 with valid = 0. Depth becomes height above the crop's median in
    ``depth_unit_m``.
    """
    cfg = config or RefinerConfig()
    image = np.asarray(rgb)
    depth = np.asarray(depth_m, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"crop_rgbd: rgb must be HxWx3 uint8, got {image.shape} {image.dtype}")
    if depth.shape != image.shape[:2]:
        raise ValueError(f"crop_rgbd: depth {depth.shape} does not match the image {image.shape[:2]}")
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    known = (np.isfinite(depth) & (depth > 0.1)).astype(np.float32)
    depth = np.where(known > 0, depth, 0.0).astype(np.float32)
    s = cfg.crop_px
    out = np.zeros((len(boxes), CHANNELS, s, s), dtype=np.float32)
    flags = cv2.WARP_INVERSE_MAP
    for i, (x1, y1, x2, y2) in enumerate(boxes):
        hw = max(x2 - x1, 2.0) * (0.5 + cfg.context)
        hh = max(y2 - y1, 2.0) * (0.5 + cfg.context)
        cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
        # output pixel centre j + 0.5 lands at cx - hw + (j + 0.5) * 2hw / s (edge coordinates); OpenCV
        # puts pixel centres at integers, hence the half-pixel terms
        M = np.array([[2 * hw / s, 0.0, cx - hw], [0.0, 2 * hh / s, cy - hh]])
        M[:, 2] += M[:, :2] @ np.array([0.5, 0.5]) - 0.5
        colour = cv2.warpAffine(image, M, (s, s), flags=cv2.INTER_LINEAR | flags, borderMode=cv2.BORDER_CONSTANT)
        z_sum = cv2.warpAffine(depth * known, M, (s, s), flags=cv2.INTER_LINEAR | flags, borderMode=cv2.BORDER_CONSTANT)
        weight = cv2.warpAffine(known, M, (s, s), flags=cv2.INTER_LINEAR | flags, borderMode=cv2.BORDER_CONSTANT)
        valid = weight > 0.999
        z = np.where(valid, z_sum / np.maximum(weight, 1e-6), 0.0)
        ref = float(np.median(z[valid])) if valid.any() else 0.0
        out[i, :3] = colour.transpose(2, 0, 1).astype(np.float32) / 255.0 - 0.5
        out[i, 3] = np.where(valid, np.clip((ref - z) / cfg.depth_unit_m, -cfg.depth_clip, cfg.depth_clip), 0.0)
        out[i, 4] = valid
    return out


def box_scale(boxes: torch.Tensor) -> torch.Tensor:
    """[N, 4] (w, h, w, h) of xyxy boxes, at least 2 px, the unit of the refiner's offsets."""
    return (boxes[:, 2:] - boxes[:, :2]).clamp(min=2.0).repeat(1, 2)


def apply_offsets(boxes: torch.Tensor, offsets: torch.Tensor, max_shift: float) -> torch.Tensor:
    """Boxes [N, 4] moved by offsets [N, 4] (fractions of the box size, clamped to +- max_shift)."""
    moved = boxes + offsets.clamp(-max_shift, max_shift) * box_scale(boxes)
    x1 = torch.minimum(moved[:, 0], moved[:, 2])
    x2 = torch.maximum(moved[:, 0], moved[:, 2])
    y1 = torch.minimum(moved[:, 1], moved[:, 3])
    y2 = torch.maximum(moved[:, 1], moved[:, 3])
    return torch.stack([x1, y1, x2, y2], 1)


@dataclass
class BoxRefiner:
    """Inference wrapper: ``BoxRefiner.from_checkpoint(path).refine(rgb, depth_m, boxes)``."""

    net: BoxRefinerNet
    meta: dict[str, Any] = field(default_factory=dict)
    batch_size: int = 256  # crops per forward pass
    passes: int = 1  # the refined boxes are refined again this many times in all (iterative regression)

    def __post_init__(self) -> None:
        if self.passes < 1:
            raise ValueError(f"BoxRefiner.passes must be >= 1, got {self.passes}")

    @property
    def config(self) -> RefinerConfig:
        return self.net.config

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike[str]) -> BoxRefiner:
        net, meta = load_refiner(path)
        return cls(net, meta, passes=int(meta.get("passes", 1)))

    @torch.no_grad()
    def refine(self, rgb: ArrayLike, depth_m: ArrayLike, boxes_xyxy: ArrayLike) -> NDArray[np.float32]:
        """Refined boxes [N, 4] (xyxy edge coordinates, px), clipped to the image; order kept."""
        boxes = np.asarray(boxes_xyxy, dtype=np.float32).reshape(-1, 4)
        if len(boxes) == 0:
            return boxes.copy()
        self.net.eval()
        h, w = np.asarray(depth_m).shape[:2]
        out = boxes
        for _ in range(self.passes):
            crops = torch.from_numpy(crop_rgbd(rgb, depth_m, out, self.config))
            offsets = torch.cat(
                [self.net(crops[i : i + self.batch_size]) for i in range(0, len(crops), self.batch_size)]
            )
            out = apply_offsets(torch.from_numpy(out), offsets, self.config.max_shift).numpy()
            out[:, [0, 2]] = out[:, [0, 2]].clip(0, w)
            out[:, [1, 3]] = out[:, [1, 3]].clip(0, h)
        return out.astype(np.float32)


def save_refiner(path_stem: str | os.PathLike[str], net: BoxRefinerNet, meta: dict[str, Any]) -> tuple[Path, Path]:
    """Write ``<stem>.safetensors`` and ``<stem>.json`` (config + ``meta``), each atomically."""
    return save_crop_net(path_stem, net, net.config, meta, FORMAT, FORMAT_VERSION)


def load_refiner(path: str | os.PathLike[str]) -> tuple[BoxRefinerNet, dict[str, Any]]:
    """A refiner saved by ``save_refiner`` (eval mode) and its metadata; no pickle is read."""
    net, meta = load_crop_net(path, FORMAT, "box refiner", lambda d: build_box_refiner(RefinerConfig.from_dict(d)))
    assert isinstance(net, BoxRefinerNet)
    return net, meta
