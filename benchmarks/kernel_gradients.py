"""Whole-network gradients of bf16 training variants against fp32, on real mosaic batches.

For each batch (screws-reconcycle, seeded Mosaic/MixUp at 416 px, the shipped model's weights) it
computes the training loss's gradient in fp32 and in three bf16 variants (autocast + channels_last):
PyTorch's bf16 ops, PyTorch's float32 BatchNorm + SiLU rounded to bf16 once, and our CPU kernels
(``enable_kernels(True)``). It prints each variant's cosine and norm ratio against fp32, per batch and
averaged. The bf16 variants run in bf16 on any CPU; the kernel column needs AVX-512 BF16 and is left out
(with a note) where the kernels cannot run.

    python benchmarks/kernel_gradients.py [--batches 10] [--threads 1]
"""

from __future__ import annotations

import argparse
import copy
import statistics

import numpy as np
import torch
import torch.nn.functional as F


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=10, help="mosaic batches of 8 images (default 10)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--data", default="../shared/data/screws-reconcycle",
                    help="dataset folder the batches come from (default ../shared/data/screws-reconcycle)")
    ap.add_argument("--weights", default="src/activescrew/models/yolox_nano_sim",
                    help="checkpoint the gradients are taken at (default: the shipped model)")
    args = ap.parse_args()
    if args.batches < 1:
        ap.error(f"--batches must be >= 1, got {args.batches}")
    if args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)

    from activescrew.detection.data import load_dataset
    from activescrew.detection.data.common import AnnotationError
    from activescrew.detection.data.dataset import TrainDataset, collate
    from activescrew.detection.engine.config import TrainConfig
    from activescrew.detection.engine.trainer import _autocast, build_training, resolve_runtime
    from activescrew.detection.models import network_blocks as nb
    from activescrew.detection.models.cpu_kernels import enable_kernels, load_kernels, unavailable_reason

    # bf16 whatever the CPU ("auto" would pick fp32 on a CPU without native bf16, and the bf16 input would
    # then meet fp32 weights)
    cfg = TrainConfig(model="yolox-nano", batch_size=8, img_size=416, device="cpu", data=args.data,
                      weights=args.weights, precision="bf16")
    rt = resolve_runtime(cfg)
    try:
        data = load_dataset(args.data, None, False, val_fraction=0.1, seed=0)
        base, _, channel_order = build_training(cfg, len(data.class_names), rt)
    except (AnnotationError, FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"kernel_gradients.py: error: {exc}") from None
    if len(data.train) < 8:
        raise SystemExit(f"kernel_gradients.py: error: --data {args.data}: {len(data.train)} training images, "
                         "a batch needs 8")
    ds = TrainDataset(data.train, cfg.img_size, cfg.augment, 0, channel_order)
    ds.set_epoch(0, mosaic=True)
    plain_forward = nb.ConvBNAct.forward

    def float32_bn_forward(self: nb.ConvBNAct, x: torch.Tensor) -> torch.Tensor:
        """ConvBNAct with BatchNorm + SiLU in float32, rounded to bf16 once (the conv as usual)."""
        conv = self.conv
        if nb._is_strided_depthwise(conv) and nb._needs_bf16_cpu_backward(x, conv.weight):
            y = nb.StridedDepthwiseConvBF16.apply(x.to(torch.bfloat16), conv.weight, conv.stride, conv.padding)
        else:
            y = conv(x)
        if isinstance(self.act, nb.SiLU) and self.training and y.dtype == torch.bfloat16:
            with torch.autocast("cpu", enabled=False):
                return F.silu(self.bn(y.float())).to(torch.bfloat16)
        return plain_forward(self, x)

    def gradient(mode: str, images: torch.Tensor, targets: list) -> torch.Tensor:
        enable_kernels(mode == "our kernels")
        nb.ConvBNAct.forward = float32_bn_forward if mode == "float32 BN+SiLU, rounded once" else plain_forward  # type: ignore[method-assign]
        try:
            model = copy.deepcopy(base)
            x = images.contiguous(memory_format=torch.channels_last)
            if mode == "fp32":
                model(x, targets)["total_loss"].backward()
            else:
                with _autocast(rt):
                    model(x.to(torch.bfloat16), targets)["total_loss"].backward()
        finally:
            nb.ConvBNAct.forward = plain_forward  # type: ignore[method-assign]
            enable_kernels(False)
        return torch.cat([p.grad.float().flatten() for p in model.parameters() if p.grad is not None])

    modes = ["PyTorch bf16 ops", "float32 BN+SiLU, rounded once", "our kernels"]
    enable_kernels(True)
    if load_kernels() is None:  # the column would be PyTorch's ops again under another name
        print(f"note: no 'our kernels' column: {unavailable_reason()}\n")
        modes.remove("our kernels")
    enable_kernels(False)
    cosines: dict[str, list[float]] = {m: [] for m in modes}
    rng = np.random.default_rng(0)
    print("| batch | " + " | ".join(f"{m}: cosine / norm ratio" for m in modes) + " |")
    print("|---|" + "---|" * len(modes))
    for b in range(args.batches):
        images, targets, _ = collate([ds[int(i)] for i in rng.choice(len(ds), 8, replace=False)])
        ref = gradient("fp32", images, targets)
        cells = []
        for m in modes:
            g = gradient(m, images, targets)
            cos = float(F.cosine_similarity(g, ref, dim=0))
            cosines[m].append(cos)
            cells.append(f"{cos:.3f} / {float(g.norm() / ref.norm()):.2f}")
        print(f"| {b} | " + " | ".join(cells) + " |", flush=True)
    print("| mean cosine | " + " | ".join(f"{statistics.mean(cosines[m]):.3f}" for m in modes) + " |")


if __name__ == "__main__":
    main()
