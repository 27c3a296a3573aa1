"""Configuration of the box refiner and its training (no torch here, so the CLI's --help stays fast)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol


class CropSpec(Protocol):
    """What ``refiner.crop_rgbd`` reads of a network's config."""

    @property
    def crop_px(self) -> int: ...
    @property
    def context(self) -> float: ...
    @property
    def depth_unit_m(self) -> float: ...
    @property
    def depth_clip(self) -> float: ...


@dataclass(frozen=True)
class RefinerConfig:
    """Input layout and size of the refiner network (saved with its weights)."""

    crop_px: int = 40  # side of the square network input, px (a multiple of 8)
    context: float = 0.3  # the crop reaches this fraction of the box size beyond each edge, -
    depth_unit_m: float = 0.005  # depth relative to the crop's median is divided by this, m
    depth_clip: float = 4.0  # ...and clipped to +- this (a head is a few units high), -
    max_shift: float = 0.5  # predicted edge moves are clamped to this fraction of the box size, -
    widths: tuple[int, int, int] = (32, 64, 96)  # channels of the three conv stages
    hidden: int = 256  # width of the fully connected layer

    def __post_init__(self) -> None:
        if self.crop_px < 8 or self.crop_px % 8:
            raise ValueError(f"RefinerConfig.crop_px must be a positive multiple of 8, got {self.crop_px}")
        if not 0 <= self.context <= 2:
            raise ValueError(f"RefinerConfig.context must be in [0, 2], got {self.context}")
        if self.depth_unit_m <= 0 or self.depth_clip <= 0 or self.max_shift <= 0:
            raise ValueError("RefinerConfig: depth_unit_m, depth_clip and max_shift must be positive")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RefinerConfig:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if "widths" in known:
            known["widths"] = tuple(int(w) for w in known["widths"])
        return cls(**known)



@dataclass(frozen=True)
class RefinerTrainConfig:
    """Every default is the documented behaviour of `activescrew train-refiner`."""

    data: tuple[str, ...]  # simulator-format dataset folders to train on
    val_data: tuple[str, ...] = ()  # held-out folders; empty: a seeded val_fraction of the training images
    weights: str | None = None  # detector checkpoint whose boxes are refined; None: the shipped model
    out: str = "runs/refiner"  # run folder
    epochs: int = 20  # passes over the training samples
    batch_size: int = 128  # samples per step
    lr: float = 2e-3  # AdamW peak learning rate (linear warm-up over the first epoch, cosine decay)
    weight_decay: float = 1e-4  # AdamW weight decay
    detect_conf: float = 0.05  # detector boxes scoring at least this become samples
    match_iou: float = 0.5  # ...when they overlap a truth box by at least this IoU
    min_visible: float = 0.3  # truth screws less visible than this are not targets (COCO crowd in the benchmarks)
    val_fraction: float = 0.1  # share of training images held out when val_data is empty
    beta: float = 0.02  # smooth-L1 transition of the offset loss, box fractions
    seed: int = 0  # shuffling, flips and the split
    threads: int = 0  # torch CPU threads; 0 = torch's default
    refiner: RefinerConfig = field(default_factory=RefinerConfig)  # network input and size

    def __post_init__(self) -> None:
        if not self.data:
            raise ValueError("RefinerTrainConfig.data: give at least one dataset folder")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs} and {self.batch_size}")
        if not 0 < self.match_iou < 1 or not 0 <= self.val_fraction < 1:
            raise ValueError("match_iou must be in (0, 1) and val_fraction in [0, 1)")

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @classmethod
    def from_json(cls, text: str) -> RefinerTrainConfig:
        d = json.loads(text)
        d["data"] = tuple(d["data"])
        d["val_data"] = tuple(d.get("val_data", ()))
        d["refiner"] = RefinerConfig.from_dict(d.get("refiner", {}))
        return cls(**d)
