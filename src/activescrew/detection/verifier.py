"""Learned detection check: a small CNN rescores each detector box from an RGB-D crop.

The detector scores a box from colour alone, at the input scale, in one pass over the image. Heads
seen 50-66° off their axis or 10-15 px wide score 0.3-0.6 whether they are real or a cable's edge,
and the map then drops real heads with its phantoms. The verifier sees each box with more context,
colour and depth relative to the crop (a head stands a few millimetres above its plane), plus the
detector's score, the box size and class. It predicts background or one of the detector's classes,
and is trained on the detector's own boxes (``activescrew train-verifier``), so it learns that
detector's mistakes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from activescrew.detection.checkpoint import load_crop_net, save_crop_net
from activescrew.detection.detector import DetectionResult
from activescrew.detection.refiner import crop_features, crop_rgbd
from activescrew.detection.verifier_config import VerifierConfig

FORMAT = "activescrew-detection-verifier"
FORMAT_VERSION = 1


class DetectionVerifierNet(nn.Module):
    """[N, 5, S, S] crops and [N, 3 + C] box features -> [N, 1 + C] logits (background, classes)."""

    def __init__(self, config: VerifierConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or VerifierConfig()
        self.features = crop_features(cfg.widths)
        side = cfg.crop_px // 8
        n = len(cfg.class_names)
        self.head = nn.Sequential(
            nn.Linear(cfg.widths[2] * side * side + 3 + n, cfg.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(cfg.hidden, 1 + n),
        )

    def forward(self, crops: torch.Tensor, box_features: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.features(crops).flatten(1), box_features], 1))  # [N, 1 + C]


def build_verifier(config: VerifierConfig | None = None) -> DetectionVerifierNet:
    return DetectionVerifierNet(config)


def box_features(
    scores: ArrayLike, boxes_xyxy: ArrayLike, labels: ArrayLike, num_classes: int
) -> NDArray[np.float32]:
    """[N, 3 + C]: detector score, log box width and height (px, scaled to about [-1, 1]), one-hot class."""
    s = np.asarray(scores, dtype=np.float32).reshape(-1)
    b = np.asarray(boxes_xyxy, dtype=np.float32).reshape(-1, 4)
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)
    if not (len(s) == len(b) == len(lab)):
        raise ValueError(f"box_features: {len(s)} scores, {len(b)} boxes and {len(lab)} labels")
    if len(lab) and (lab.min() < 0 or lab.max() >= num_classes):
        raise ValueError(f"box_features: labels must be in [0, {num_classes}), got {lab.min()}..{lab.max()}")
    w = np.maximum(b[:, 2] - b[:, 0], 1.0)
    h = np.maximum(b[:, 3] - b[:, 1], 1.0)
    one_hot = np.eye(num_classes, dtype=np.float32)[lab]
    return np.concatenate([s[:, None], (np.log(w) / 3 - 1)[:, None], (np.log(h) / 3 - 1)[:, None], one_hot], 1)


@dataclass
class DetectionVerifier:
    """Inference wrapper: ``DetectionVerifier.from_checkpoint(path).verify(rgb, depth_m, detections)``."""

    net: DetectionVerifierNet
    meta: dict[str, Any] = field(default_factory=dict)
    batch_size: int = 256  # crops per forward pass

    @property
    def config(self) -> VerifierConfig:
        return self.net.config

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike[str]) -> DetectionVerifier:
        net, meta = load_verifier(path)
        return cls(net, meta)

    @torch.no_grad()
    def probabilities(self, rgb: ArrayLike, depth_m: ArrayLike, detections: Any) -> NDArray[np.float32]:
        """[K, 1 + C] probabilities (background, then the classes in ``config.class_names``) of the boxes
        of ``detections`` (anything with boxes_xyxy px, scores, class_names)."""
        names = list(self.config.class_names)
        unknown = sorted({n for n in detections.class_names if n not in names})
        if unknown:
            raise ValueError(f"the verifier knows the classes {names}, the detector gave {unknown}")
        boxes = np.asarray(detections.boxes_xyxy, dtype=np.float32).reshape(-1, 4)
        if len(boxes) == 0:
            return np.zeros((0, 1 + len(names)), dtype=np.float32)
        self.net.eval()
        labels = [names.index(n) for n in detections.class_names]
        crops = torch.from_numpy(crop_rgbd(rgb, depth_m, boxes, self.config))
        feats = torch.from_numpy(box_features(detections.scores, boxes, labels, len(names)))
        logits = torch.cat(
            [
                self.net(crops[i : i + self.batch_size], feats[i : i + self.batch_size])
                for i in range(0, len(crops), self.batch_size)
            ]
        )
        return logits.softmax(1).numpy().astype(np.float32)

    def most_likely(
        self, rgb: ArrayLike, depth_m: ArrayLike, detections: Any
    ) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        """[K] index of each box's most likely class (in ``config.class_names``) and [K] its probability."""
        p = self.probabilities(rgb, depth_m, detections)
        cls = p[:, 1:].argmax(1).astype(np.int64) if len(p) else np.zeros(0, dtype=np.int64)
        return cls, p[np.arange(len(p)), 1 + cls].astype(np.float32)

    def verify(self, rgb: ArrayLike, depth_m: ArrayLike, detections: Any, keep_threshold: float = 0.5) -> Any:
        """``detections`` (a dataclass such as DetectionResult) with each box's class and score replaced by
        the verifier's most likely class and its probability, without the boxes below ``keep_threshold``;
        ordered by the new score."""
        cls, score = self.most_likely(rgb, depth_m, detections)
        keep = np.flatnonzero(score >= keep_threshold)
        keep = keep[np.argsort(-score[keep], kind="stable")]
        names = list(self.config.class_names)
        return replace(
            detections,
            boxes_xyxy=np.asarray(detections.boxes_xyxy, dtype=np.float32).reshape(-1, 4)[keep],
            scores=score[keep].astype(np.float32),
            labels=cls[keep].astype(np.int64),
            class_names=[names[int(c)] for c in cls[keep]],
        )


@dataclass(frozen=True)
class VerifiedDetections(DetectionResult):
    """The detector's boxes, classes and scores as it gave them, with the verifier's verdict beside them."""

    verified: list[tuple[str, float]] = field(default_factory=list)  # [K] most likely class and its probability


@dataclass
class VerifiedDetector:
    """A detector whose boxes the verifier checks; ``detect_rgbd(rgb, depth_m)`` is its interface. Boxes,
    classes and scores stay the detector's: what to make of the verdict is the caller's (the map's
    final fusion takes it, its scan does not)."""

    detector: Any  # anything with detect(rgb) -> a DetectionResult-like dataclass
    verifier: DetectionVerifier

    @property
    def class_names(self) -> list[str]:
        return list(self.verifier.config.class_names)

    def detect(self, rgb: NDArray[np.uint8]) -> Any:
        raise TypeError("VerifiedDetector needs the depth image: call detect_rgbd(rgb, depth_m)")

    def tiled(self, zoom: float = 1.75, max_box_px: float = 40.0) -> VerifiedDetector:
        """The same verifier over ``detector.tiled(zoom, max_box_px)`` (the detector must have ``tiled``)."""
        return VerifiedDetector(self.detector.tiled(zoom, max_box_px), self.verifier)

    def detect_rgbd(self, rgb: NDArray[np.uint8], depth_m: NDArray[np.floating]) -> VerifiedDetections:
        det = self.detector.detect(rgb)
        cls, score = self.verifier.most_likely(rgb, depth_m, det)
        names = self.class_names
        return VerifiedDetections(
            boxes_xyxy=np.asarray(det.boxes_xyxy, dtype=np.float32).reshape(-1, 4),
            scores=np.asarray(det.scores, dtype=np.float32).reshape(-1),
            labels=np.asarray(det.labels, dtype=np.int64).reshape(-1),
            class_names=list(det.class_names),
            verified=[(names[int(c)], float(s)) for c, s in zip(cls, score, strict=True)],
        )


def save_verifier(
    path_stem: str | os.PathLike[str], net: DetectionVerifierNet, meta: dict[str, Any]
) -> tuple[Path, Path]:
    """Write ``<stem>.safetensors`` and ``<stem>.json`` (config + ``meta``), each atomically."""
    return save_crop_net(path_stem, net, net.config, meta, FORMAT, FORMAT_VERSION)


def load_verifier(path: str | os.PathLike[str]) -> tuple[DetectionVerifierNet, dict[str, Any]]:
    """A verifier saved by ``save_verifier`` (eval mode) and its metadata; no pickle is read."""
    net, meta = load_crop_net(path, FORMAT, "detection verifier", lambda d: build_verifier(VerifierConfig.from_dict(d)))
    assert isinstance(net, DetectionVerifierNet)
    return net, meta
