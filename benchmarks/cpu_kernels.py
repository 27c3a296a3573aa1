"""Our CPU training kernels against PyTorch's ops, per layer shape of YOLOX-nano (batch 8, 416 px).

Two tables of median milliseconds (interleaved rounds after warm-up, bf16 channels-last tensors):
  * BatchNorm + SiLU, forward and backward: PyTorch's ``batch_norm`` + ``silu`` against ``fused_bn_silu``;
  * the input gradient of a 3x3 depthwise conv: oneDNN in bf16, oneDNN in float32 with the conversions
    (what training used before), and our kernel, for stride 2 (where training uses ours) and stride 1
    (where it keeps oneDNN).

    python benchmarks/cpu_kernels.py [--threads 1] [--runs 10] [--warmup 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections.abc import Callable

import torch
import torch.nn.functional as F
from inference import interleaved_ms  # benchmarks/ is on sys.path when this runs as a script

from activescrew.detection.models import cpu_kernels
from activescrew.detection.models.fused_bn_silu import fused_bn_silu
from activescrew.detection.models.network_blocks import BN_EPS, BN_MOMENTUM, _depthwise_input_grad_kernel

BN_SHAPES = [(8, 16, 208, 208), (8, 32, 104, 104), (8, 64, 52, 52), (8, 128, 26, 26), (8, 256, 13, 13)]
DW_SHAPES = [(8, 16, 208, 208), (8, 32, 104, 104), (8, 64, 52, 52), (8, 128, 26, 26)]


def median_ms(fns: dict[str, Callable[[], object]], runs: int, warmup: int) -> dict[str, float]:
    """Median ms per function over rounds timed round-robin (``inference.interleaved_ms``)."""
    return {k: statistics.median(v) for k, v in interleaved_ms(fns, runs, warmup).items()}


def channels_last_bf16(shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
    return torch.randn(shape, generator=generator).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)


def bn_silu_row(shape: tuple[int, int, int, int], runs: int, warmup: int) -> dict[str, float]:
    g = torch.Generator().manual_seed(0)
    x, grad = channels_last_bf16(shape, g), channels_last_bf16(shape, g)
    bn = torch.nn.BatchNorm2d(shape[1], eps=BN_EPS, momentum=BN_MOMENTUM).train()

    def pytorch() -> None:
        xin = x.detach().requires_grad_()
        F.silu(F.batch_norm(xin, bn.running_mean, bn.running_var, bn.weight, bn.bias, True, BN_MOMENTUM,
                            BN_EPS)).backward(grad)

    def fused() -> None:
        xin = x.detach().requires_grad_()
        fused_bn_silu(xin, bn).backward(grad)

    return median_ms({"pytorch": pytorch, "fused": fused}, runs, warmup)


def depthwise_row(shape: tuple[int, int, int, int], stride: int, runs: int, warmup: int) -> dict[str, float]:
    g = torch.Generator().manual_seed(1)
    n, c, h, w = shape
    x = channels_last_bf16(shape, g)
    weight = torch.randn(c, 1, 3, 3, generator=g).to(torch.bfloat16)
    out_shape = (n, c, (h + 2 - 3) // stride + 1, (w + 2 - 3) // stride + 1)
    grad = channels_last_bf16(out_shape, g)
    args = ([stride, stride], [1, 1], [1, 1], False, [0, 0], c, [True, False, False])

    def onednn_bf16() -> None:
        torch.ops.aten.convolution_backward(grad, x, weight, None, *args)

    def onednn_fp32() -> None:
        like = torch.empty_like(x, dtype=torch.float32)
        torch.ops.aten.convolution_backward(grad.float(), like, weight.float(), None, *args)[0].to(torch.bfloat16)

    def ours() -> None:
        _depthwise_input_grad_kernel(grad, weight, x.shape, [stride, stride], [1, 1])

    return median_ms({"bf16": onednn_bf16, "fp32": onednn_fp32, "ours": ours}, runs, warmup)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1, help="torch and kernel threads (default 1)")
    parser.add_argument("--runs", type=int, default=10, help="timed rounds (default 10)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls per function first (default 2)")
    args = parser.parse_args(argv)
    for flag, value, least in (("--threads", args.threads, 1), ("--runs", args.runs, 1), ("--warmup", args.warmup, 0)):
        if value < least:
            parser.error(f"{flag} must be >= {least}, got {value}")
    cpu_kernels.enable_kernels(True)
    if cpu_kernels.load_kernels() is None:
        print(f"the kernels cannot run here: {cpu_kernels.unavailable_reason()}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    print(f"median ms, {args.threads} thread(s), {args.runs} rounds after {args.warmup} warm-up calls\n")
    print("| BatchNorm + SiLU, forward + backward | PyTorch | fused kernel | speed-up |")
    print("|---|---:|---:|---:|")
    for shape in BN_SHAPES:
        r = bn_silu_row(shape, args.runs, args.warmup)
        print(f"| {list(shape)} | {r['pytorch']:.2f} | {r['fused']:.2f} | {r['pytorch'] / r['fused']:.2f}x |")
    print("\n| depthwise 3x3 input gradient | stride | oneDNN bf16 | oneDNN fp32 + conversions | ours |")
    print("|---|---:|---:|---:|---:|")
    for stride in (2, 1):
        for shape in DW_SHAPES:
            r = depthwise_row(shape, stride, args.runs, args.warmup)
            print(f"| {list(shape)} | {stride} | {r['bf16']:.2f} | {r['fp32']:.2f} | {r['ours']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
