"""The training recipe. Defaults follow the paper §3.2.2 where it states them, else official YOLOX."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation (YOLOX defaults for the small models)."""

    mosaic_prob: float = 1.0  # probability of a 4-image Mosaic
    mixup_prob: float = 1.0  # probability of MixUp on a mosaic (YOLOX-s..x; nano/tiny turn MixUp off)
    enable_mixup: bool = True  # MixUp at all
    hsv_prob: float = 1.0  # probability of the HSV colour jitter
    flip_prob: float = 0.5  # probability of a horizontal flip
    degrees: float = 10.0  # random rotation range, +- deg
    translate: float = 0.1  # random translation, +- fraction of the input size
    mosaic_scale: tuple[float, float] = (0.1, 2.0)  # random scale range of the mosaic affine
    mixup_scale: tuple[float, float] = (0.5, 1.5)  # random scale of the MixUp image
    shear: float = 2.0  # random shear range, +- deg


def data_value(data: str | Sequence[str]) -> str | tuple[str, ...]:
    """``TrainConfig.data`` as it is kept: one folder as a string (as older config.json files have it),
    several (a list from the CLI or JSON) as a tuple."""
    if isinstance(data, str):
        return data
    folders = tuple(str(d) for d in data)
    return folders[0] if len(folders) == 1 else folders


def _folders(value: str | tuple[str, ...] | None) -> list[str]:
    if value is None:
        return []
    return [value] if isinstance(value, str) else list(value)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run; saved as ``config.json`` in the run folder."""

    data: str | tuple[str, ...] = ""  # dataset folder (VOC/LabelImg, YOLO or COCO layout), or several, joined
    val_data: str | tuple[str, ...] | None = None  # separate validation folder(s), joined; then all of ``data``
    # is trained on
    format: str | None = None  # "voc" | "yolo" | "coco"; None = detected from the folder
    skip_bad: bool = False  # skip unreadable images / unknown classes with a warning instead of failing
    model: str = "yolox-nano"  # YOLOX variant (the paper trains tiny, s and m)
    weights: str | None = None  # official Megvii .pth or our .safetensors to start from; None = random init
    out: str = "runs/train"  # run folder: checkpoints, config.json, metrics.csv, plots
    epochs: int = 300  # paper §3.2.2: 300 epochs
    batch_size: int = 32  # paper §3.2.2: batch 32 (total over all GPUs)
    img_size: int = 416  # square network input, px (multiple of 32); YOLOX-nano/tiny's official size
    lr_per_image: float = 0.01 / 32  # paper: lr 0.01 at batch 32, scaled linearly with the batch size
    momentum: float = 0.937  # paper §3.2.2: SGD momentum
    nesterov: bool = True  # official YOLOX uses Nesterov momentum
    weight_decay: float = 5e-4  # paper §3.2.2; applied to conv/linear weights only, not BN or biases
    warmup_epochs: int = 5  # quadratic lr warm-up from 0 (official YOLOX)
    min_lr_ratio: float = 0.05  # cosine decay ends at this fraction of the lr (official YOLOX)
    no_aug_epochs: int = 15  # last epochs without Mosaic/MixUp/affine, with the L1 loss on (official YOLOX)
    ema: bool = True  # evaluate and export an exponential moving average of the weights
    ema_decay: float = 0.9998  # EMA decay, ramped in as decay * (1 - exp(-updates / 2000)) (official YOLOX)
    multiscale_range: int = 5  # random input size in img_size +- range * 32 px, 0 = fixed (official YOLOX)
    multiscale_interval: int = 10  # iterations between input-size changes (official YOLOX)
    box_loss: str = "logpolar"  # iou | giou | diou | ciou | logpolar (the paper's proposal)
    radial: str = "log"  # logpolar radius: "log" (log-polar) or "linear" (Eq. 38 as printed)
    box_weight: float = 5.0  # weight of the box loss (official YOLOX reg_weight)
    assigner_center_radius: float = 2.5  # SimOTA centre prior radius in strides (YOLOX paper code)
    assigner_box_prior: bool = True  # SimOTA candidates also include anchors inside the gt box
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # Mosaic/MixUp/HSV/flip/affine settings
    val_fraction: float = 0.1  # paper §3.2.2: 9:1 train/val split when the data has no split
    seed: int = 0  # seeds the split, the augmentation, the shuffling, multi-scale and the weight init
    eval_interval: int = 1  # epochs between mAP evaluations (the last epoch is always evaluated)
    eval_conf: float = 0.001  # score threshold for mAP evaluation (official YOLOX test_conf)
    eval_nms: float = 0.65  # NMS IoU for mAP evaluation (official YOLOX nmsthre)
    precise_bn_batches: int = 0  # >0: re-estimate BN statistics of the evaluated model on this many
    # un-augmented training batches before each evaluation (PreciseBN, Wu & Johnson 2021); 0 = off, as YOLOX
    operating_conf: float = 0.5  # score threshold at which precision/recall are reported
    device: str = "auto"  # "cpu", "cuda", "cuda:N" or "auto" (CUDA if available)
    precision: str = "auto"  # "fp32", "bf16" (CPU autocast) or "fp16" (CUDA AMP); auto = best available
    channels_last: bool | None = None  # NHWC memory format; None = on the CPU (faster there), off on CUDA
    workers: int = 0  # DataLoader worker processes (0 = load in the training process)
    channel_order: str = "rgb"  # input channel order the checkpoint expects ("bgr" for official weights)
    threads: int | None = None  # torch CPU threads; None = torch's default
    cpu_kernels: bool = False  # our fused BatchNorm+SiLU and depthwise-gradient C kernels for bf16 CPU
    # training: 6-9 % faster steps, off because paired fine-tunes with them evaluated worse (docs/detector.md)

    def __post_init__(self) -> None:
        object.__setattr__(self, "data", data_value(self.data))
        if self.val_data is not None and not isinstance(self.val_data, str):
            object.__setattr__(self, "val_data", data_value(self.val_data) if self.val_data else None)
        if self.img_size % 32 or self.img_size <= 0:
            raise ValueError(f"img_size must be a positive multiple of 32, got {self.img_size}")
        if self.box_loss not in ("iou", "giou", "diou", "ciou", "logpolar"):
            raise ValueError(f"box_loss must be iou, giou, diou, ciou or logpolar, got {self.box_loss!r}")
        if self.radial not in ("log", "linear"):
            raise ValueError(f"radial must be log or linear, got {self.radial!r}")
        if self.precision not in ("auto", "fp32", "bf16", "fp16"):
            raise ValueError(f"precision must be auto, fp32, bf16 or fp16, got {self.precision!r}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs}, {self.batch_size}")

    @property
    def data_folders(self) -> list[str]:
        """``data`` as a list of folders."""
        return _folders(self.data)

    @property
    def val_data_folders(self) -> list[str]:
        """``val_data`` as a list of folders (empty: a seeded split of ``data``)."""
        return _folders(self.val_data or None)

    @property
    def lr(self) -> float:
        """Peak learning rate for this batch size."""
        return self.lr_per_image * self.batch_size

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown TrainConfig fields: {sorted(unknown)}")
        values = dict(data)
        if isinstance(values.get("augment"), dict):
            aug = dict(values["augment"])
            for k in ("mosaic_scale", "mixup_scale"):
                if k in aug:
                    aug[k] = tuple(aug[k])
            values["augment"] = AugmentConfig(**aug)
        return cls(**values)

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def replace(self, **changes: Any) -> TrainConfig:
        return replace(self, **changes)
