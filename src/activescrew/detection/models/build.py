"""Model factory: the official YOLOX sizes and YOLOX-Darknet53."""

from __future__ import annotations

import copy
from dataclasses import dataclass

from torch import nn

from activescrew.detection.models.head import YOLOXHead
from activescrew.detection.models.network_blocks import BN_EPS, BN_MOMENTUM, ConvBNAct
from activescrew.detection.models.pafpn import PAFPN, YOLOFPN
from activescrew.detection.models.yolox import YOLOX


@dataclass(frozen=True)
class ModelSpec:
    """Size of one YOLOX variant."""

    depth: float  # multiplier on the number of CSP bottlenecks (0 for Darknet-53, which has fixed depth)
    width: float  # multiplier on the channel counts
    depthwise: bool = False  # depthwise-separable 3x3 convs (YOLOX-Nano only)
    darknet53: bool = False  # Darknet-53 backbone + YOLOv3 FPN instead of CSPDarknet + PAFPN
    default_input: int = 640  # the input side the official model was trained/evaluated at, px


MODEL_SPECS: dict[str, ModelSpec] = {
    "yolox-nano": ModelSpec(0.33, 0.25, depthwise=True, default_input=416),
    "yolox-tiny": ModelSpec(0.33, 0.375, default_input=416),
    "yolox-s": ModelSpec(0.33, 0.50),
    "yolox-m": ModelSpec(0.67, 0.75),
    "yolox-l": ModelSpec(1.0, 1.0),
    "yolox-x": ModelSpec(1.33, 1.25),
    "yolox-darknet53": ModelSpec(1.0, 1.0, darknet53=True),
}


def canonical_name(name: str) -> str:
    """'YOLOX_S', 'yolox-s', 'yolox_s' -> 'yolox-s'; raises ValueError for unknown names."""
    key = name.strip().lower().replace("_", "-")
    if key == "yolov3":  # the official repository's name for YOLOX-Darknet53
        key = "yolox-darknet53"
    if key not in MODEL_SPECS:
        raise ValueError(f"unknown model {name!r}; expected one of {', '.join(MODEL_SPECS)}")
    return key


def build_model(name: str, num_classes: int) -> YOLOX:
    """Build a freshly initialised YOLOX (train mode) with the official init (BN eps 1e-3, momentum 0.03,
    class/objectness bias prior 0.01)."""
    key = canonical_name(name)
    spec = MODEL_SPECS[key]
    neck: nn.Module
    if spec.darknet53:
        neck = YOLOFPN()
        head = YOLOXHead(num_classes, 1.0, in_channels=(128, 256, 512), act="lrelu")
    else:
        neck = PAFPN(spec.depth, spec.width, depthwise=spec.depthwise)
        head = YOLOXHead(num_classes, spec.width, depthwise=spec.depthwise)
    model = YOLOX(neck, head, name=key)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eps, m.momentum = BN_EPS, BN_MOMENTUM
    return model


def fused_for_inference(model: YOLOX) -> YOLOX:
    """An eval-mode copy with every BatchNorm folded into its conv (faster; outputs equal to ~1e-6
    relative). Its state dict no longer has the official layout: do not save it as a checkpoint."""
    fused = copy.deepcopy(model).eval()
    for m in fused.modules():
        if isinstance(m, ConvBNAct):
            m.fuse_()
    return fused
