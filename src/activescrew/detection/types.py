"""Data passed between the YOLOX model, its loss and post-processing."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypedDict

import torch


@dataclass
class HeadOutputs:
    """Training-time outputs of the YOLOX head, concatenated over the FPN levels (A anchors in all).

    Boxes are decoded in float32 even under autocast: bf16 rounds 416-px coordinates to about 2 px.
    """

    boxes_cxcywh: torch.Tensor  # [B, A, 4] decoded boxes, input-image pixels, float32
    objectness_logits: torch.Tensor  # [B, A] objectness before sigmoid
    class_logits: torch.Tensor  # [B, A, C] class scores before sigmoid
    raw_regression: torch.Tensor  # [B, A, 4] undecoded (dx, dy, log w, log h) for the L1 loss
    grid_xy: torch.Tensor  # [A, 2] grid cell (x, y) index of each anchor
    strides: torch.Tensor  # [A] stride of each anchor's level, px


class Target(TypedDict):
    """Ground truth for one image, in the network's input pixels (after letterbox/augmentation)."""

    boxes: torch.Tensor  # [N, 4] xyxy, float32
    labels: torch.Tensor  # [N] int64 class indices


class Detections(TypedDict):
    """Post-processed detections for one image, in original-image pixels."""

    boxes: torch.Tensor  # [K, 4] xyxy
    scores: torch.Tensor  # [K] obj * cls confidence
    labels: torch.Tensor  # [K] int64
