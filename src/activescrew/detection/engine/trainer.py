"""YOLOX trainer: SGD + warm-up/cosine, EMA, multi-scale, no-aug epochs, exact resume, COCO mAP per epoch.

Runs on the CPU (channels_last; bf16 autocast where the CPU has bf16 units), on CUDA (fp16 AMP) and on
several GPUs under ``torchrun`` (DDP; rank 0 writes). The run folder holds ``config.json``,
``metrics.csv``, ``last``/``best`` checkpoints (``save_checkpoint`` pairs, EMA weights), the exact
training state ``state/epoch_NNNN.{safetensors,json}`` (no pickle), ``loss_curve.png``, ``pr_curve.png``
and, when tensorboard is importable, TensorBoard event files.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import math
import os
import time
import uuid
from collections.abc import Callable, Iterator
from copy import deepcopy
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from activescrew.atomic import write_bytes_atomically, write_text_atomically
from activescrew.detection.assigner import SimOTAAssigner
from activescrew.detection.data.common import AnnotationError
from activescrew.detection.data.dataset import (
    EvalDataset,
    TrainDataset,
    collate,
    load_datasets,
    samples_to_coco,
)
from activescrew.detection.engine.config import TrainConfig
from activescrew.detection.losses import YOLOXLoss
from activescrew.detection.models.cpu_kernels import enable_kernels

log = logging.getLogger(__name__)
STATE_FORMAT = "activescrew-train-state"
LOSS_KEYS = ("total_loss", "box_loss", "obj_loss", "cls_loss", "l1_loss")


def cpu_has_bf16() -> bool:
    """True if this CPU has native bf16 (AMX or AVX512-BF16) and oneDNN is available."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


@dataclass(frozen=True)
class Runtime:
    """Where and how the step runs (resolved from the config and the machine)."""

    device: torch.device
    amp_dtype: torch.dtype | None  # autocast dtype, None = fp32
    channels_last: bool
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0


def resolve_runtime(cfg: TrainConfig) -> Runtime:
    """Pick device, precision and memory format; detect torchrun (WORLD_SIZE/RANK/LOCAL_RANK)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if cfg.device == "auto":
        device = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(cfg.device)
        if device.type == "cuda" and world > 1:
            device = torch.device(f"cuda:{local}")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device 'cuda' requested but CUDA is not available")
    if cfg.precision == "auto":
        amp = torch.float16 if device.type == "cuda" else (torch.bfloat16 if cpu_has_bf16() else None)
    else:
        amp = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[cfg.precision]
    if amp is torch.float16 and device.type != "cuda":
        raise ValueError("fp16 AMP needs CUDA; use bf16 on the CPU")
    # NHWC on the CPU in either precision: oneDNN's convs and pools are faster in it (docs/detector.md,
    # Runtime: 12-24 % per fp32 step on an AVX2 EPYC, and the bf16 figures on an AMX Xeon).
    cl = cfg.channels_last if cfg.channels_last is not None else device.type == "cpu"
    return Runtime(device, amp, cl, rank, world, local)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """SGD groups: conv/linear weights with weight decay; BN weights and all biases without."""
    decay, no_decay = [], []
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            if name == "bias" or isinstance(module, nn.modules.batchnorm._BatchNorm):
                no_decay.append(p)
            else:
                decay.append(p)
    return [{"params": no_decay, "weight_decay": 0.0}, {"params": decay, "weight_decay": weight_decay}]


def lr_at(cfg: TrainConfig, it: int, iters_per_epoch: int) -> float:
    """Official YOLOX "warmcos": quadratic warm-up, cosine to min_lr, flat min_lr in no-aug epochs."""
    base, min_lr = cfg.lr, cfg.lr * cfg.min_lr_ratio
    warm = cfg.warmup_epochs * iters_per_epoch
    total = cfg.epochs * iters_per_epoch
    no_aug = min(cfg.no_aug_epochs, cfg.epochs) * iters_per_epoch
    if warm and it <= warm:
        return base * (it / float(warm)) ** 2
    if it >= total - no_aug:
        return min_lr
    span = max(total - warm - no_aug, 1)
    return min_lr + 0.5 * (base - min_lr) * (1.0 + math.cos(math.pi * (it - warm) / span))


class ModelEMA:
    """Exponential moving average of weights and buffers, decay ramped in as official YOLOX."""

    def __init__(self, model: nn.Module, decay: float, updates: int = 0) -> None:
        self.module = deepcopy(_unwrap(model)).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self.decay = decay
        self.updates = updates
        self._pairs: _EMAPairs | None = None

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / 2000.0))
        pairs = self._pairs_for(_unwrap(model))
        # ema = d * ema + (1 - d) * model, in one fused pass over all float tensors
        torch._foreach_lerp_(pairs.ema_floats, pairs.model_floats, 1.0 - d)
        for ema_t, model_t in pairs.others:
            ema_t.copy_(model_t)

    def _pairs_for(self, model: nn.Module) -> _EMAPairs:
        """The (EMA, model) tensor pairs by state-dict key, rebuilt only when either module's tensors were
        replaced: two ``state_dict()`` calls per step cost about 2.5 % of a YOLOX-nano CPU step."""
        key = _tensor_addresses(model) + _tensor_addresses(self.module)
        if self._pairs is None or self._pairs.key != key:
            src, dst = model.state_dict(), self.module.state_dict()
            floats = [k for k, v in dst.items() if v.dtype.is_floating_point]
            self._pairs = _EMAPairs(
                key, [dst[k] for k in floats], [src[k].detach() for k in floats],
                [(v, src[k]) for k, v in dst.items() if not v.dtype.is_floating_point],
            )
        return self._pairs


@dataclass(frozen=True)
class _EMAPairs:
    key: tuple[int, ...]  # data addresses of both modules' parameters and buffers when paired
    ema_floats: list[Tensor]
    model_floats: list[Tensor]
    others: list[tuple[Tensor, Tensor]]  # integer buffers (num_batches_tracked), copied


def _tensor_addresses(module: nn.Module) -> tuple[int, ...]:
    # The pairs hold references to the paired tensors, so a replaced tensor cannot reuse an address.
    return tuple(t.data_ptr() for t in (*module.parameters(), *module.buffers()))


def _unwrap(model: nn.Module) -> nn.Module:
    return getattr(model, "module", model)


def _autocast(rt: Runtime) -> contextlib.AbstractContextManager[Any]:
    if rt.amp_dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(rt.device.type, dtype=rt.amp_dtype)


class TrainStep:
    """One optimisation step (forward under autocast, loss in fp32, backward, SGD, EMA)."""

    def __init__(self, model: nn.Module, optimizer: torch.optim.Optimizer, rt: Runtime,
                 ema: ModelEMA | None = None) -> None:
        self.model, self.optimizer, self.rt, self.ema = model, optimizer, rt, ema
        self.scaler = torch.amp.GradScaler("cuda") if rt.amp_dtype is torch.float16 else None

    def __call__(self, images: Tensor, targets: list[dict[str, Tensor]]) -> dict[str, Tensor]:
        # Under CPU bf16 autocast the stem conv rounds the images to bf16 anyway; rounding them first
        # halves what the channels-last copy and Focus's space-to-depth move (the conv sees the same values).
        dtype = torch.bfloat16 if self.rt.amp_dtype is torch.bfloat16 and self.rt.device.type == "cpu" else None
        images = images.to(self.rt.device, dtype=dtype, non_blocking=True)
        if self.rt.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        targets = [{k: v.to(self.rt.device) for k, v in t.items()} for t in targets]
        with _autocast(self.rt):
            losses = self.model(images, targets)
        self.optimizer.zero_grad(set_to_none=True)
        if self.scaler is not None:
            self.scaler.scale(losses["total_loss"]).backward()
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            losses["total_loss"].backward()
            self.optimizer.step()
        if self.ema is not None:
            self.ema.update(self.model)
        return {k: v.detach() for k, v in losses.items()}


def build_training(cfg: TrainConfig, num_classes: int, rt: Runtime) -> tuple[nn.Module, torch.optim.Optimizer, str]:
    """Model (with its loss), SGD optimizer, and the input channel order the weights expect."""
    from activescrew.detection.checkpoint import load_checkpoint, load_official_checkpoint
    from activescrew.detection.models import build_model

    torch.manual_seed(cfg.seed)
    channel_order = cfg.channel_order
    if cfg.weights:
        if cfg.weights.endswith((".pth", ".pt", ".pth.tar")):
            model, report = load_official_checkpoint(cfg.weights, num_classes)
            log.warning(report.message)
        else:
            model, meta = load_checkpoint(cfg.weights)
            if model.num_classes != num_classes:
                raise ValueError(f"{cfg.weights}: has {model.num_classes} classes, the data has {num_classes}")
            channel_order = str(meta.get("channel_order", channel_order))
        model.train()
    else:
        model = build_model(cfg.model, num_classes)
    assigner = SimOTAAssigner(center_radius=cfg.assigner_center_radius, use_box_prior=cfg.assigner_box_prior)
    radial: Any = cfg.radial
    model.loss_fn = YOLOXLoss(num_classes, cfg.box_loss, radial, use_l1=False, box_weight=cfg.box_weight,
                              assigner=assigner)
    model = model.to(rt.device)
    if rt.channels_last:
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.SGD(param_groups(model, cfg.weight_decay), lr=cfg.lr, momentum=cfg.momentum,
                          nesterov=cfg.nesterov, foreach=True)
    return model, opt, channel_order


# ---------------------------------------------------------------- training state (safetensors + JSON)


def save_state(run: Path, epoch: int, tensors: dict[str, Tensor], scalars: dict[str, Any]) -> Path:
    """Write ``state/epoch_NNNN.safetensors`` then its JSON (the JSON names the tensors' id), atomically;
    older states are removed afterwards. Returns the JSON path."""
    from safetensors.torch import save

    state_dir = run / "state"
    state_dir.mkdir(parents=True, exist_ok=True)
    sid = uuid.uuid4().hex
    stem = state_dir / f"epoch_{epoch:04d}"
    blob = save({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, metadata={"state_id": sid})
    write_bytes_atomically(stem.with_suffix(".safetensors"), blob)
    write_bytes_atomically(stem.with_suffix(".json"), json.dumps({**scalars, "state_id": sid}, indent=2).encode())
    for old in state_dir.glob("epoch_*"):
        if old.stem != stem.name:
            old.unlink(missing_ok=True)
    return stem.with_suffix(".json")


def load_state(run: Path) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Newest consistent state of a run (tensors, scalars)."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    for js in sorted((run / "state").glob("epoch_*.json"), reverse=True):
        scalars = json.loads(js.read_text())
        st = js.with_suffix(".safetensors")
        if not st.is_file():
            continue
        with safe_open(str(st), "pt") as f:
            if (f.metadata() or {}).get("state_id") != scalars.get("state_id"):
                continue
        return load_file(str(st)), scalars
    raise FileNotFoundError(f"{run}: no resumable training state in {run / 'state'}")


def optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors, scalars = {}, {"param_groups": sd["param_groups"], "state": {}}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, Tensor):
                tensors[f"optim.{pid}.{k}"] = v
            else:
                scalars["state"].setdefault(str(pid), {})[k] = v
    return tensors, scalars


def optimizer_from_flat(opt: torch.optim.Optimizer, tensors: dict[str, Tensor], scalars: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        if key.startswith("optim."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    for pid, extra in scalars.get("state", {}).items():
        state.setdefault(int(pid), {}).update(extra)
    opt.load_state_dict({"state": state, "param_groups": scalars["param_groups"]})


# ---------------------------------------------------------------- evaluation


@torch.no_grad()
def evaluate_model(
    model: nn.Module, samples: list, class_names: list[str], img_size: int, rt: Runtime, cfg: TrainConfig,
    channel_order: str, loss_fn: YOLOXLoss | None = None, batch_size: int = 8,
) -> dict[str, Any]:
    """COCO mAP of ``model`` on ``samples`` (and the mean validation loss when ``loss_fn`` is given)."""
    from activescrew.detection.evaluate import coco_map
    from activescrew.detection.postprocess import postprocess

    net = _unwrap(model)
    was_training = net.training
    net.eval()
    ds = EvalDataset(samples, img_size, channel_order)
    preds: list[dict[str, Any]] = []
    losses: list[float] = []
    for start in range(0, len(ds), batch_size):
        batch = [ds[i] for i in range(start, min(start + batch_size, len(ds)))]
        images, targets, infos = collate(batch)
        images = images.to(rt.device)
        if rt.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        with _autocast(rt):
            ho = net.head_outputs(images)  # type: ignore[operator]
        if loss_fn is not None:
            val = float(loss_fn(ho, [{k: v.to(rt.device) for k, v in t.items()} for t in targets])["total_loss"])
            if math.isfinite(val):  # an early model's eval-mode BN statistics can overflow the decoded boxes
                losses.append(val)
        decoded = torch.cat([ho.boxes_cxcywh.float(), ho.objectness_logits.float().sigmoid().unsqueeze(-1),
                             ho.class_logits.float().sigmoid()], dim=-1)
        dets = postprocess(decoded.cpu(), conf_threshold=cfg.eval_conf, nms_iou=cfg.eval_nms)
        for det, info in zip(dets, infos, strict=True):
            s = samples[info["index"]]
            boxes = det["boxes"] / info["scale"]
            boxes[:, 0::2] = boxes[:, 0::2].clamp(0, s.width)
            boxes[:, 1::2] = boxes[:, 1::2].clamp(0, s.height)
            for b, sc, lab in zip(boxes.tolist(), det["scores"].tolist(), det["labels"].tolist(), strict=True):
                preds.append({"image_id": info["index"] + 1, "category_id": int(lab) + 1,
                              "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]], "score": float(sc)})
    net.train(was_training)
    metrics = coco_map(samples_to_coco(samples, class_names), preds, score_threshold=cfg.operating_conf)
    if losses:
        metrics["val_loss"] = float(np.mean(losses))
    return metrics


@torch.no_grad()
def precise_bn(model: nn.Module, samples: list, img_size: int, rt: Runtime, channel_order: str, batches: int,
               batch_size: int) -> nn.Module:
    """A copy of ``model`` whose BN running statistics are the plain average over ``batches`` training
    batches (letterboxed, no augmentation) at the current weights."""
    net = deepcopy(_unwrap(model))
    bns = [m for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average
    net.train()
    ds = EvalDataset(samples, img_size, channel_order)
    for b in range(batches):
        idx = [(b * batch_size + k) % len(ds) for k in range(min(batch_size, len(ds)))]
        images = collate([ds[i] for i in idx])[0].to(rt.device)
        if rt.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        with _autocast(rt):
            net.head_outputs(images)  # type: ignore[operator]
    return net.eval()


# ---------------------------------------------------------------- the loop


def epoch_order(seed: int, epoch: int, n: int, rank: int = 0, world_size: int = 1) -> np.ndarray:
    """This rank's share of epoch ``epoch``'s shuffled sample order. Under DDP the order is padded by
    wrapping round (as ``DistributedSampler`` does) so that every rank gets the same number of samples,
    hence of steps: DDP's gradient all-reduce pairs the ranks' steps one to one."""
    order = np.random.default_rng((seed, epoch, 1)).permutation(n)
    if world_size > 1:
        order = np.resize(order, math.ceil(n / world_size) * world_size)
    return order[rank::world_size]


def _batches(ds: TrainDataset, order: np.ndarray, batch_size: int, workers: int, seed: int = 0) -> Iterator[Any]:
    """The epoch's batches in ``order``, loaded by ``workers`` processes (0: here). The loader seeds its
    workers from a generator of its own (``seed``), not from torch's global one, so the training state,
    RNG included, does not depend on the number of workers (the augmentation draws its own, per image)."""
    if workers == 0:
        for start in range(0, len(order), batch_size):
            yield collate([ds[int(i)] for i in order[start : start + batch_size]])
        return
    batches = [order[s : s + batch_size].tolist() for s in range(0, len(order), batch_size)]
    loader: Any = torch.utils.data.DataLoader(
        ds, batch_sampler=batches, num_workers=workers, collate_fn=collate,  # type: ignore[arg-type]
        generator=torch.Generator().manual_seed(seed),
    )
    yield from loader


def train(cfg: TrainConfig, resume: str | Path | None = None, stop_after_epoch: int | None = None,
          progress: bool = True, on_epoch_end: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Train (or resume ``resume``, a run folder, with ``cfg``'s epochs); returns the final metrics.

    ``stop_after_epoch`` ends the session after that epoch as if the process had been killed there.
    ``on_epoch_end`` is called (first process only) with each epoch's ``metrics.csv`` row once that
    epoch's checkpoints are written: ``time_s`` is its training time, ``eval_s`` its evaluation's (s).
    """
    rt = resolve_runtime(cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    enable_kernels(cfg.cpu_kernels)
    if rt.world_size > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if rt.device.type == "cuda" else "gloo")
    if rt.device.type == "cuda":
        torch.cuda.set_device(rt.device)
    run = Path(resume) if resume is not None else Path(cfg.out)
    is_main = rt.rank == 0
    data, formats = load_datasets(cfg.data_folders, cfg.format, cfg.skip_bad,  # type: ignore[arg-type]
                                  val_fraction=cfg.val_fraction, seed=cfg.seed)
    names = data.class_names
    if cfg.val_data_folders:
        val, _ = load_datasets(cfg.val_data_folders, cfg.format, cfg.skip_bad,  # type: ignore[arg-type]
                               class_names=names, val_fraction=cfg.val_fraction, seed=cfg.seed)
        data.train, data.val = data.train + data.val, val.train + val.val
    if not data.val:
        raise AnnotationError(f"{', '.join(cfg.data_folders)}: need at least 2 images to split into train/val, found "
                              f"{len(data.train)} (or give a validation folder, --val-data)")
    model, opt, channel_order = build_training(cfg, len(names), rt)
    ema = ModelEMA(model, cfg.ema_decay) if cfg.ema else None
    start_epoch, it, best = 0, 0, -1.0
    scalars: dict[str, Any] = {}
    history: list[dict[str, Any]] = []
    if resume is not None:
        tensors, scalars = load_state(run)
        _unwrap(model).load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        if ema is not None:
            ema.module.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")})
            ema.updates = int(scalars["ema_updates"])
        optimizer_from_flat(opt, tensors, scalars["optimizer"])
        torch.set_rng_state(tensors["rng.torch"])
        start_epoch, it, best = int(scalars["epoch"]) + 1, int(scalars["iteration"]), float(scalars["best_map75"])
        history = list(scalars.get("history", []))
        channel_order = str(scalars.get("channel_order", channel_order))
        best = max(best, _recorded_best(run))
    if is_main:
        run.mkdir(parents=True, exist_ok=True)
        write_text_atomically(run / "config.json", cfg.to_json() + "\n")
    ddp_model: nn.Module = model
    if rt.world_size > 1:
        ddp_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[rt.device.index] if rt.device.type == "cuda" else None)
    train_ds = TrainDataset(data.train, cfg.img_size, cfg.augment, cfg.seed, channel_order)
    per_rank = max(1, cfg.batch_size // rt.world_size)
    iters_per_epoch = math.ceil(math.ceil(len(train_ds) / rt.world_size) / per_rank)  # steps per rank
    step = TrainStep(ddp_model, opt, rt, ema)
    if resume is not None and step.scaler is not None and scalars.get("grad_scaler"):
        step.scaler.load_state_dict(scalars["grad_scaler"])  # fp16 loss scale and its growth counter
    writer = _tensorboard(run) if is_main else None
    meta_base = {"class_names": names, "input_size": [cfg.img_size, cfg.img_size], "channel_order": channel_order,
                 "train_config": json.loads(cfg.to_json()),
                 "dataset_format": data.format if len(set(formats)) == 1 else "+".join(formats),
                 "images": {"train": len(data.train), "val": len(data.val)}}
    from activescrew.detection.checkpoint import save_checkpoint

    metrics: dict[str, Any] = {}
    for epoch in range(start_epoch, cfg.epochs):
        no_aug = epoch >= cfg.epochs - cfg.no_aug_epochs
        train_ds.set_epoch(epoch, mosaic=not no_aug)
        loss_mod = _unwrap(model).loss_fn
        loss_mod.use_l1 = no_aug  # type: ignore[union-attr]
        order = epoch_order(cfg.seed, epoch, len(train_ds), rt.rank, rt.world_size)
        sums = dict.fromkeys(LOSS_KEYS, 0.0)
        n = 0
        t0 = time.perf_counter()
        bar = _progress(iters_per_epoch, f"epoch {epoch + 1}/{cfg.epochs}", progress and is_main)
        for images, targets, _ in _batches(train_ds, order, per_rank, cfg.workers, seed=cfg.seed * 100_003 + epoch):
            lr = lr_at(cfg, it, iters_per_epoch)
            for g in opt.param_groups:
                g["lr"] = lr
            if cfg.multiscale_range and not no_aug:
                images, targets = _random_resize(images, targets, cfg, epoch, it)
            losses = step(images, targets)
            it += 1
            n += 1
            for k in LOSS_KEYS:
                sums[k] += float(losses[k])
            if bar is not None:
                bar.update(1)
                bar.set_postfix({k.split("_")[0]: f"{float(losses[k]):.3f}" for k in LOSS_KEYS} | {"lr": f"{lr:.2e}"})
        if bar is not None:
            bar.close()
        row: dict[str, Any] = {"epoch": epoch + 1, "lr": lr_at(cfg, it, iters_per_epoch),
                               "time_s": round(time.perf_counter() - t0, 2)}
        row.update({f"train_{k}": sums[k] / max(n, 1) for k in LOSS_KEYS})
        eval_model = ema.module if ema is not None else _unwrap(model)
        if is_main and ((epoch + 1) % cfg.eval_interval == 0 or epoch + 1 == cfg.epochs):
            if cfg.precise_bn_batches:
                eval_model = precise_bn(eval_model, data.train, cfg.img_size, rt, channel_order,
                                        cfg.precise_bn_batches, per_rank)
            t_eval = time.perf_counter()
            metrics = evaluate_model(eval_model, data.val, names, cfg.img_size, rt, cfg, channel_order, loss_mod)  # type: ignore[arg-type]
            row["eval_s"] = round(time.perf_counter() - t_eval, 2)
            row.update({"val_loss": metrics.get("val_loss"), "mAP": metrics["mAP"], "mAP50": metrics["mAP50"],
                        "mAP75": metrics["mAP75"], "precision": metrics["precision"], "recall": metrics["recall"]})
        if is_main:
            history.append(row)
            _write_csv(run / "metrics.csv", history)
            if writer is not None:
                for k, v in row.items():
                    if isinstance(v, int | float) and k != "epoch":
                        writer.add_scalar(k, v, epoch + 1)
                writer.flush()
            meta = {**meta_base, "epoch": epoch + 1, "metrics": {k: row.get(k) for k in ("mAP", "mAP50", "mAP75")}}
            save_checkpoint(run / "last", eval_model, meta)
            if "mAP75" in row and row["mAP75"] > best:
                best = float(row["mAP75"])
                save_checkpoint(run / "best", eval_model, meta)
                if metrics:
                    write_text_atomically(run / "best_metrics.json", json.dumps(_jsonable(metrics), indent=2))
            tensors = {f"model.{k}": v for k, v in _unwrap(model).state_dict().items()}
            if ema is not None:
                tensors.update({f"ema.{k}": v for k, v in ema.module.state_dict().items()})
            opt_t, opt_s = optimizer_to_flat(opt)
            tensors.update(opt_t)
            tensors["rng.torch"] = torch.get_rng_state()
            save_state(run, epoch, tensors, {
                "format": STATE_FORMAT, "epoch": epoch, "iteration": it, "best_map75": best,
                "ema_updates": ema.updates if ema is not None else 0, "optimizer": opt_s,
                "grad_scaler": step.scaler.state_dict() if step.scaler is not None else None,
                "history": history, "channel_order": channel_order, "config": asdict(cfg)})
            _plots(run, history, metrics, names)
            if on_epoch_end is not None:
                on_epoch_end(dict(row))
        if stop_after_epoch is not None and epoch + 1 >= stop_after_epoch:
            break
    if writer is not None:
        writer.close()
    return metrics


def _recorded_best(run: Path) -> float:
    """The mAP75 that ``best`` records (-1 when there is none): a kill after ``best`` was written but
    before the epoch's state leaves the state's best below it, and a resumed epoch must not replace that
    ``best`` by a worse one. Read as ``read_meta`` reads it, so a kill between ``best``'s two files
    counts the weights that were written."""
    from activescrew.detection.checkpoint import read_meta

    try:
        return float(read_meta(run / "best")["metrics"]["mAP75"])
    except (OSError, ValueError, KeyError, TypeError):
        return -1.0


def _random_resize(images: Tensor, targets: list[dict[str, Tensor]], cfg: TrainConfig, epoch: int, it: int
                   ) -> tuple[Tensor, list[dict[str, Tensor]]]:
    """Multi-scale: every ``multiscale_interval`` iterations a new size in img_size +- range * 32 px."""
    rng = np.random.default_rng((cfg.seed, it // cfg.multiscale_interval, 2))
    base = cfg.img_size // 32
    size = 32 * int(rng.integers(max(1, base - cfg.multiscale_range), base + cfg.multiscale_range + 1))
    if size == images.shape[-1]:
        return images, targets
    s = size / images.shape[-1]
    images = F.interpolate(images, size=(size, size), mode="bilinear", align_corners=False)
    return images, [{"boxes": t["boxes"] * s, "labels": t["labels"]} for t in targets]


def _progress(total: int, desc: str, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True)


def _tensorboard(run: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(run / "tensorboard"))


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    write_text_atomically(path, text.getvalue())


def _jsonable(metrics: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(metrics, default=float))


def _plots(run: Path, history: list[dict[str, Any]], metrics: dict[str, Any], names: list[str]) -> None:
    from activescrew.detection.plots import plot_loss_curve, plot_pr_curves

    plot_loss_curve(history, run / "loss_curve.png")
    if metrics.get("pr_curves"):
        plot_pr_curves(metrics["pr_curves"], run / "pr_curve.png")
