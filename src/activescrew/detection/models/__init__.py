"""YOLOX networks with the official Megvii parameter layout."""

from activescrew.detection.models.build import (
    MODEL_SPECS,
    ModelSpec,
    build_model,
    canonical_name,
    fused_for_inference,
)
from activescrew.detection.models.head import YOLOXHead
from activescrew.detection.models.yolox import YOLOX

__all__ = [
    "MODEL_SPECS",
    "YOLOX",
    "ModelSpec",
    "YOLOXHead",
    "build_model",
    "canonical_name",
    "fused_for_inference",
]
