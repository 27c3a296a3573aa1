"""Seconds per training step: our trainer (default runtime) vs the reference ``pixeltable-yolox`` fp32 step.

Both get the same inputs and, for the loss-equality check, the same weights (the reference's random init
loaded into our model with strict=True) and the reference's SimOTA settings with the IoU loss.

    python benchmarks/train_step.py --model yolox-nano --batch 8 --img-size 416 --iters 10 [--json]

Also timed: our default step with the opt-in CPU kernels (``TrainConfig.cpu_kernels``, off by default).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torch import nn

SIZES = {"yolox-nano": (0.33, 0.25, True), "yolox-tiny": (0.33, 0.375, False), "yolox-s": (0.33, 0.5, False)}


def reference_model(name: str, num_classes: int) -> nn.Module:
    from yolox.models import YoloPafpn, YoloxHead, YoloxModule

    depth, width, dw = SIZES[name]
    model = YoloxModule(YoloPafpn(depth, width, depthwise=dw), YoloxHead(num_classes, width, depthwise=dw))
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eps, m.momentum = 1e-3, 0.03
    model.head.initialize_biases(1e-2)
    return model.train()


def make_inputs(
    batch: int, size: int, seed: int = 0
) -> tuple[torch.Tensor, list[dict[str, torch.Tensor]], torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, 3, size, size, generator=g) * 255
    targets, ref = [], torch.zeros(batch, 50, 5)
    for b in range(batch):
        n = 6
        wh = torch.rand(n, 2, generator=g) * size * 0.2 + 12
        xy = torch.rand(n, 2, generator=g) * (size - wh)
        boxes = torch.cat([xy, xy + wh], 1)
        labels = torch.randint(0, 2, (n,), generator=g)
        targets.append({"boxes": boxes, "labels": labels})
        ref[b, :n, 0] = labels.float()
        ref[b, :n, 1:3] = xy + wh / 2
        ref[b, :n, 3:5] = wh
    return images, targets, ref


def interleaved(fns: dict[str, object], iters: int, warmup: int = 2) -> dict[str, float]:
    """Median seconds per call of each function, timed round-robin so that the load of a shared
    machine drifts over all of them alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()  # type: ignore[operator]
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(iters):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()  # type: ignore[operator]
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="yolox-nano", choices=sorted(SIZES))
    ap.add_argument("--batch", type=int, default=8, help="images per step (8)")
    ap.add_argument("--img-size", type=int, default=416, help="square input side, px, a multiple of 32 (416)")
    ap.add_argument("--iters", type=int, default=10, help="timed steps per variant, after 2 untimed (10)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--json", action="store_true", help="print one JSON object only")
    args = ap.parse_args()
    if args.batch < 1:
        ap.error(f"--batch must be >= 1, got {args.batch}")
    if args.img_size < 32 or args.img_size % 32:
        ap.error(f"--img-size must be a positive multiple of 32, got {args.img_size}")
    if args.iters < 1:
        ap.error(f"--iters must be >= 1, got {args.iters}")
    if args.threads is not None and args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    if args.threads:
        torch.set_num_threads(args.threads)

    from activescrew.detection.assigner import SimOTAAssigner
    from activescrew.detection.engine.config import TrainConfig
    from activescrew.detection.engine.trainer import Runtime, TrainStep, build_training, param_groups, resolve_runtime
    from activescrew.detection.losses import YOLOXLoss
    from activescrew.detection.models.cpu_kernels import enable_kernels, load_kernels

    images, targets, ref_labels = make_inputs(args.batch, args.img_size)
    cfg = TrainConfig(model=args.model, batch_size=args.batch, img_size=args.img_size, device="cpu")

    # 1. loss equality in fp32: reference weights in our model, reference SimOTA settings, IoU loss
    torch.manual_seed(0)
    ref = reference_model(args.model, 2)
    fp32 = Runtime(torch.device("cpu"), None, False)
    ours, _, _ = build_training(cfg, 2, fp32)
    ours.load_state_dict(ref.state_dict(), strict=True)
    ours.loss_fn = YOLOXLoss(2, "iou", assigner=SimOTAAssigner(1.5, use_box_prior=False, outside_cost=1e6))
    with torch.no_grad():
        ref_loss = {k: float(v) for k, v in ref(images.clone(), ref_labels).items()}
        our_loss = {k: float(v) for k, v in ours(images.clone(), targets).items()}
    equal = abs(ref_loss["total_loss"] - our_loss["total_loss"]) <= 1e-4 * abs(ref_loss["total_loss"])

    # 2. the reference's fp32 step
    ref_opt = torch.optim.SGD(param_groups(ref, cfg.weight_decay), lr=cfg.lr, momentum=cfg.momentum, nesterov=True)

    def ref_step() -> None:
        out = ref(images, ref_labels)
        ref_opt.zero_grad(set_to_none=True)
        out["total_loss"].backward()
        ref_opt.step()

    # 3. our trainer's step as configured by default on this machine (and in fp32 for comparison)
    from activescrew.detection.engine.trainer import ModelEMA

    default_rt = resolve_runtime(cfg)
    default_label = f"ours, default ({default_rt.amp_dtype or 'fp32'}, channels_last={default_rt.channels_last}, " \
        f"{cfg.box_loss})"
    kernels_label = default_label[:-1] + ", --cpu-kernels)"
    enable_kernels(True)
    variants = [("ours, fp32", fp32, False), (default_label, default_rt, False)]
    if load_kernels() is not None and default_rt.amp_dtype is torch.bfloat16:
        variants.append((kernels_label, default_rt, True))
    fns: dict[str, object] = {"reference pixeltable-yolox, fp32": ref_step}
    for label, rt, kernels in variants:
        model, opt, _ = build_training(cfg, 2, rt)
        ema = ModelEMA(model, cfg.ema_decay) if cfg.ema else None
        step = TrainStep(model, opt, rt, ema)

        def run(step: TrainStep = step, kernels: bool = kernels) -> object:
            enable_kernels(kernels)
            return step(images, targets)

        fns[label] = run
    med = interleaved(fns, args.iters)
    ref_s = med["reference pixeltable-yolox, fp32"]
    rows = list(med.items())
    result: dict[str, object] = {"s_per_iter": med[default_label], "img_per_s": args.batch / med[default_label]}
    result.update({
        "reference_s_per_iter": ref_s, "reference_img_per_s": args.batch / ref_s,
        "speedup_vs_reference": ref_s / float(result["s_per_iter"]),  # type: ignore[arg-type]
        "fp32_loss_reference": ref_loss["total_loss"], "fp32_loss_ours": our_loss["total_loss"],
        "fp32_loss_equal": equal, "threads": torch.get_num_threads(),
        "s_per_iter_cpu_kernels": med.get(kernels_label),
        "speedup_vs_reference_cpu_kernels": ref_s / med[kernels_label] if kernels_label in med else None,
        "model": args.model, "batch": args.batch, "img_size": args.img_size, "iters": args.iters,
    })
    if args.json:
        print(json.dumps(result))
        return
    threads = torch.get_num_threads()
    print(f"{args.model}, batch {args.batch}, {args.img_size} px, {threads} threads, {args.iters} iters")
    print("| step | s/iter | img/s | vs reference |\n|---|---:|---:|---:|")
    for label, s in rows:
        print(f"| {label} | {s:.3f} | {args.batch / s:.1f} | {ref_s / s:.2f}x |")
    print(f"fp32 loss, same weights and inputs: reference {ref_loss['total_loss']:.6f}, "
          f"ours {our_loss['total_loss']:.6f} ({'equal' if equal else 'DIFFERENT'})")
    print(f"terms: reference {ref_loss}\n       ours {our_loss}")


if __name__ == "__main__":
    main()
