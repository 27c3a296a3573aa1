"""Training the detection verifier on a detector's own boxes in simulator-format RGB-D datasets.

The folders are those of ``activescrew sim dataset`` (see ``refiner_train``). The detector runs over
every image at a low threshold; each of its boxes becomes a sample labelled with the class of the
truth box it overlaps by ``match_iou`` (every truth box counts, however little of the screw shows:
a box on a half-hidden head is still a screw) or background. Samples are cached in the run folder,
the network state is written atomically every epoch and ``resume`` continues a run exactly.
"""

from __future__ import annotations

import logging
import math
import os
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torchvision.ops import box_iou

from activescrew.detection.refiner import crop_rgbd
from activescrew.detection.refiner_train import (
    RGBDImage,
    prepare_crop_run,
    read_rgbd_pair,
    resume_training_state,
    save_epoch,
    warmup_cosine_lr,
)
from activescrew.detection.verifier import (
    DetectionVerifierNet,
    box_features,
    build_verifier,
    load_verifier,
    save_verifier,
)
from activescrew.detection.verifier_config import VerifierTrainConfig

log = logging.getLogger(__name__)


def sample_detector(detector: Any, cfg: VerifierTrainConfig) -> Any:
    """``detector``, or with ``cfg.tile_zoom`` > 1 the same on the whole frame and zoomed tiles (a
    ``TiledDetector`` keeping tile boxes from ``cfg.detect_conf`` up)."""
    if cfg.tile_zoom <= 1:
        return detector
    from activescrew.detection.tiled import TileConfig, TiledDetector

    if not hasattr(detector, "detect_batch"):
        raise ValueError(
            f"tile_zoom {cfg.tile_zoom}: tiles need a network Detector (with detect_batch), got "
            f"{type(detector).__name__}"
        )
    tiles = TileConfig(zoom=cfg.tile_zoom, max_box_px=cfg.tile_max_box_px, min_score=cfg.detect_conf)
    return TiledDetector(detector, tiles)


def build_verifier_samples(
    detector: Any, images: list[RGBDImage], cfg: VerifierTrainConfig, progress: bool = True
) -> dict[str, Tensor]:
    """Crops [N, 5, S, S] (float16), box features [N, 3 + C], labels [N] (0 background, 1 + class)
    and the detector's labels [N] of every detector box scoring at least ``cfg.detect_conf`` (with
    ``cfg.tile_zoom`` > 1 also of the boxes its zoomed tiles add)."""
    from tqdm import tqdm

    detector = sample_detector(detector, cfg)
    names = list(cfg.verifier.class_names)
    crops, feats, labels, det_labels = [], [], [], []
    for image in tqdm(images, desc="verifier samples", unit="img", disable=not progress):
        bad = sorted({c for c in image.truth_classes if c not in names})
        if bad:
            raise ValueError(f"{image.rgb_path}: truth classes {bad} are not the verifier's classes {names}")
        rgb, depth = read_rgbd_pair(image)
        det = detector.detect(rgb)
        keep = np.asarray(det.scores, dtype=np.float64).reshape(-1) >= cfg.detect_conf
        if not keep.any():
            continue
        unknown = sorted({n for n, k in zip(det.class_names, keep, strict=True) if k and n not in names})
        if unknown:
            raise ValueError(f"the detector gives classes {unknown}, not among the verifier's classes {names}")
        boxes = np.asarray(det.boxes_xyxy, dtype=np.float64).reshape(-1, 4)[keep]
        scores = np.asarray(det.scores, dtype=np.float64).reshape(-1)[keep]
        dl = np.array([names.index(n) for n, k in zip(det.class_names, keep, strict=True) if k], dtype=np.int64)
        lab = np.zeros(len(boxes), dtype=np.int64)
        if len(image.truth_xyxy):
            iou = box_iou(torch.from_numpy(boxes), torch.from_numpy(image.truth_xyxy)).numpy()  # [D, T]
            best = iou.argmax(1)
            hit = iou[np.arange(len(boxes)), best] >= cfg.match_iou
            truth_cls = np.array([names.index(c) for c in image.truth_classes], dtype=np.int64)
            lab[hit] = 1 + truth_cls[best[hit]]
        crops.append(crop_rgbd(rgb, depth, boxes, cfg.verifier).astype(np.float16))
        feats.append(box_features(scores, boxes, dl, len(names)))
        labels.append(lab)
        det_labels.append(dl)
    s = cfg.verifier.crop_px
    if not crops:
        return {"crops": torch.zeros((0, 5, s, s), dtype=torch.float16), "features": torch.zeros((0, 3 + len(names))),
                "labels": torch.zeros(0, dtype=torch.int64), "detector_labels": torch.zeros(0, dtype=torch.int64)}
    return {
        "crops": torch.from_numpy(np.concatenate(crops)),
        "features": torch.from_numpy(np.concatenate(feats)).float(),
        "labels": torch.from_numpy(np.concatenate(labels)),
        "detector_labels": torch.from_numpy(np.concatenate(det_labels)),
    }


def average_precision(scores: np.ndarray, correct: np.ndarray) -> float:
    """Area under the precision-recall curve of ``scores`` ranking ``correct`` boxes first (all-point)."""
    if not correct.any():
        return 0.0
    order = np.argsort(-scores, kind="stable")
    hits = correct[order].astype(float)
    tp = np.cumsum(hits)
    precision = tp / np.arange(1, len(hits) + 1)
    return float(np.sum(precision * hits) / hits.sum())


@torch.no_grad()
def evaluate_verifier(
    net: DetectionVerifierNet, samples: dict[str, Tensor], batch_size: int = 1024
) -> dict[str, float]:
    """Validation loss and accuracy, and the AP of the boxes ranked by the detector's score against
    ranked by the verifier's (a box is right when it is a screw of the class each one gives)."""
    n = len(samples["labels"])
    if n == 0:
        return {"samples": 0}
    net.eval()
    logits = torch.cat(
        [
            net(samples["crops"][i : i + batch_size].float(), samples["features"][i : i + batch_size])
            for i in range(0, n, batch_size)
        ]
    )
    labels = samples["labels"]
    p = logits.softmax(1).numpy()
    cls = p[:, 1:].argmax(1)
    lab = labels.numpy()
    det = samples["detector_labels"].numpy()
    return {
        "samples": n,
        "val_loss": float(nn.functional.cross_entropy(logits, labels)),
        "accuracy": float((logits.argmax(1) == labels).float().mean()),
        "ap_detector": average_precision(samples["features"][:, 0].numpy(), lab == det + 1),
        "ap_verified": average_precision(p[np.arange(n), 1 + cls], lab == cls + 1),
    }


def train_verifier(
    cfg: VerifierTrainConfig,
    resume: str | os.PathLike[str] | None = None,
    stop_after_epoch: int | None = None,
    progress: bool = True,
    detector: Any = None,
) -> dict[str, Any]:
    """Train (or continue ``resume``, a run folder, up to ``cfg.epochs``); returns the last metrics.

    Writes ``best`` (by the validation loss: the keep threshold needs calibrated probabilities, not only
    a good ranking) and ``last`` verifiers,
    ``history.csv`` and the resumable state. ``stop_after_epoch`` ends the session after that epoch
    as if the process had been killed there. ``detector`` overrides ``cfg.weights``.
    """
    from tqdm import tqdm

    run, train, val = prepare_crop_run(  # every truth box counts, however little of the screw shows
        cfg, resume, detector, 0.0, lambda det, images: build_verifier_samples(det, images, cfg, progress)
    )
    if len(train["labels"]) == 0:
        raise ValueError(f"no training samples: the detector found no box in {', '.join(cfg.data)}")

    torch.manual_seed(cfg.seed)
    net = build_verifier(cfg.verifier)
    if cfg.init is not None:
        start_net, _ = load_verifier(cfg.init)
        if start_net.config != cfg.verifier:
            raise ValueError(
                f"init {cfg.init}: its input layout {start_net.config} differs from the run's {cfg.verifier}"
            )
        net.load_state_dict(start_net.state_dict())
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(train["labels"])
    per_epoch = math.ceil(n / cfg.batch_size)
    start, it, best = 0, 0, -math.inf
    history: list[dict[str, Any]] = []
    if resume is not None and (run / "state").is_dir():
        start, it, best, history = resume_training_state(run, net, opt)
    counts = torch.bincount(train["labels"], minlength=1 + len(cfg.verifier.class_names)).tolist()
    meta = {
        "detector": cfg.weights or "shipped model",
        "init": cfg.init,
        "train_data": list(cfg.data),
        "val_data": list(cfg.val_data),
        "train_samples": n,
        "train_labels": dict(zip(["background", *cfg.verifier.class_names], counts, strict=True)),
        "val_samples": len(val["labels"]),
    }
    metrics: dict[str, Any] = history[-1] if history else {}
    for epoch in range(start, cfg.epochs):
        net.train()
        gen = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch)
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        bar = tqdm(range(0, n, cfg.batch_size), desc=f"verifier {epoch + 1}/{cfg.epochs}", unit="batch",
                   disable=not progress, leave=False)
        for i in bar:
            idx = perm[i : i + cfg.batch_size]
            x = train["crops"][idx].float()
            flips = torch.rand(2, generator=gen)
            if flips[0] < 0.5:  # a mirrored head is a head: both flips keep the label
                x = x.flip(3)
            if flips[1] < 0.5:
                x = x.flip(2)
            for group in opt.param_groups:
                group["lr"] = warmup_cosine_lr(cfg.lr, cfg.epochs, it, per_epoch)
            loss = nn.functional.cross_entropy(net(x, train["features"][idx]), train["labels"][idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            it += 1
            total += loss.item() * len(idx)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        metrics = {"epoch": epoch + 1, "loss": total / n, **evaluate_verifier(net, val)}
        history.append(metrics)
        score = -float(metrics.get("val_loss", math.inf))  # cross-entropy: ranking and calibration both count
        best = save_epoch(run, epoch, net, opt, it, best, score, history, save_verifier, meta)
        if progress:
            print(
                f"epoch {epoch + 1}/{cfg.epochs}: loss {metrics['loss']:.4f}, val loss "
                f"{metrics.get('val_loss', 0):.4f}, accuracy {metrics.get('accuracy', 0):.3f}, AP of the boxes: "
                f"detector {metrics.get('ap_detector', 0):.3f}, verified {metrics.get('ap_verified', 0):.3f}",
                flush=True,
            )
        if stop_after_epoch is not None and epoch >= stop_after_epoch:
            break
    return metrics

