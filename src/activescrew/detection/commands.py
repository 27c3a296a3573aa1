"""``activescrew train | eval | detect | export``: the detector's command line.

Heavy imports (torch, the model) happen inside the ``run_*`` functions so that ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

# CLI flag -> TrainConfig field, for the flags that map one to one
_TRAIN_FLAGS = {
    "data": "data", "val_data": "val_data", "format": "format", "skip_bad": "skip_bad", "model": "model",
    "weights": "weights", "out": "out", "epochs": "epochs", "batch": "batch_size", "img_size": "img_size",
    "lr_per_image": "lr_per_image", "box_loss": "box_loss", "radial": "radial", "device": "device",
    "precision": "precision", "workers": "workers", "seed": "seed", "no_aug_epochs": "no_aug_epochs",
    "warmup_epochs": "warmup_epochs", "multiscale_range": "multiscale_range", "eval_interval": "eval_interval",
    "threads": "threads", "channel_order": "channel_order", "val_fraction": "val_fraction",
}


def _clear_errors(command: str, *kinds: type[Exception]) -> Callable[[Callable[[argparse.Namespace], int]],
                                                                    Callable[[argparse.Namespace], int]]:
    """Turn bad input (a missing file, a bad annotation, and ``kinds``) into one line on stderr and exit
    status 2 instead of a traceback; the messages name the file."""
    def wrap(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        @functools.wraps(run)
        def checked(args: argparse.Namespace) -> int:
            from activescrew.detection.data.common import AnnotationError

            caught: tuple[type[Exception], ...] = (AnnotationError, FileNotFoundError, *kinds)
            try:
                return run(args)
            except caught as exc:
                print(f"activescrew {command}: error: {exc}", file=sys.stderr)
                return 2
        return checked
    return wrap


def configure_train(parser: argparse.ArgumentParser) -> None:
    from activescrew.detection.engine.config import TrainConfig

    d = TrainConfig()
    p = parser.add_argument
    p("--data", nargs="+", metavar="DIR",
      help="dataset folder (LabelImg VOC, YOLO with data.yaml, COCO annotations.json or Roboflow COCO); several "
           "folders are joined, each split on its own, with the first's class names")
    p("--val-data", nargs="+", metavar="DIR",
      help="separate validation folder, or several, joined (default: a seeded 9:1 split of --data)")
    p("--format", choices=["voc", "yolo", "coco"], help="dataset format (default: detected)")
    p("--skip-bad", action="store_true", default=None, help="skip unreadable images / unknown classes")
    p("--model", help=f"YOLOX variant (default {d.model})")
    p("--weights", help="start from an official .pth or our .safetensors checkpoint")
    p("--out", help=f"run folder (default {d.out})")
    p("--epochs", type=int, help=f"epochs (default {d.epochs}; with --resume: the new total)")
    p("--batch", type=int, help=f"total batch size (default {d.batch_size})")
    p("--img-size", type=int, help=f"square input size, px, multiple of 32 (default {d.img_size})")
    p("--lr-per-image", type=float, help=f"lr per image; lr = this * batch (default {d.lr_per_image:g})")
    p("--box-loss", choices=["iou", "giou", "diou", "ciou", "logpolar"], help=f"box loss (default {d.box_loss})")
    p("--radial", choices=["log", "linear"], help=f"LogPolar radius: log or linear (default {d.radial})")
    p("--resume", metavar="RUN", help="continue the run in folder RUN exactly where it stopped")
    p("--device", help="cpu, cuda, cuda:N or auto (default auto)")
    p("--precision", choices=["auto", "fp32", "bf16", "fp16"],
      help="default auto: bf16 on CPUs with bf16, fp16 on CUDA")
    p("--workers", type=int, help=f"data loader processes (default {d.workers})")
    p("--seed", type=int, help=f"seed of split, augmentation and init (default {d.seed})")
    p("--no-aug-epochs", type=int, help=f"final epochs without Mosaic/MixUp, L1 on (default {d.no_aug_epochs})")
    p("--warmup-epochs", type=int, help=f"lr warm-up epochs (default {d.warmup_epochs})")
    p("--multiscale-range", type=int, help=f"multi-scale +- range * 32 px, 0 = off (default {d.multiscale_range})")
    p("--eval-interval", type=int, help=f"epochs between evaluations (default {d.eval_interval})")
    p("--val-fraction", type=float, help=f"validation share of the split (default {d.val_fraction})")
    p("--threads", type=int, help="torch CPU threads (default: torch's)")
    p("--channel-order", choices=["rgb", "bgr"], help="input channel order (default rgb; bgr for official weights)")
    p("--no-ema", action="store_true", help="do not keep an EMA of the weights")
    p("--cpu-kernels", action="store_true",
      help="bf16 CPU training with our C kernels: faster steps, but paired runs evaluated worse (default off)")
    p("--no-progress", action="store_true", help="no progress bar")


@_clear_errors("train")
def run_train(args: argparse.Namespace) -> int:
    from activescrew.detection.engine.config import TrainConfig, data_value
    from activescrew.detection.engine.trainer import train

    given = {field: getattr(args, flag) for flag, field in _TRAIN_FLAGS.items() if getattr(args, flag) is not None}
    for key in ("data", "val_data"):  # as TrainConfig keeps them, so --resume compares like with like
        if given.get(key):
            given[key] = data_value(given[key])
    if args.no_ema:
        given["ema"] = False
    if args.cpu_kernels:
        given["cpu_kernels"] = True
    if args.resume:
        run = Path(args.resume)
        if not (run / "config.json").is_file():
            print(f"error: {run / 'config.json'} not found; --resume needs a run folder", file=sys.stderr)
            return 2
        cfg = TrainConfig.load(run / "config.json")
        changed = {k: v for k, v in given.items() if k not in ("epochs", "out", "workers", "threads", "device")
                   and getattr(cfg, k) != v}
        if changed:
            print(f"warning: --resume keeps the run's settings; ignoring {sorted(changed)}", file=sys.stderr)
        cfg = cfg.replace(**{k: v for k, v in given.items() if k in ("epochs", "workers", "threads", "device")})
        cfg = cfg.replace(out=str(run))
    else:
        if not given.get("data"):
            print("error: --data is required (or --resume RUN)", file=sys.stderr)
            return 2
        if given.get("weights", "").endswith((".pth", ".pt")) and "channel_order" not in given:
            given["channel_order"] = "bgr"  # the official COCO weights were trained on BGR input
        try:
            cfg = TrainConfig(**given)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    metrics = train(cfg, resume=args.resume, progress=not args.no_progress)
    if int(os.environ.get("RANK", "0")) != 0:
        return 0  # under torchrun only the first process reports
    if metrics:
        from activescrew.detection.evaluate import format_table

        print(format_table(metrics))
    print(f"run folder: {cfg.out}")
    return 0


def configure_eval(parser: argparse.ArgumentParser) -> None:
    p = parser.add_argument
    p("--data", required=True, nargs="+", metavar="DIR",
      help="dataset folder, or several (each split as `train` splits it, --split taken from each)")
    p("--weights", required=True, help="checkpoint (.safetensors/.json stem) or .onnx")
    p("--json", metavar="OUT", help="write the metrics (mAP, mAP50, mAP75 as fractions, per class) to OUT")
    p("--format", choices=["voc", "yolo", "coco"], help="dataset format (default: detected)")
    p("--split", choices=["val", "train", "all"], default="val",
      help="which images: the seeded validation split (default, as in training), train, or all")
    p("--seed", type=int, default=0, help="split seed used in training (default 0)")
    p("--val-fraction", type=float, default=0.1, help="validation share of the split (default 0.1)")
    p("--skip-bad", action="store_true", help="skip unreadable images / unknown classes")
    p("--conf", type=float, default=0.001, help="score threshold for mAP (default 0.001)")
    p("--nms", type=float, default=0.65, help="NMS IoU (default 0.65)")
    p("--operating-conf", type=float, default=0.5, help="score threshold for precision/recall (default 0.5)")
    p("--input-size", type=_input_side, default=None, metavar="PX",
      help="square network input, px, multiple of 32 (default: the checkpoint's training size)")
    p("--flip-tta", action="store_true",
      help="also detect in the mirrored image, one NMS over both (as `run`, `demo` and `experiment` do by default)")


def _input_side(text: str) -> int:
    """A square network input side, px: a positive multiple of 32."""
    try:
        side = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number of px, got {text!r}") from None
    if side <= 0 or side % 32:
        raise argparse.ArgumentTypeError(f"must be a positive multiple of 32 px, got {side}")
    return side


@_clear_errors("eval", ValueError)
def run_eval(args: argparse.Namespace) -> int:
    from activescrew.detection.data.dataset import load_datasets, read_rgb, samples_to_coco
    from activescrew.detection.detector import Detector
    from activescrew.detection.evaluate import coco_map, coco_predictions, format_table

    size = {} if args.input_size is None else {"input_size": (args.input_size, args.input_size)}
    det = Detector.from_checkpoint(args.weights, conf_threshold=args.conf, nms_iou=args.nms, flip_tta=args.flip_tta,
                                   **size)
    data, _ = load_datasets(args.data, args.format, args.skip_bad, class_names=det.class_names,
                            val_fraction=args.val_fraction, seed=args.seed)
    samples = {"val": data.val, "train": data.train, "all": data.train + data.val}[args.split]
    if not samples:
        raise ValueError(f"--data {' '.join(args.data)}: no images in its {args.split} split "
                         f"({len(data.train) + len(data.val)} in all; --split all evaluates every image)")
    preds: list[dict[str, Any]] = []
    for i, s in enumerate(samples, start=1):
        r = det.detect(read_rgb(s.image_path))
        preds.extend(coco_predictions(i, r.boxes_xyxy, r.scores, r.labels))
    metrics = coco_map(samples_to_coco(samples, data.class_names), preds, score_threshold=args.operating_conf)
    print(f"{len(samples)} images ({args.split} split of {', '.join(args.data)})")
    print(format_table(metrics))
    if args.json:
        out = {k: v for k, v in metrics.items() if k != "pr_curves"}
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


def configure_detect(parser: argparse.ArgumentParser) -> None:
    p = parser.add_argument
    p("--weights", required=True, help="checkpoint (.safetensors/.json stem) or .onnx")
    p("images", nargs="+", help="image files")
    p("--out", required=True, help="folder for the annotated images")
    p("--json", action="store_true", help="also write detections.json (boxes xyxy px, scores, classes)")
    p("--conf", type=float, default=0.25, help="score threshold (default 0.25)")
    p("--nms", type=float, default=0.45, help="NMS IoU (default 0.45)")
    p("--flip-tta", action="store_true", help="also detect in the mirrored image, one NMS over both")


@_clear_errors("detect", ValueError)
def run_detect(args: argparse.Namespace) -> int:
    import cv2

    from activescrew.detection.data.dataset import read_rgb
    from activescrew.detection.detector import Detector

    det = Detector.from_checkpoint(args.weights, conf_threshold=args.conf, nms_iou=args.nms, flip_tta=args.flip_tta)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for name in args.images:
        path = Path(name)
        rgb = read_rgb(path)
        r = det.detect(rgb)
        canvas = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        for b, sc, cname, lab in zip(r.boxes_xyxy, r.scores, r.class_names, r.labels, strict=True):
            colour = [(0, 200, 255), (255, 120, 0), (0, 255, 0), (255, 0, 255)][int(lab) % 4]
            x1, y1, x2, y2 = (round(float(v)) for v in b)
            cv2.rectangle(canvas, (x1, y1), (x2 - 1, y2 - 1), colour, 2)
            cv2.putText(canvas, f"{cname} {sc:.2f}", (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
        cv2.imwrite(str(out / (path.stem + ".png")), canvas)
        records.append({"image": str(path), "boxes_xyxy": r.boxes_xyxy.tolist(), "scores": r.scores.tolist(),
                        "labels": r.labels.tolist(), "class_names": r.class_names})
        print(f"{path}: {len(r)} detections")
    if args.json:
        (out / "detections.json").write_text(json.dumps(records, indent=2) + "\n")
    return 0


def configure_export(parser: argparse.ArgumentParser) -> None:
    from activescrew.detection.quantize import QuantizeConfig

    q = QuantizeConfig()
    p = parser.add_argument
    p("--weights", required=True, help="our checkpoint (.safetensors/.json stem)")
    p("--onnx", required=True, help="output .onnx file")
    p("--img-size", type=int, help="square input size, px (default: the checkpoint's)")
    p("--opset", type=int, default=18, help="ONNX opset (default 18)")
    p("--int8", action="store_true",
      help="write an int8 model (ONNX Runtime static quantisation, calibrated on --calib); needs --calib")
    p("--calib", metavar="DATA", help="dataset folder whose training images calibrate the int8 scales")
    p("--calib-images", type=int, default=q.max_calibration_images,
      help=f"calibration images used at most (default {q.max_calibration_images})")
    p("--calib-method", choices=["minmax", "percentile", "entropy"], default=q.calibration_method,
      help=f"activation range calibration (default {q.calibration_method}; the others take minutes)")
    p("--float-modules", nargs="*", default=list(q.float_modules), metavar="MODULE",
      help="modules kept in float32 in the int8 model (default: " + " ".join(q.float_modules) + ")")
    p("--check-images", type=int, default=32,
      help="held-out images of --calib on which int8 and float32 detections are compared (default 32)")
    p("--min-agreement", type=float, default=0.9,
      help="warn when fewer of the float32 detections are found again in int8 (default 0.9)")


@_clear_errors("export", ValueError)
def run_export(args: argparse.Namespace) -> int:
    import tempfile

    from activescrew.detection.export import export_onnx

    size = (args.img_size, args.img_size) if args.img_size else None
    if not args.int8:
        if args.calib:
            raise SystemExit("--calib is only used with --int8")
        path = export_onnx(args.weights, args.onnx, input_size=size, opset=args.opset)
        print(f"wrote {path}")
        return 0
    from activescrew.detection.quantize import (
        QuantizeConfig,
        calibration_images_from_dataset,
        compare_detections,
        quantize_onnx,
    )

    if not args.calib:
        raise SystemExit("--int8 needs --calib DATA: a dataset folder with images like the deployment's")
    cfg = QuantizeConfig(calibration_method=args.calib_method, float_modules=tuple(args.float_modules),
                         max_calibration_images=args.calib_images)
    images = calibration_images_from_dataset(args.calib, args.calib_images)
    with tempfile.TemporaryDirectory(prefix="activescrew-export-") as tmp:
        fp32 = export_onnx(args.weights, Path(tmp) / "fp32.onnx", input_size=size, opset=args.opset)
        path = quantize_onnx(fp32, args.onnx, images, cfg)
        print(f"wrote {path} (int8, calibrated on {len(images)} images of {args.calib})")
        try:
            held_out = calibration_images_from_dataset(args.calib, args.check_images, split="val")
        except ValueError as err:
            print(f"int8 not checked against float32: {err}", file=sys.stderr)
            return 0
        agree = compare_detections(fp32, path, held_out)
    print(f"int8 against float32 on {agree.images} held-out images: {agree.found_again:.0%} of the "
          f"{agree.float_detections} float32 detections (score >= {agree.score_threshold}) found again at IoU >= "
          f"{agree.match_iou}, {agree.extra:.0%} of the int8 detections extra")
    if agree.found_again < args.min_agreement:
        print(f"warning: below {args.min_agreement:.0%}; this model loses accuracy in int8. Keep more of it in "
              "float32 (--float-modules, e.g. add 'head'), or use the float32 export", file=sys.stderr)
    return 0


def configure_train_refiner(parser: argparse.ArgumentParser) -> None:
    from activescrew.detection.refiner_config import RefinerTrainConfig

    _add_crop_training_options(parser, RefinerTrainConfig(data=("unused",)), "refined")


def _add_crop_training_options(parser: argparse.ArgumentParser, d: Any, verb: str) -> None:
    """The options `train-refiner` and `train-verifier` share; ``d`` is the default training config."""
    parser.add_argument("--data", nargs="+", help="simulator-format RGB-D dataset folder(s) (activescrew sim dataset)")
    parser.add_argument("--val", nargs="*", default=[], help="held-out folder(s); default: a seeded 10 %% of --data")
    parser.add_argument("--weights", help=f"detector whose boxes are {verb} (default: the shipped model)")
    parser.add_argument("--out", default=d.out, help=f"run folder ({d.out})")
    parser.add_argument("--epochs", type=int, default=None,
                        help=f"epochs ({d.epochs}; with --resume: continue to this many)")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help=f"samples per step ({d.batch_size})")
    parser.add_argument("--lr", type=float, default=d.lr, help=f"AdamW peak learning rate ({d.lr})")
    parser.add_argument("--detect-conf", type=float, default=d.detect_conf,
                        help=f"detector boxes scoring at least this become samples ({d.detect_conf})")
    parser.add_argument("--seed", type=int, default=d.seed, help=f"shuffling, flips and split seed ({d.seed})")
    parser.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--resume", metavar="RUN", help="continue the run in this folder (its config.json)")


def _crop_training_config(args: argparse.Namespace, cls: Any, command: str, **extra: Any) -> Any:
    """The training config of `train-refiner` / `train-verifier` (``cls``) from the options, or the
    resumed run's own with a new epoch count and thread count."""
    if args.resume:
        cfg_path = Path(args.resume) / "config.json"
        if not cfg_path.is_file():
            raise SystemExit(f"--resume {args.resume}: {cfg_path} not found")
        cfg = cls.from_json(cfg_path.read_text())
        if args.epochs is not None:
            cfg = replace(cfg, epochs=args.epochs)
        return replace(cfg, threads=args.threads) if args.threads else cfg
    if not args.data:
        raise SystemExit(f"{command}: give --data FOLDER [FOLDER ...] (or --resume RUN)")
    return cls(
        data=tuple(args.data),
        val_data=tuple(args.val),
        weights=args.weights,
        out=args.out,
        epochs=args.epochs or cls(data=("unused",)).epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        detect_conf=args.detect_conf,
        seed=args.seed,
        threads=args.threads,
        **extra,
    )


def run_train_refiner(args: argparse.Namespace) -> int:
    from activescrew.detection.refiner_config import RefinerTrainConfig
    from activescrew.detection.refiner_train import train_refiner

    cfg = _crop_training_config(args, RefinerTrainConfig, "train-refiner")
    try:
        metrics = train_refiner(cfg, resume=args.resume)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"train-refiner: {exc}") from None
    run = Path(args.resume or cfg.out)
    print(f"box refiner: {run / 'best.safetensors'} (last epoch: {json.dumps(metrics)})")
    return 0


def configure_train_verifier(parser: argparse.ArgumentParser) -> None:
    from activescrew.detection.verifier_config import VerifierTrainConfig

    d = VerifierTrainConfig(data=("unused",))
    _add_crop_training_options(parser, d, "checked")
    parser.add_argument("--init", metavar="VERIFIER",
                        help="fine-tune this verifier checkpoint (e.g. the shipped one, "
                        "src/activescrew/models/verifier_sim) instead of starting from random weights; "
                        "its input layout and classes are kept")
    parser.add_argument("--tile-zoom", type=float, default=d.tile_zoom,
                        help="> 1: also the boxes that tiles zoomed this much add, as in the map's tiled views "
                        f"(1.75 there); {d.tile_zoom:g} = the whole frame only")


def _verifier_layout(args: argparse.Namespace) -> Any:
    """The new verifier's VerifierConfig: the --init checkpoint's, or one for the detector's classes."""
    from activescrew.detection.verifier_config import VerifierConfig

    classes = _detector_classes(args.weights)
    if args.init is None:
        return VerifierConfig(class_names=classes)
    from activescrew.detection.verifier import load_verifier

    layout = load_verifier(args.init)[0].config
    if list(layout.class_names) != list(classes):
        raise ValueError(
            f"--init {args.init} checks the classes {list(layout.class_names)}, the detector gives {list(classes)}"
        )
    return layout


def run_train_verifier(args: argparse.Namespace) -> int:
    from activescrew.detection.verifier_config import VerifierTrainConfig
    from activescrew.detection.verifier_train import train_verifier

    try:
        extra = {} if args.resume else {
            "verifier": _verifier_layout(args), "tile_zoom": args.tile_zoom, "init": args.init,
        }
        cfg = _crop_training_config(args, VerifierTrainConfig, "train-verifier", **extra)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"train-verifier: {exc}") from None
    try:
        metrics = train_verifier(cfg, resume=args.resume)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"train-verifier: {exc}") from None
    run = Path(args.resume or cfg.out)
    print(f"detection verifier: {run / 'best.safetensors'} (last epoch: {json.dumps(metrics)})")
    return 0


def _detector_classes(weights: str | None) -> tuple[str, ...]:
    """The class names of a detector checkpoint (default: the shipped model), from its JSON sidecar."""
    from activescrew.detection.checkpoint import checkpoint_file, read_sidecar
    from activescrew.models import DEFAULT_WEIGHTS

    path = Path(weights) if weights else DEFAULT_WEIGHTS
    if path.suffix == ".onnx":
        raise ValueError(f"--weights {path}: give the detector's .safetensors checkpoint, not an ONNX export")
    meta = read_sidecar(checkpoint_file(path, ".json"), "detector checkpoint")
    names = meta.get("class_names")
    if not isinstance(names, list) or not names:
        raise ValueError(f"{checkpoint_file(path, '.json')}: no class_names")
    return tuple(str(n) for n in names)
