"""Configuration of the detection verifier and its training (no torch here, so the CLI's --help stays fast)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass(frozen=True)
class VerifierConfig:
    """Input layout and size of the verifier network (saved with its weights)."""

    class_names: tuple[str, ...] = ("hex_screw", "hex_nut")  # the detector's classes, in its order
    crop_px: int = 40  # side of the square network input, px (a multiple of 8)
    context: float = 0.5  # the crop reaches this fraction of the box size beyond each edge, -
    depth_unit_m: float = 0.005  # depth relative to the crop's median is divided by this, m
    depth_clip: float = 4.0  # ...and clipped to +- this (a head is a few units high), -
    widths: tuple[int, int, int] = (16, 32, 48)  # channels of the three conv stages
    hidden: int = 256  # width of the fully connected layer

    def __post_init__(self) -> None:
        if not self.class_names or len(set(self.class_names)) != len(self.class_names):
            raise ValueError(f"VerifierConfig.class_names must be distinct and not empty, got {self.class_names}")
        if self.crop_px < 8 or self.crop_px % 8:
            raise ValueError(f"VerifierConfig.crop_px must be a positive multiple of 8, got {self.crop_px}")
        if not 0 <= self.context <= 2:
            raise ValueError(f"VerifierConfig.context must be in [0, 2], got {self.context}")
        if self.depth_unit_m <= 0 or self.depth_clip <= 0:
            raise ValueError("VerifierConfig: depth_unit_m and depth_clip must be positive")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VerifierConfig:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if "class_names" in known:
            known["class_names"] = tuple(str(n) for n in known["class_names"])
        if "widths" in known:
            known["widths"] = tuple(int(w) for w in known["widths"])
        return cls(**known)


@dataclass(frozen=True)
class VerifierTrainConfig:
    """Every default is the documented behaviour of `activescrew train-verifier`."""

    data: tuple[str, ...]  # simulator-format dataset folders to train on
    val_data: tuple[str, ...] = ()  # held-out folders; empty: a seeded val_fraction of the training images
    weights: str | None = None  # detector checkpoint whose boxes are checked; None: the shipped model
    # verifier checkpoint to start from (fine-tuning; its input layout and classes become ``verifier``);
    # None: random initialisation
    init: str | None = None
    out: str = "runs/verifier"  # run folder
    epochs: int = 8  # passes over the training samples
    batch_size: int = 256  # samples per step
    lr: float = 2e-3  # AdamW peak learning rate (linear warm-up over the first epoch, cosine decay)
    weight_decay: float = 1e-4  # AdamW weight decay
    detect_conf: float = 0.05  # every detector box scoring at least this becomes a sample
    # > 1: the boxes that zoomed tiles add (detection.tiled, as in the map's tiled views) become samples
    # too, from tiles spanning 1/tile_zoom of the frame; 1 = the whole frame's boxes only, -
    tile_zoom: float = 1.0
    tile_max_box_px: float = 40.0  # ...a tile's box joins when its longer side is at most this, px
    match_iou: float = 0.5  # ...labelled with the class of the truth box it overlaps by this IoU, else background
    val_fraction: float = 0.1  # share of training images held out when val_data is empty
    seed: int = 0  # shuffling, flips and the split
    threads: int = 0  # torch CPU threads; 0 = torch's default
    verifier: VerifierConfig = field(default_factory=VerifierConfig)  # network input, size and classes

    def __post_init__(self) -> None:
        if not self.data:
            raise ValueError("VerifierTrainConfig.data: give at least one dataset folder")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs} and {self.batch_size}")
        if not 0 < self.match_iou < 1 or not 0 <= self.val_fraction < 1:
            raise ValueError("match_iou must be in (0, 1) and val_fraction in [0, 1)")
        if not 0 <= self.detect_conf < 1:
            raise ValueError(f"detect_conf must be in [0, 1), got {self.detect_conf}")
        if not self.tile_zoom >= 1 or not self.tile_max_box_px > 0:
            raise ValueError(
                f"tile_zoom must be >= 1 (1 = no tiles) and tile_max_box_px > 0, got {self.tile_zoom} and "
                f"{self.tile_max_box_px}"
            )

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @classmethod
    def from_json(cls, text: str) -> VerifierTrainConfig:
        d = json.loads(text)
        d["data"] = tuple(d["data"])
        d["val_data"] = tuple(d.get("val_data", ()))
        d["verifier"] = VerifierConfig.from_dict(d.get("verifier", {}))
        return cls(**d)
