"""Pre- and post-processing around the YOLOX network: letterbox, confidence filter + NMS, rescaling.

Boxes are ``xyxy`` in continuous edge coordinates (CONVENTIONS.md): pixel column i covers [i, i+1).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import cv2
import numpy as np
import torch
import torchvision

from activescrew.detection.types import Detections

ChannelOrder = Literal["rgb", "bgr"]
PAD_VALUE = 114  # grey used by the official YOLOX preprocessing for the padded area


def letterbox(
    rgb: np.ndarray, input_size: Sequence[int], channel_order: ChannelOrder = "rgb"
) -> tuple[torch.Tensor, tuple[float, float], tuple[float, float]]:
    """Resize keeping the aspect ratio, place top-left on a 114-grey canvas, as official YOLOX does.

    ``rgb``: H x W x 3 uint8 RGB. ``input_size``: (height, width) of the network input, px.
    Returns the float32 tensor [3, H_in, W_in] with pixel values 0..255 (no normalisation) in
    ``channel_order`` (official COCO weights were trained on BGR), the scale (sx, sy) = resized / original
    size and the padding (pad_x, pad_y) in input px (always (0, 0): top-left placement).
    Map boxes back with ``boxes_to_original``.
    """
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        desc = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise ValueError(f"image must be an H x W x 3 uint8 RGB array, got {desc}")
    if channel_order not in ("rgb", "bgr"):
        raise ValueError(f"channel_order must be 'rgb' or 'bgr', got {channel_order!r}")
    in_h, in_w = int(input_size[0]), int(input_size[1])
    if in_h < 1 or in_w < 1:  # would return an empty canvas (numpy broadcasts the 1-px resize into it)
        raise ValueError(f"input_size must be (height, width) >= 1 px, got {tuple(input_size)}")
    h, w = rgb.shape[:2]
    if h == 0 or w == 0:
        raise ValueError(f"image is empty: shape {rgb.shape}")
    r = min(in_h / h, in_w / w)
    # The epsilon keeps e.g. 999 * (416 / 999) from truncating to 415.
    new_w = max(1, min(in_w, int(w * r + 1e-6)))
    new_h = max(1, min(in_h, int(h * r + 1e-6)))
    resized = (
        rgb if (new_w, new_h) == (w, h) else cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    )
    canvas = np.full((in_h, in_w, 3), PAD_VALUE, dtype=np.uint8)
    canvas[:new_h, :new_w] = resized if channel_order == "rgb" else resized[..., ::-1]
    tensor = torch.from_numpy(np.ascontiguousarray(canvas.transpose(2, 0, 1))).float()
    return tensor, (new_w / w, new_h / h), (0.0, 0.0)


def boxes_to_input(
    boxes_xyxy: torch.Tensor, scale: tuple[float, float], pad: tuple[float, float]
) -> torch.Tensor:
    """Original-image boxes [N, 4] (px) -> network-input boxes (px), the inverse of ``boxes_to_original``."""
    s = boxes_xyxy.new_tensor([scale[0], scale[1], scale[0], scale[1]])
    p = boxes_xyxy.new_tensor([pad[0], pad[1], pad[0], pad[1]])
    return boxes_xyxy * s + p


def boxes_to_original(
    boxes_xyxy: torch.Tensor,
    scale: tuple[float, float],
    pad: tuple[float, float],
    image_hw: tuple[int, int] | None = None,
) -> torch.Tensor:
    """Network-input boxes [N, 4] (px) -> original-image boxes (px); clipped to the image if ``image_hw``."""
    s = boxes_xyxy.new_tensor([scale[0], scale[1], scale[0], scale[1]])
    p = boxes_xyxy.new_tensor([pad[0], pad[1], pad[0], pad[1]])
    out = (boxes_xyxy - p) / s
    if image_hw is not None:
        h, w = image_hw
        out = torch.minimum(out.clamp(min=0.0), out.new_tensor([w, h, w, h]))
    return out


def per_class_nms(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, iou: float) -> torch.Tensor:
    """Indices kept by NMS within each class, by decreasing score (``torchvision.ops.batched_nms``'s
    result, one ``nms`` per class).

    ``batched_nms`` itself shifts each class's boxes by a multiple of the largest coordinate; at a low
    confidence threshold some anchor's box is ~1e9 px wide, and in float32 the shift then rounds the
    other classes' boxes to a grid of hundreds of pixels, so their duplicates are no longer suppressed
    (measured: 45 boxes above 0.25 at threshold 0.001 where 0.25 gives 15).
    """
    kept = [ids[torchvision.ops.nms(boxes[ids], scores[ids], iou)] for ids in
            (torch.nonzero(labels == c).flatten() for c in torch.unique(labels))]
    if not kept:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    idx = torch.cat(kept)
    return idx[torch.argsort(scores[idx], descending=True, stable=True)]


def postprocess(
    outputs: torch.Tensor,
    conf_threshold: float = 0.25,
    nms_iou: float = 0.45,
    class_agnostic: bool = False,
    max_detections: int = 300,
) -> list[Detections]:
    """Decoded network output [B, A, 5 + C] -> per image detections in network-input pixels.

    score = objectness * best class score; anchors with score < ``conf_threshold`` are dropped, then NMS
    at IoU ``nms_iou`` (per class unless ``class_agnostic``), keeping the ``max_detections`` best, sorted
    by decreasing score. The default threshold 0.25 is an operating point for deployment; evaluation
    (mAP) should use a low threshold such as 0.001 so the PR curve is complete.
    """
    if outputs.ndim != 3 or outputs.shape[-1] < 6:
        raise ValueError(f"outputs must be [B, A, 5 + num_classes], got shape {tuple(outputs.shape)}")
    if not 0.0 <= nms_iou <= 1.0:
        raise ValueError(f"nms_iou must be in [0, 1], got {nms_iou}")
    if max_detections < 0:  # a negative slice bound would silently drop the lowest-scoring detections
        raise ValueError(f"max_detections must be >= 0, got {max_detections}")
    outputs = outputs.float()
    boxes_all = torchvision.ops.box_convert(outputs[..., :4], "cxcywh", "xyxy")
    cls_score, cls_label = outputs[..., 5:].max(dim=-1)
    score_all = outputs[..., 4] * cls_score
    results: list[Detections] = []
    for b in range(outputs.shape[0]):
        # an anchor whose exp() overflowed has no box; it is no detection either
        keep = (score_all[b] >= conf_threshold) & torch.isfinite(boxes_all[b]).all(dim=-1)
        boxes, scores, labels = boxes_all[b][keep], score_all[b][keep], cls_label[b][keep]
        if class_agnostic:
            idx = torchvision.ops.nms(boxes, scores, nms_iou)
        else:
            idx = per_class_nms(boxes, scores, labels, nms_iou)
        idx = idx[:max_detections]
        results.append(Detections(boxes=boxes[idx], scores=scores[idx], labels=labels[idx].long()))
    return results
