"""Accuracy of int8 models: float32 ONNX vs ``quantize_onnx`` variants on a held-out split.

The checkpoint is exported to float32 ONNX and quantised with each ``--variants`` entry (calibrated on
``--calib-images`` images of the calibration dataset's training split), then COCO mAP on the evaluation
split and the share of float32 detections the int8 model finds again (``compare_detections``), plus the
mean network + post-processing time per image (ONNX Runtime, ``--threads``).

    python benchmarks/quantization.py --weights runs/reconcycle-ft640-90/best \
        --calib ../shared/data/screws-reconcycle --data ../shared/data/screws-reconcycle --split val \
        --variants default,default+head,none [--json OUT]

Variants: ``default`` (QuantizeConfig's float modules), ``default+head`` (also the whole head in float32),
``none`` (every conv but the prediction convs in int8).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", required=True, help="our checkpoint")
    parser.add_argument("--calib", required=True, help="dataset whose training split calibrates")
    parser.add_argument("--data", required=True, help="dataset to evaluate on")
    parser.add_argument("--split", choices=["val", "train", "all"], default="val")
    parser.add_argument("--variants", default="default,default+head,none",
                        help="comma-separated: default, default+head, none (all three)")
    parser.add_argument("--calib-images", type=int, default=64, help="calibration images (64)")
    parser.add_argument("--threads", type=int, default=1, help="ONNX Runtime intra-op threads (1)")
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args(argv)
    known = ("default", "default+head", "none")
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in known]
    if unknown or not names:
        parser.error(f"--variants: unknown variant(s) {unknown}; choose from {', '.join(known)}")
    if args.calib_images < 1:
        parser.error(f"--calib-images must be >= 1, got {args.calib_images}")
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")

    from activescrew.detection.data.common import AnnotationError
    from activescrew.detection.data.dataset import load_dataset, read_rgb, samples_to_coco
    from activescrew.detection.detector import Detector
    from activescrew.detection.evaluate import coco_map, coco_predictions
    from activescrew.detection.export import export_onnx
    from activescrew.detection.quantize import (
        QuantizeConfig,
        calibration_images_from_dataset,
        compare_detections,
        quantize_onnx,
    )

    default = QuantizeConfig().float_modules
    variants = {"default": default, "default+head": (*default, "head"), "none": ()}
    try:
        data = load_dataset(args.data, None, False, seed=0)
        samples = {"val": data.val, "train": data.train, "all": data.train + data.val}[args.split]
        if not samples:
            raise ValueError(f"--data {args.data}: no images in its {args.split} split")
        gt = samples_to_coco(samples, data.class_names)
        images = [read_rgb(s.image_path) for s in samples]
        calib = calibration_images_from_dataset(args.calib, args.calib_images)
    except (AnnotationError, FileNotFoundError, ValueError) as exc:
        parser.error(str(exc))
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        try:
            fp32 = export_onnx(args.weights, Path(tmp) / "fp32.onnx")
        except (FileNotFoundError, ValueError) as exc:
            parser.error(f"--weights {args.weights}: {exc}")
        files: dict[str, Path] = {"float32": fp32}
        for name in names:
            t0 = time.perf_counter()
            files[name] = quantize_onnx(fp32, Path(tmp) / f"{name}.onnx", calib,
                                        QuantizeConfig(float_modules=variants[name]))
            print(f"quantised {name} in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        for name, path in files.items():
            det = Detector.from_checkpoint(path, conf_threshold=0.001, nms_iou=0.65, num_threads=args.threads)
            preds = []
            t0 = time.perf_counter()
            for i, rgb in enumerate(images, start=1):
                r = det.detect(rgb)
                preds.extend(coco_predictions(i, r.boxes_xyxy, r.scores, r.labels))
            ms = (time.perf_counter() - t0) / len(images) * 1e3
            m = coco_map(gt, preds, score_threshold=0.5)
            row: dict[str, Any] = {"variant": name, "mAP50": m["mAP50"], "mAP75": m["mAP75"], "mAP": m["mAP"],
                                   "ms_per_image": ms}
            if name != "float32":
                agree = compare_detections(fp32, path, images)
                row["found_again"], row["extra"] = agree.found_again, agree.extra
            rows.append(row)
            print(f"evaluated {name}", file=sys.stderr, flush=True)
    print(f"\n{args.weights} on {len(images)} images ({args.split} split of {args.data}); "
          f"calibrated on {len(calib)} training images of {args.calib}; {args.threads} thread(s)\n")
    print("| model | mAP50 (%) | mAP75 (%) | mAP50:95 (%) | float32 detections found again (IoU 0.75) | ms per image |")
    print("|---|---:|---:|---:|---:|---:|")
    for result in rows:
        again = f"{result['found_again']:.0%}" if "found_again" in result else "-"
        print(f"| {result['variant']} | {result['mAP50'] * 100:.2f} | {result['mAP75'] * 100:.2f} "
              f"| {result['mAP'] * 100:.2f} | {again} | {result['ms_per_image']:.0f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
