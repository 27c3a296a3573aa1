"""Format detection, splits, training augmentation (Mosaic, MixUp, random affine, HSV, flip) and batching.

Network inputs are float32 [3, S, S] pixel values 0..255 in RGB (or BGR, ``channel_order``), letterboxed
top-left on 114 grey like ``activescrew.detection.postprocess.letterbox``; targets are xyxy in input px.
Every random choice comes from ``np.random.default_rng((seed, epoch, index))``, so an epoch's batches
are reproducible (also after a resume) and independent of the number of loader workers.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from activescrew.detection.data.coco import read_coco
from activescrew.detection.data.common import (
    DEFAULT_CLASS_NAMES,
    AnnotationError,
    AnnotationWarning,
    Sample,
    image_size,
    split_paths,
)
from activescrew.detection.data.voc import read_voc
from activescrew.detection.data.yolo import read_data_yaml, read_yolo
from activescrew.detection.engine.config import AugmentConfig

Format = Literal["voc", "yolo", "coco"]
COCO_FILE = "annotations.json"  # the simulator's COCO layout: root/annotations.json, images in root/images/
ROBOFLOW_COCO_FILE = "_annotations.coco.json"  # Roboflow's COCO export: one per split folder, images beside it
PAD_VALUE = 114  # grey of the padded area, as the official YOLOX preprocessing
MIN_BOX_PX = 2.0  # boxes narrower or lower than this after augmentation are dropped (YOLOX wh_thr)


@dataclass
class DatasetIndex:
    """A dataset on disk, read and split; class names are defined here only."""

    root: Path
    format: Format
    class_names: list[str]
    train: list[Sample]
    val: list[Sample]


def coco_files(root: Path) -> dict[str, Path]:
    """The COCO files of a dataset folder per split ('train', 'val', 'test'), or {'all': file}; empty if
    it has none: ``root/annotations.json``, or Roboflow's ``root/<split>/_annotations.coco.json`` for
    splits ``train``, ``valid``/``val``, ``test`` (or one ``root/_annotations.coco.json``)."""
    if (root / COCO_FILE).is_file():
        return {"all": root / COCO_FILE}
    return split_paths(root, ROBOFLOW_COCO_FILE, Path.is_file)


def detect_format(root: Path) -> Format:
    """'coco' for ``annotations.json`` or Roboflow's ``_annotations.coco.json`` files, 'yolo' for a
    data.yaml or labels/ folders, 'voc' for XML."""
    if coco_files(root):
        return "coco"
    if (root / "data.yaml").is_file() or (root / "labels").is_dir() or (root / "train" / "labels").is_dir():
        return "yolo"
    if (root / "Annotations").is_dir() or any(root.glob("*.xml")):
        return "voc"
    raise AnnotationError(f"{root}: cannot tell the dataset format (no annotations.json, "
                          "<split>/_annotations.coco.json, data.yaml, labels/ or Annotations/); pass --format")


def split_samples(samples: list[Sample], val_fraction: float = 0.1, seed: int = 0) -> tuple[list[Sample], list[Sample]]:
    """Seeded train/val split by scene group (default 9:1, paper §3.2.2); at least one val image."""
    groups = sorted({s.group for s in samples})
    rng = np.random.default_rng(seed)
    order = [groups[i] for i in rng.permutation(len(groups))]
    target = max(1, round(val_fraction * len(samples)))
    val_groups: set[str] = set()
    count = 0
    for g in order:
        if count >= target or len(val_groups) == len(groups) - 1:
            break
        val_groups.add(g)
        count += sum(s.group == g for s in samples)
    return [s for s in samples if s.group not in val_groups], [s for s in samples if s.group in val_groups]


def load_dataset(
    root: str | Path,
    format: Format | None = None,
    skip_bad: bool = False,
    class_names: Sequence[str] | None = None,
    val_fraction: float = 0.1,
    seed: int = 0,
) -> DatasetIndex:
    """Read a dataset folder; use its own train/val split if it has one, else a seeded grouped split
    (a folder of one image gives it as ``train`` and an empty ``val``).

    Class names: ``class_names`` if given, else the file's own (COCO categories, data.yaml), else
    ``root/classes.txt`` (VOC), else CONVENTIONS.md's ("hex_screw", "hex_nut").
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder {root} not found")
    fmt: Format = format or detect_format(root)
    splits: dict[str, list[Sample]]
    if fmt == "coco":
        files = coco_files(root)
        if not files:
            raise AnnotationError(f"{root}: no annotations.json and no <split>/_annotations.coco.json")
        splits, first = {}, next(iter(files.values()))
        for split, path in files.items():
            splits[split], file_names = read_coco(path, skip_bad=skip_bad)
            if class_names is not None and list(class_names) != file_names:
                raise AnnotationError(f"{path}: categories {file_names} differ from {list(class_names)}")
            if path == first:
                names = file_names
            elif file_names != names:
                raise AnnotationError(f"{path}: categories {file_names} differ from {first}'s {names}")
    elif fmt == "yolo":
        own = read_data_yaml(root / "data.yaml") if (root / "data.yaml").is_file() else None
        if class_names is not None and own is not None and list(class_names) != own:
            raise AnnotationError(f"{root / 'data.yaml'}: names {own} differ from {list(class_names)}")
        if class_names is None and own is None:
            raise AnnotationError(f"{root}: no data.yaml with class names; pass class_names")
        names = list(class_names) if class_names is not None else list(own or [])
        splits = read_yolo(root, names, skip_bad=skip_bad)
    elif fmt == "voc":
        if class_names is not None:
            names = list(class_names)
        elif (root / "classes.txt").is_file():
            names = [n.strip() for n in (root / "classes.txt").read_text().splitlines() if n.strip()]
        else:
            names = list(DEFAULT_CLASS_NAMES)
        samples = read_voc(root, names, skip_bad=skip_bad)
        splits = {"all": _verified(samples, skip_bad)}
        sets = root / "ImageSets" / "Main"
        if (sets / "train.txt").is_file() and (sets / "val.txt").is_file():
            by_stem = {s.image_path.stem: s for s in splits["all"]}
            splits = {k: [by_stem[n] for n in (sets / f"{k}.txt").read_text().split() if n in by_stem]
                      for k in ("train", "val")}
    else:
        raise ValueError(f"unknown dataset format {fmt!r}; expected voc, yolo or coco")
    if "train" in splits and splits.get("val"):
        train, val = splits["train"], splits["val"]
    else:
        # no usable train/val pair: split what there is (a folder with only valid/ or test/ included)
        pool = splits.get("all", []) + splits.get("train", []) + splits.get("val", []) or splits.get("test", [])
        if not pool:
            raise AnnotationError(f"{root}: no images found")
        # one image cannot be split: it is the training split, and a caller that needs a validation
        # image says so (evaluating it with split 'all' works)
        train, val = (pool, []) if len(pool) == 1 else split_samples(pool, val_fraction, seed)
    return DatasetIndex(root, fmt, names, train, val)


def load_datasets(
    roots: Sequence[str | Path],
    format: Format | None = None,
    skip_bad: bool = False,
    class_names: Sequence[str] | None = None,
    val_fraction: float = 0.1,
    seed: int = 0,
) -> tuple[DatasetIndex, list[Format]]:
    """Several dataset folders as one, and each folder's format: each is read and split as
    ``load_dataset`` does (its own split, else a seeded grouped split), then the splits are joined.
    Every folder must have the first's class names (``class_names`` if given), in the same order where
    its format numbers the classes (COCO, YOLO); VOC labels are matched by name. The index's ``root``
    and ``format`` are the first folder's."""
    if not roots:
        raise ValueError("no dataset folder given")
    first = load_dataset(roots[0], format, skip_bad, class_names, val_fraction, seed)
    train, val, formats = list(first.train), list(first.val), [first.format]
    for root in roots[1:]:
        more = load_dataset(root, format, skip_bad, first.class_names, val_fraction, seed)
        train += more.train
        val += more.val
        formats.append(more.format)
    return DatasetIndex(first.root, first.format, first.class_names, train, val), formats


def _verified(samples: list[Sample], skip_bad: bool) -> list[Sample]:
    out = []
    for s in samples:
        try:
            size = image_size(s.image_path)
            if size != (s.width, s.height):
                warnings.warn(f"{s.image_path}: the annotation's <size> says {s.width}x{s.height} but the image is "
                              f"{size[0]}x{size[1]} (EXIF orientation, or resized after labelling?); boxes are used "
                              "as written", AnnotationWarning, stacklevel=2)
            out.append(s)
        except AnnotationError as exc:
            if not skip_bad:
                raise
            warnings.warn(f"skipped: {exc}", AnnotationWarning, stacklevel=2)
    return out


def samples_to_coco(samples: Sequence[Sample], class_names: Sequence[str]) -> dict[str, Any]:
    """COCO ground-truth dict (image ids 1..N in order, category ids 1..C); ignore regions iscrowd=1."""
    images: list[dict[str, Any]] = []
    anns: list[dict[str, Any]] = []
    for i, s in enumerate(samples, start=1):
        images.append({"id": i, "file_name": s.image_path.name, "width": s.width, "height": s.height})
        for boxes, labels, crowd in ((s.boxes, s.labels, 0), (s.ignore, s.ignore_labels, 1)):
            for b, lab in zip(boxes, labels, strict=True):
                w, h = float(b[2] - b[0]), float(b[3] - b[1])
                anns.append({"id": len(anns) + 1, "image_id": i, "category_id": int(lab) + 1,
                             "bbox": [float(b[0]), float(b[1]), w, h], "area": w * h, "iscrowd": crowd})
    cats = [{"id": k + 1, "name": n} for k, n in enumerate(class_names)]
    return {"images": images, "annotations": anns, "categories": cats}


def read_rgb(path: Path) -> np.ndarray:
    """H x W x 3 uint8 RGB; AnnotationError naming the file if missing or unreadable."""
    if not Path(path).is_file():
        raise AnnotationError(f"{path}: image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise AnnotationError(f"{path}: unreadable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _resize_max(img: np.ndarray, boxes: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    r = min(size / img.shape[0], size / img.shape[1])
    if r != 1.0:
        img = cv2.resize(img, (max(1, int(img.shape[1] * r + 1e-6)), max(1, int(img.shape[0] * r + 1e-6))),
                         interpolation=cv2.INTER_LINEAR)
    return img, boxes * r


def letterbox_np(img: np.ndarray, boxes: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Resize to fit ``size`` x ``size`` and pad bottom/right with 114; returns image, boxes, scale."""
    r = min(size / img.shape[0], size / img.shape[1])
    img, boxes = _resize_max(img, boxes, size)
    canvas = np.full((size, size, 3), PAD_VALUE, np.uint8)
    canvas[: img.shape[0], : img.shape[1]] = img
    return canvas, boxes, r


def _filter(boxes: np.ndarray, labels: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    boxes = np.clip(boxes, 0, size)
    keep = ((boxes[:, 2] - boxes[:, 0]) > MIN_BOX_PX) & ((boxes[:, 3] - boxes[:, 1]) > MIN_BOX_PX)
    return boxes[keep].astype(np.float32), labels[keep]


def augment_hsv(img: np.ndarray, rng: np.random.Generator, hgain: float = 5, sgain: float = 30,
                vgain: float = 30) -> np.ndarray:
    """Random hue (deg/2 units), saturation and value shifts, as YOLOX's TrainTransform."""
    gains = rng.uniform(-1, 1, 3) * np.array([hgain, sgain, vgain])
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV).astype(np.int16)
    hsv[..., 0] = (hsv[..., 0] + gains[0]) % 180
    hsv[..., 1] = np.clip(hsv[..., 1] + gains[1], 0, 255)
    hsv[..., 2] = np.clip(hsv[..., 2] + gains[2], 0, 255)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)


def random_affine(
    img: np.ndarray, boxes: np.ndarray, out_size: int, rng: np.random.Generator,
    degrees: float, translate: float, scale: tuple[float, float], shear: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Rotate/scale/shear about the image centre, translate, and crop to ``out_size`` square."""
    h, w = img.shape[:2]
    c = np.eye(3)
    c[0, 2], c[1, 2] = -w / 2, -h / 2
    a = math.radians(rng.uniform(-degrees, degrees))
    s = rng.uniform(*scale)
    r = np.eye(3)
    r[:2, :2] = [[s * math.cos(a), -s * math.sin(a)], [s * math.sin(a), s * math.cos(a)]]
    sh = np.eye(3)
    sh[0, 1] = math.tan(math.radians(rng.uniform(-shear, shear)))
    sh[1, 0] = math.tan(math.radians(rng.uniform(-shear, shear)))
    t = np.eye(3)
    t[0, 2] = out_size / 2 + rng.uniform(-translate, translate) * out_size
    t[1, 2] = out_size / 2 + rng.uniform(-translate, translate) * out_size
    m = t @ sh @ r @ c
    out = cv2.warpAffine(img, m[:2], (out_size, out_size), borderValue=(PAD_VALUE,) * 3)
    if len(boxes):
        corners = np.stack([boxes[:, [0, 1]], boxes[:, [2, 1]], boxes[:, [0, 3]], boxes[:, [2, 3]]], 1)  # [N,4,2]
        pts = corners @ m[:2, :2].T + m[:2, 2]
        boxes = np.concatenate([pts.min(1), pts.max(1)], 1)
    return out, boxes


class EvalDataset:
    """Letterboxed validation images; items are (image [3,S,S] float32, boxes in input px, labels, info)."""

    def __init__(self, samples: Sequence[Sample], img_size: int, channel_order: str = "rgb") -> None:
        self.samples = list(samples)
        self.img_size = img_size
        self.channel_order = channel_order

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        s = self.samples[i]
        img, boxes, r = letterbox_np(read_rgb(s.image_path), s.boxes.copy(), self.img_size)
        return _chw(img, self.channel_order), boxes, s.labels.copy(), {"index": i, "scale": r}


def _chw(img: np.ndarray, channel_order: str) -> np.ndarray:
    if channel_order == "bgr":
        img = img[..., ::-1]
    return np.ascontiguousarray(img.transpose(2, 0, 1)).astype(np.float32)


class TrainDataset:
    """Augmented training images. Call ``set_epoch(e, mosaic)`` before each epoch (``mosaic=False`` in
    the last no-augmentation epochs keeps only flip and HSV)."""

    def __init__(self, samples: Sequence[Sample], img_size: int, aug: AugmentConfig | None = None,
                 seed: int = 0, channel_order: str = "rgb") -> None:
        if not samples:
            raise ValueError("no training images")
        self.samples = list(samples)
        self.img_size = img_size
        self.aug = aug or AugmentConfig()
        self.seed = seed
        self.channel_order = channel_order
        self.epoch = 0
        self.mosaic = True

    def set_epoch(self, epoch: int, mosaic: bool = True) -> None:
        self.epoch, self.mosaic = epoch, mosaic

    def __len__(self) -> int:
        return len(self.samples)

    def _load(self, i: int, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = self.samples[i]
        img, boxes = _resize_max(read_rgb(s.image_path), s.boxes.copy(), size)
        return img, boxes, s.labels.copy()

    def _mosaic(self, i: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = self.img_size
        xc, yc = (int(rng.uniform(0.5 * s, 1.5 * s)) for _ in range(2))
        canvas = np.full((2 * s, 2 * s, 3), PAD_VALUE, np.uint8)
        all_boxes, all_labels = [], []
        idx = [i, *rng.integers(0, len(self.samples), 3).tolist()]
        for k, j in enumerate(idx):
            img, boxes, labels = self._load(j, s)
            h, w = img.shape[:2]
            # place each image in one quadrant, touching the mosaic centre (xc, yc)
            x1, y1 = (xc - w, yc - h) if k == 0 else (xc, yc - h) if k == 1 else (xc - w, yc) if k == 2 else (xc, yc)
            cx1, cy1, cx2, cy2 = max(x1, 0), max(y1, 0), min(x1 + w, 2 * s), min(y1 + h, 2 * s)
            canvas[cy1:cy2, cx1:cx2] = img[cy1 - y1 : cy2 - y1, cx1 - x1 : cx2 - x1]
            all_boxes.append(boxes + np.array([x1, y1, x1, y1], np.float32))
            all_labels.append(labels)
        boxes = np.clip(np.concatenate(all_boxes), 0, 2 * s)
        a = self.aug
        img, boxes = random_affine(canvas, boxes, s, rng, a.degrees, a.translate, a.mosaic_scale, a.shear)
        return img, boxes, np.concatenate(all_labels)

    def _mixup(self, img: np.ndarray, boxes: np.ndarray, labels: np.ndarray, rng: np.random.Generator
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        j = int(rng.integers(0, len(self.samples)))
        s = self.img_size
        jitter = rng.uniform(*self.aug.mixup_scale)
        other, ob, ol = self._load(j, s)
        other = cv2.resize(other, (max(1, int(other.shape[1] * jitter)), max(1, int(other.shape[0] * jitter))))
        ob = ob * jitter
        if rng.random() < 0.5:
            other = other[:, ::-1]
            ob = np.stack([other.shape[1] - ob[:, 2], ob[:, 1], other.shape[1] - ob[:, 0], ob[:, 3]], 1)
        canvas = np.full((s, s, 3), PAD_VALUE, np.uint8)
        h, w = min(s, other.shape[0]), min(s, other.shape[1])
        canvas[:h, :w] = other[:h, :w]
        ob, ol = _filter(ob.reshape(-1, 4), ol, s)
        mixed = (0.5 * img.astype(np.float32) + 0.5 * canvas.astype(np.float32)).astype(np.uint8)
        return mixed, np.concatenate([boxes, ob]), np.concatenate([labels, ol])

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        rng = np.random.default_rng((self.seed, self.epoch, i))
        a, s = self.aug, self.img_size
        if self.mosaic and rng.random() < a.mosaic_prob:
            img, boxes, labels = self._mosaic(i, rng)
            boxes, labels = _filter(boxes, labels, s)
            if a.enable_mixup and rng.random() < a.mixup_prob:
                img, boxes, labels = self._mixup(img, boxes, labels, rng)
        else:
            img, boxes, labels = self._load(i, s)
            img, boxes, _ = letterbox_np(img, boxes, s)
        if rng.random() < a.hsv_prob:
            img = augment_hsv(img, rng)
        if rng.random() < a.flip_prob:
            img = np.ascontiguousarray(img[:, ::-1])
            boxes = np.stack([s - boxes[:, 2], boxes[:, 1], s - boxes[:, 0], boxes[:, 3]], 1).reshape(-1, 4)
        boxes, labels = _filter(boxes.reshape(-1, 4), labels, s)
        return _chw(img, self.channel_order), boxes, labels, {"index": i}


def collate(batch: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]]) -> tuple[Any, list, list]:
    """Stack images into [B, 3, S, S] float32 and keep targets as a list of {"boxes", "labels"} tensors."""
    import torch

    images = torch.from_numpy(np.stack([b[0] for b in batch]))
    targets = [{"boxes": torch.from_numpy(np.asarray(b[1], np.float32).reshape(-1, 4)),
                "labels": torch.from_numpy(np.asarray(b[2], np.int64))} for b in batch]
    return images, targets, [b[3] for b in batch]
