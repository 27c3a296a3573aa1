"""Training the box refiner on a detector's own boxes in simulator-format RGB-D datasets.

A dataset folder is what ``activescrew sim dataset`` writes: ``images/``, ``depth/`` (16-bit,
``depth_scale`` m per unit), ``annotations.json`` (COCO with ``visible_fraction``) and
``cameras.json``. The detector runs over every image; each of its boxes that overlaps a visible
truth box becomes a sample (crop, box, truth box). Samples are cached in the run folder, the
network state is written atomically every epoch and ``resume`` continues a run exactly.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor, nn
from torchvision.ops import box_iou

from activescrew.atomic import write_bytes_atomically, write_text_atomically
from activescrew.detection.losses import elementwise_iou
from activescrew.detection.refiner import (
    BoxRefinerNet,
    apply_offsets,
    box_scale,
    build_box_refiner,
    crop_rgbd,
    save_refiner,
)
from activescrew.detection.refiner_config import RefinerTrainConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RGBDImage:
    rgb_path: Path
    depth_path: Path
    depth_scale_m: float
    truth_xyxy: np.ndarray  # [K, 4] visible truth boxes, px
    truth_classes: tuple[str, ...] = ()  # [K] their COCO category names ("" where the file names none)


def read_rgbd_dataset(folder: str | os.PathLike[str], min_visible: float) -> list[RGBDImage]:
    """The images of a simulator-format folder with their visible truth boxes; clear errors name the file."""
    root = Path(folder)
    ann_path, cam_path = root / "annotations.json", root / "cameras.json"
    for f in (ann_path, cam_path):
        if not f.is_file():
            raise FileNotFoundError(f"{f} not found: expected a simulator-format dataset (activescrew sim dataset)")
    try:
        ann = json.loads(ann_path.read_text())
        cams = json.loads(cam_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{root}: invalid JSON: {exc}") from exc
    if "depth_scale" not in cams:
        raise ValueError(f"{cam_path}: missing field 'depth_scale' (m per depth unit)")
    categories = {int(c["id"]): str(c["name"]) for c in ann.get("categories", [])}
    by_image: dict[int, list[list[float]]] = {}
    classes_by_image: dict[int, list[str]] = {}
    for a in ann.get("annotations", []):
        if float(a.get("visible_fraction", 1.0)) < min_visible:
            continue
        x, y, w, h = (float(v) for v in a["bbox"])
        by_image.setdefault(int(a["image_id"]), []).append([x, y, x + w, y + h])
        # "" for a category the file does not name; only the verifier's training reads classes
        classes_by_image.setdefault(int(a["image_id"]), []).append(categories.get(int(a.get("category_id", -1)), ""))
    out = []
    for im in ann.get("images", []):
        name = str(im["file_name"])
        rgb, depth = root / "images" / name, root / "depth" / name
        for f in (rgb, depth):
            if not f.is_file():
                raise FileNotFoundError(f"{f} not found (listed in {ann_path})")
        truth = np.asarray(by_image.get(int(im["id"]), []), dtype=np.float64).reshape(-1, 4)
        classes = tuple(classes_by_image.get(int(im["id"]), []))
        out.append(RGBDImage(rgb, depth, float(cams["depth_scale"]), truth, classes))
    return out


def read_rgbd_pair(image: RGBDImage) -> tuple[np.ndarray, np.ndarray]:
    bgr = cv2.imread(str(image.rgb_path), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(image.depth_path), cv2.IMREAD_UNCHANGED)
    if bgr is None:
        raise ValueError(f"{image.rgb_path}: unreadable image")
    if depth is None or depth.ndim != 2:
        raise ValueError(f"{image.depth_path}: unreadable or not a single-channel depth image")
    if depth.shape != bgr.shape[:2]:
        raise ValueError(f"{image.depth_path}: size {depth.shape} differs from {image.rgb_path} {bgr.shape[:2]}")
    return np.ascontiguousarray(bgr[:, :, ::-1]), depth.astype(np.float32) * image.depth_scale_m


def build_samples(
    detector: Any, images: list[RGBDImage], cfg: RefinerTrainConfig, progress: bool = True
) -> dict[str, Tensor]:
    """Crops [N, 5, S, S] (float16), detector boxes [N, 4] and their truth boxes [N, 4] (px)."""
    from tqdm import tqdm

    crops, boxes, truth = [], [], []
    for image in tqdm(images, desc="refiner samples", unit="img", disable=not progress):
        if len(image.truth_xyxy) == 0:
            continue
        rgb, depth = read_rgbd_pair(image)
        det = detector.detect(rgb)
        b = np.asarray(det.boxes_xyxy, dtype=np.float64).reshape(-1, 4)
        keep = np.asarray(det.scores, dtype=np.float64).reshape(-1) >= cfg.detect_conf
        b = b[keep]
        if len(b) == 0:
            continue
        iou = box_iou(torch.from_numpy(b), torch.from_numpy(image.truth_xyxy)).numpy()  # [D, T]
        best = iou.argmax(1)
        matched = iou[np.arange(len(b)), best] >= cfg.match_iou
        if not matched.any():
            continue
        crops.append(crop_rgbd(rgb, depth, b[matched], cfg.refiner).astype(np.float16))
        boxes.append(b[matched])
        truth.append(image.truth_xyxy[best[matched]])
    s = cfg.refiner.crop_px
    if not crops:
        return {"crops": torch.zeros((0, 5, s, s), dtype=torch.float16), "boxes": torch.zeros((0, 4)),
                "truth": torch.zeros((0, 4))}
    return {
        "crops": torch.from_numpy(np.concatenate(crops)),
        "boxes": torch.from_numpy(np.concatenate(boxes)).float(),
        "truth": torch.from_numpy(np.concatenate(truth)).float(),
    }


def _flip(crops: Tensor, offsets: Tensor, horizontal: bool) -> tuple[Tensor, Tensor]:
    """Mirror crops and their target offsets (x1, y1, x2, y2) together."""
    if horizontal:
        return crops.flip(3), torch.stack([-offsets[:, 2], offsets[:, 1], -offsets[:, 0], offsets[:, 3]], 1)
    return crops.flip(2), torch.stack([offsets[:, 0], -offsets[:, 3], offsets[:, 2], -offsets[:, 1]], 1)


def target_offsets(boxes: Tensor, truth: Tensor) -> Tensor:
    """Edge offsets [N, 4] that move boxes onto truth, as fractions of the box size."""
    return (truth - boxes) / box_scale(boxes)


@torch.no_grad()
def evaluate_refiner(net: BoxRefinerNet, samples: dict[str, Tensor], batch_size: int = 512) -> dict[str, float]:
    """Share of boxes at IoU >= 0.75 / 0.85 with their truth and mean IoU, before and after refinement."""
    n = len(samples["boxes"])
    if n == 0:
        return {"samples": 0}
    net.eval()
    offsets = torch.cat(
        [net(samples["crops"][i : i + batch_size].float()) for i in range(0, n, batch_size)]
    )
    refined = apply_offsets(samples["boxes"], offsets, net.config.max_shift)
    after = elementwise_iou(refined, samples["truth"])  # [N], not the [N, N] matrix's diagonal
    before = elementwise_iou(samples["boxes"], samples["truth"])
    return {
        "samples": n,
        "iou75_before": float((before >= 0.75).float().mean()),
        "iou75_after": float((after >= 0.75).float().mean()),
        "iou85_after": float((after >= 0.85).float().mean()),
        "mean_iou_before": float(before.mean()),
        "mean_iou_after": float(after.mean()),
    }


def warmup_cosine_lr(peak_lr: float, epochs: int, it: int, per_epoch: int) -> float:
    """Linear warm-up over the first epoch, then cosine decay to 0 at the end of ``epochs``."""
    warm = per_epoch
    total = epochs * per_epoch
    if it < warm:
        return peak_lr * (it + 1) / warm
    return 0.5 * peak_lr * (1 + math.cos(math.pi * min(1.0, (it - warm) / max(1, total - warm))))


def cached_samples(path: Path, make: Any) -> dict[str, Tensor]:
    from safetensors.torch import load_file, save


    if path.is_file():
        return dict(load_file(str(path)))
    samples = make()
    write_bytes_atomically(path, save({k: v.contiguous() for k, v in samples.items()}))
    return dict(samples)


def train_refiner(
    cfg: RefinerTrainConfig,
    resume: str | os.PathLike[str] | None = None,
    stop_after_epoch: int | None = None,
    progress: bool = True,
    detector: Any = None,
) -> dict[str, Any]:
    """Train (or continue ``resume``, a run folder, up to ``cfg.epochs``); returns the last metrics.

    Writes ``best`` (by the share of boxes at IoU >= 0.75 on the validation samples) and ``last``
    refiners, ``history.csv`` and the resumable state. ``stop_after_epoch`` ends the session after
    that epoch as if the process had been killed there. ``detector`` overrides ``cfg.weights``.
    """
    from tqdm import tqdm

    run, train, val = prepare_crop_run(
        cfg, resume, detector, cfg.min_visible, lambda det, images: build_samples(det, images, cfg, progress)
    )
    if len(train["boxes"]) == 0:
        raise ValueError(f"no training samples: the detector matched no truth box in {', '.join(cfg.data)}")

    torch.manual_seed(cfg.seed)
    net = build_box_refiner(cfg.refiner)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    per_epoch = math.ceil(len(train["boxes"]) / cfg.batch_size)
    start, it, best = 0, 0, -1.0
    history: list[dict[str, Any]] = []
    if resume is not None and (run / "state").is_dir():
        start, it, best, history = resume_training_state(run, net, opt)
    targets = target_offsets(train["boxes"], train["truth"])
    meta = {
        "detector": cfg.weights or "shipped model",
        "train_data": list(cfg.data),
        "val_data": list(cfg.val_data),
        "train_samples": len(train["boxes"]),
        "val_samples": len(val["boxes"]),
    }
    metrics: dict[str, Any] = history[-1] if history else {}
    for epoch in range(start, cfg.epochs):
        net.train()
        gen = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch)
        perm = torch.randperm(len(targets), generator=gen)
        total = 0.0
        bar = tqdm(range(0, len(perm), cfg.batch_size), desc=f"refiner {epoch + 1}/{cfg.epochs}",
                   unit="batch", disable=not progress, leave=False)
        for i in bar:
            idx = perm[i : i + cfg.batch_size]
            x, y = train["crops"][idx].float(), targets[idx]
            flips = torch.rand(2, generator=gen)
            if flips[0] < 0.5:
                x, y = _flip(x, y, horizontal=True)
            if flips[1] < 0.5:
                x, y = _flip(x, y, horizontal=False)
            for group in opt.param_groups:
                group["lr"] = warmup_cosine_lr(cfg.lr, cfg.epochs, it, per_epoch)
            loss = nn.functional.smooth_l1_loss(net(x), y, beta=cfg.beta)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            it += 1
            total += loss.item() * len(idx)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        metrics = {"epoch": epoch + 1, "loss": total / len(targets), **evaluate_refiner(net, val)}
        history.append(metrics)
        score = float(metrics.get("iou75_after", 0.0))
        best = save_epoch(run, epoch, net, opt, it, best, score, history, save_refiner, meta)
        if progress:
            print(
                f"epoch {epoch + 1}/{cfg.epochs}: loss {metrics['loss']:.4f}, val IoU>=0.75 "
                f"{metrics.get('iou75_before', 0):.3f} -> {metrics.get('iou75_after', 0):.3f}, "
                f"mean IoU {metrics.get('mean_iou_after', 0):.3f}",
                flush=True,
            )
        if stop_after_epoch is not None and epoch >= stop_after_epoch:
            break
    return metrics


def prepare_crop_run(
    cfg: Any, resume: str | os.PathLike[str] | None, detector: Any, min_visible: float,
    build: Any,
) -> tuple[Path, dict[str, Tensor], dict[str, Tensor]]:
    """The run folder (its config.json written) and the training and validation samples of a small
    network's run (``cfg``: a RefinerTrainConfig or VerifierTrainConfig), from the cache when there is
    one, else by ``build(detector, images)`` (the detector loaded only then)."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run = Path(resume) if resume is not None else Path(cfg.out)
    run.mkdir(parents=True, exist_ok=True)
    write_text_atomically(run / "config.json", cfg.to_json() + "\n")

    @functools.cache
    def samples_detector() -> Any:
        if detector is not None:
            return detector
        from activescrew.detection.detector import Detector
        from activescrew.models import DEFAULT_WEIGHTS

        return Detector.from_checkpoint(cfg.weights or DEFAULT_WEIGHTS, conf_threshold=cfg.detect_conf)

    train_images = [im for folder in cfg.data for im in read_rgbd_dataset(folder, min_visible)]
    if cfg.val_data:
        val_images = [im for folder in cfg.val_data for im in read_rgbd_dataset(folder, min_visible)]
    else:
        order = np.random.default_rng(cfg.seed).permutation(len(train_images))
        n_val = max(1, round(cfg.val_fraction * len(train_images))) if cfg.val_fraction > 0 else 0
        val_images = [train_images[i] for i in order[:n_val]]
        train_images = [train_images[i] for i in order[n_val:]]
    train = cached_samples(run / "samples_train.safetensors", lambda: build(samples_detector(), train_images))
    val = cached_samples(run / "samples_val.safetensors", lambda: build(samples_detector(), val_images))
    return run, train, val


def resume_training_state(
    run: Path, net: nn.Module, opt: torch.optim.Optimizer
) -> tuple[int, int, float, list[dict[str, Any]]]:
    """Load the last epoch's state of a small network's run into ``net`` and ``opt``; returns the next
    epoch, the iteration, the best score so far and the metrics history."""
    from activescrew.detection.engine.trainer import load_state, optimizer_from_flat

    tensors, scalars = load_state(run)
    net.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    optimizer_from_flat(opt, tensors, scalars["optimizer"])
    history = list(scalars.get("history", []))
    return int(scalars["epoch"]) + 1, int(scalars["iteration"]), float(scalars["best"]), history


def save_epoch(
    run: Path, epoch: int, net: Any, opt: torch.optim.Optimizer, it: int, best: float, score: float,
    history: list[dict[str, Any]], save_net: Any, meta: dict[str, Any],
) -> float:
    """After ``epoch``: ``last`` (and ``best`` when ``score`` beats ``best``) by ``save_net(stem, net,
    meta)``, ``history.csv`` and the resumable state, each atomically; returns the best score."""
    from activescrew.detection.engine.trainer import optimizer_to_flat, save_state

    info = {**meta, "epoch": epoch + 1, "metrics": history[-1]}
    save_net(run / "last", net, info)
    # best == -inf: no epoch had a score yet (the verifier's start, or no validation samples to score
    # on); keep the newest as ``best`` then rather than never writing one
    if score > best or best == -math.inf:
        best = score if score > best else best
        save_net(run / "best", net, info)
    write_history(run / "history.csv", history)
    opt_tensors, opt_scalars = optimizer_to_flat(opt)
    save_state(
        run,
        epoch,
        {**{f"model.{k}": v for k, v in net.state_dict().items()}, **opt_tensors},
        {"epoch": epoch, "iteration": it, "best": best, "optimizer": opt_scalars, "history": history},
    )
    return best


def write_history(path: Path, rows: list[dict[str, Any]]) -> None:
    keys = list(rows[-1])
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=keys, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomically(path, text.getvalue())

