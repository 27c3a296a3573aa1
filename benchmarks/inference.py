"""Inference latency of our YOLOX vs the reference implementation (pixeltable-yolox), batch 1, CPU.

Backends per model and input size, all with the same (random, seeded) weights:
  * ours eager fp32         - ``model(x)`` under ``torch.inference_mode``
  * ours eager fp32 fused   - BatchNorm folded into the convs (what ``Detector`` runs by default)
  * ours bf16 channels_last - fused, CPU bf16 autocast, NHWC
  * ONNX Runtime            - ``export_onnx`` file, CPUExecutionProvider
  * ONNX Runtime int8       - the same file through ``quantize_onnx`` (default ``QuantizeConfig``), calibrated
                              on synthetic scenes: a speed figure only, the weights are random (accuracy of
                              int8 models is in benchmarks/quantization.py)
  * reference eager fp32    - pixeltable-yolox ``YoloxModule`` forward

Prints a Markdown table of median (and min) milliseconds over ``--runs`` rounds after ``--warmup`` runs;
the backends are interleaved round by round; "reference / ORT" is the median of the per-round ratios.
Network forward only (no letterbox/NMS). Needs the ``bench`` and ``onnx`` extras.

    python benchmarks/inference.py [--models yolox-nano,yolox-tiny,yolox-s] [--sizes 416,640]
        [--runs 10] [--warmup 3] [--threads 2] [--json]
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch


def interleaved_ms(fns: dict[str, Callable[[], object]], runs: int, warmup: int) -> dict[str, list[float]]:
    """Time every backend once per round, round after round: on a shared CPU, load spikes then hit all
    backends alike instead of whichever happened to run during the spike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(runs):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[key].append((time.perf_counter() - t0) * 1e3)
    return times


def synthetic_scenes(n: int, seed: int = 0) -> list[np.ndarray]:
    """Grey 480 x 640 RGB scenes with coloured discs, to calibrate int8 scales for timing runs."""
    import cv2

    rng = np.random.default_rng(seed)
    scenes = []
    for _ in range(n):
        img = np.full((480, 640, 3), int(rng.integers(60, 200)), np.uint8)
        for _ in range(20):
            centre = (int(rng.integers(0, 640)), int(rng.integers(0, 480)))
            colour = tuple(int(v) for v in rng.integers(0, 256, 3))
            cv2.circle(img, centre, int(rng.integers(5, 40)), colour, -1)
        scenes.append(img)
    return scenes


def reference_model(name: str, num_classes: int) -> torch.nn.Module:
    from yolox.config import YoloxConfig

    cfg = YoloxConfig.get_named_config(name)
    if cfg is None:
        raise SystemExit(f"the reference implementation has no model {name!r}")
    cfg.num_classes = num_classes
    return cfg.get_model().eval()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--models", default="yolox-nano,yolox-tiny,yolox-s",
                        help="comma-separated YOLOX variants (yolox-nano,yolox-tiny,yolox-s)")
    parser.add_argument("--sizes", default="416,640", help="comma-separated square input sides, px, multiples of 32")
    parser.add_argument("--runs", type=int, default=10, help="timed rounds (10)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed calls per backend first (3)")
    parser.add_argument("--threads", type=int, default=2, help="torch and ONNX Runtime intra-op threads (2)")
    parser.add_argument("--num-classes", type=int, default=2, help="classes of the random-weight models (2)")
    parser.add_argument("--no-reference", action="store_true", help="skip pixeltable-yolox")
    parser.add_argument("--no-int8", action="store_true", help="skip the int8 ONNX model")
    parser.add_argument("--json", action="store_true", help="also print the rows as JSON")
    parser.add_argument("--ort-spinning", action="store_true",
                        help="let ONNX Runtime's threads spin after each call (its default); off by default here, "
                             "because with more than one thread they would spin through the next backend's turn "
                             "in the round-robin and slow it")
    args = parser.parse_args(argv)
    from activescrew.detection.models.build import canonical_name

    models = []
    for name in (m for m in args.models.split(",") if m.strip()):
        try:
            models.append(canonical_name(name))
        except ValueError as exc:
            parser.error(f"--models: {exc}")
    if not models:
        parser.error("--models: no model given")
    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--sizes: comma-separated integers expected, got {args.sizes!r}")
    if not sizes or any(s < 32 or s % 32 for s in sizes):
        parser.error(f"--sizes: positive multiples of 32 expected, got {args.sizes!r}")
    for flag, value, least in (("--runs", args.runs, 1), ("--warmup", args.warmup, 0), ("--threads", args.threads, 1),
                               ("--num-classes", args.num_classes, 1)):
        if value < least:
            parser.error(f"{flag} must be >= {least}, got {value}")

    from activescrew.detection.detector import OnnxModel
    from activescrew.detection.export import export_onnx
    from activescrew.detection.models import build_model, fused_for_inference
    from activescrew.detection.quantize import quantize_onnx

    torch.set_num_threads(args.threads)
    bf16_ok = torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in models:
            torch.manual_seed(0)
            ours = build_model(name, args.num_classes).eval()
            fused = fused_for_inference(ours)
            fused_cl = fused_for_inference(ours).to(memory_format=torch.channels_last)
            ref = None
            if not args.no_reference:
                ref = reference_model(name, args.num_classes)
                ref.load_state_dict(ours.state_dict(), strict=True)
            for size in sizes:
                x = torch.rand(1, 3, size, size) * 255
                x_cl = x.contiguous(memory_format=torch.channels_last)
                onnx_path = export_onnx(ours, Path(tmp) / f"{name}-{size}.onnx", input_size=(size, size))
                ort = OnnxModel(onnx_path, num_threads=args.threads, allow_spinning=args.ort_spinning)
                ort_int8 = None
                if not args.no_int8:
                    int8_path = quantize_onnx(onnx_path, Path(tmp) / f"{name}-{size}-int8.onnx", synthetic_scenes(8))
                    ort_int8 = OnnxModel(int8_path, num_threads=args.threads, allow_spinning=args.ort_spinning)

                def run(
                    model: torch.nn.Module, inp: torch.Tensor, bf16: bool = False
                ) -> Callable[[], object]:
                    def fn() -> object:
                        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else nullcontext()
                        with torch.inference_mode(), ctx:
                            return model(inp)

                    return fn

                fns: dict[str, Callable[[], object]] = {
                    "eager_fp32": run(ours, x),
                    "eager_fp32_fused": run(fused, x),
                }
                if bf16_ok:
                    fns["bf16_channels_last"] = run(fused_cl, x_cl, True)
                fns["onnxruntime"] = functools.partial(ort, x)
                if ort_int8 is not None:
                    fns["onnxruntime_int8"] = functools.partial(ort_int8, x)
                if ref is not None:
                    fns["reference"] = run(ref, x)
                times = interleaved_ms(fns, args.runs, args.warmup)
                row: dict[str, object] = {"model": name, "size": size}
                for key, values in times.items():
                    row[f"{key}_ms"] = statistics.median(values)
                    row[f"{key}_min_ms"] = min(values)
                if ref is not None:
                    row["reference_over_ort"] = statistics.median(
                        r / o for r, o in zip(times["reference"], times["onnxruntime"], strict=True)
                    )
                if ref is not None and ort_int8 is not None:
                    row["reference_over_ort_int8"] = statistics.median(
                        r / o for r, o in zip(times["reference"], times["onnxruntime_int8"], strict=True)
                    )
                rows.append(row)
                print(f"done {name} {size}", file=sys.stderr, flush=True)

    cols = [
        ("model", "model"),
        ("size", "input px"),
        ("eager_fp32_ms", "ours eager fp32"),
        ("eager_fp32_fused_ms", "ours eager fp32 fused"),
        ("bf16_channels_last_ms", "ours bf16 + channels_last"),
        ("onnxruntime_ms", "ONNX Runtime"),
        ("onnxruntime_min_ms", "ONNX Runtime (min)"),
        ("onnxruntime_int8_ms", "ONNX Runtime int8"),
        ("reference_ms", "reference eager fp32"),
        ("reference_min_ms", "reference (min)"),
        ("reference_over_ort", "reference / ORT"),
        ("reference_over_ort_int8", "reference / ORT int8"),
    ]
    cols = [c for c in cols if any(c[0] in r for r in rows)]
    spin = "spinning" if args.ort_spinning else "not spinning"
    print(f"\nmedian ms, batch 1, {args.threads} threads (ONNX Runtime's {spin}), {args.runs} rounds after "
          f"{args.warmup} warm-up\n")
    print("| " + " | ".join(title for _, title in cols) + " |")
    print("|" + "|".join("---" for _ in cols) + "|")
    for r in rows:
        cells = []
        for key, _ in cols:
            v = r.get(key, "")
            cells.append(
                f"{v:.2f}x" if key.startswith("reference_over") else f"{v:.1f}" if isinstance(v, float) else str(v)
            )
        print("| " + " | ".join(cells) + " |")
    if args.json:
        print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
