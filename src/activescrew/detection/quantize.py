"""Post-training int8 quantisation of an exported YOLOX (ONNX Runtime static quantisation, QDQ format).

The convolutions run in int8 (weights per output channel, activations per tensor, scales calibrated
on letterboxed images like the ones the detector will see). The head's 1x1 prediction convs and the
decode after them (the sigmoids, exponentials and grid offsets that turn the head's outputs into pixel
boxes) stay in float32: 8 bits over a 0..640 px coordinate range would be a 2.5 px step, and those
convs are a tiny share of the work. ``QuantizeConfig.float_modules``
keeps chosen modules in float32 too: by default the stem and the first stage, which see the image at
full resolution and lost the most accuracy in int8.
"""

from __future__ import annotations

import ast
import itertools
import json
import os
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

CalibrationMethod = Literal["minmax", "percentile", "entropy"]


@dataclass(frozen=True)
class QuantizeConfig:
    """How ``quantize_onnx`` quantises; every field is recorded in the output file's metadata."""

    calibration_method: CalibrationMethod = "minmax"  # activation range: min/max, 99.999th percentile, or entropy
    per_channel: bool = True  # one weight scale per conv output channel (per tensor when False)
    # Modules (dotted paths in the torch model, prefixes) left in float32. The stem and the first stage
    # see the full-resolution image and lost the most accuracy in int8 (docs/detector.md, int8 section).
    float_modules: tuple[str, ...] = ("backbone.backbone.stem", "backbone.backbone.dark2")
    max_calibration_images: int = 64  # calibration images used at most (more: slower, rarely better)


def decode_tail_nodes(graph: Any) -> list[str]:
    """Names of the head's prediction convs and the decode after them: the nodes from which no Conv can be
    reached (a prediction conv feeds no other conv)."""
    consumers: dict[str, list[Any]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    reaches_conv: dict[int, bool] = {}
    for node in reversed(graph.node):  # ONNX graphs list nodes in topological order
        after = [nxt for out in node.output for nxt in consumers.get(out, [])]
        reaches_conv[id(node)] = any(nxt.op_type == "Conv" or reaches_conv[id(nxt)] for nxt in after)
    return [n.name for n in graph.node if not reaches_conv[id(n)]]


def _matched_modules(node: Any, prefixes: tuple[str, ...]) -> set[str]:
    """The prefixes naming a module the exporter recorded ``node`` as part of (module paths, dotted)."""
    for entry in node.metadata_props:
        if entry.key == "pkg.torch.onnx.name_scopes":
            scopes = ast.literal_eval(entry.value)  # a list of strings, written by the exporter
            return {p for p in prefixes if any(s == p or s.startswith(p + ".") for s in scopes)}
    return set()


class _LetterboxReader:
    """ONNX Runtime calibration reader: one letterboxed image per call, in the model's input layout."""

    def __init__(self, images: Iterator[np.ndarray], input_name: str, input_size: tuple[int, int],
                 channel_order: Any) -> None:
        self.images, self.input_name = images, input_name
        self.input_size, self.channel_order = input_size, channel_order
        self.count = 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        from activescrew.detection.postprocess import letterbox

        rgb = next(self.images, None)
        if rgb is None:
            return None
        tensor, _, _ = letterbox(rgb, self.input_size, self.channel_order)
        self.count += 1
        return {self.input_name: tensor.numpy()[None]}  # [1, 3, H, W] float32

    def rewind(self) -> None:  # part of ONNX Runtime's reader interface; calibration reads once
        pass


def quantize_onnx(
    fp32_onnx: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    calibration_images: Iterable[np.ndarray],
    config: QuantizeConfig | None = None,
) -> Path:
    """Write an int8 copy of ``fp32_onnx`` (a file from ``export_onnx``) to ``out_path``, atomically.

    ``calibration_images`` are H x W x 3 uint8 RGB images like the deployment's (a few dozen from the
    training or validation set); they are letterboxed to the model's input size. The activescrew
    metadata is kept, with the quantisation settings added, so ``Detector.from_checkpoint(out_path)``
    runs the result. Raises ValueError naming the file when it has no activescrew metadata, or when no
    calibration image was given.
    """
    import onnx
    from onnxruntime import quantization as q
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from activescrew.detection.export import ONNX_META_KEY, read_onnx_meta, save_onnx_atomically

    cfg = config or QuantizeConfig()
    methods = {"minmax": q.CalibrationMethod.MinMax, "percentile": q.CalibrationMethod.Percentile,
               "entropy": q.CalibrationMethod.Entropy}
    if cfg.calibration_method not in methods:
        raise ValueError(f"calibration_method must be minmax, percentile or entropy, got {cfg.calibration_method!r}")
    if cfg.max_calibration_images < 1:
        raise ValueError(f"max_calibration_images must be >= 1, got {cfg.max_calibration_images}")
    src = Path(fp32_onnx)
    if not src.is_file():
        raise FileNotFoundError(f"ONNX model {src} not found")
    meta = read_onnx_meta(src)
    if "input_size" not in meta:
        raise ValueError(f"{src}: no activescrew metadata (input size, channel order); export it with export_onnx")
    if "quantization" in meta:
        raise ValueError(f"{src}: already quantised ({meta['quantization']}); quantise the float32 export")
    input_size = (int(meta["input_size"][0]), int(meta["input_size"][1]))
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    images = iter(calibration_images)
    first = next(images, None)
    if first is None:
        raise ValueError(f"quantising {src}: no calibration images were given")
    limited = (img for _, img in zip(range(cfg.max_calibration_images), itertools.chain([first], images),
                                     strict=False))
    with tempfile.TemporaryDirectory(prefix="activescrew-quant-") as tmp_dir:
        prepared = Path(tmp_dir) / "prepared.onnx"
        # Symbolic shape inference cannot follow the exporter's dynamic batch through every op; ONNX's own
        # shape inference is what the quantiser needs. ONNX Runtime's graph optimisations are skipped here
        # (the session applies them when it loads the result) because they rename nodes and drop the module
        # scopes ``float_modules`` is matched against.
        quant_pre_process(str(src), str(prepared), skip_symbolic_shape=True, skip_optimization=True)
        model = onnx.load(str(prepared))
        exclude = decode_tail_nodes(model.graph)
        used: set[str] = set()
        for node in model.graph.node:
            matched = _matched_modules(node, cfg.float_modules)
            if matched:
                exclude.append(node.name)
                used |= matched
        for prefix in cfg.float_modules:
            if prefix not in used:
                raise ValueError(f"float_modules: {prefix!r} names no module of {src} (e.g. 'head', "
                                 "'backbone.backbone.dark3', 'backbone.C3_p4')")
        reader = _LetterboxReader(limited, model.graph.input[0].name, input_size, meta.get("channel_order", "rgb"))
        staged = Path(tmp_dir) / "int8.onnx"
        q.quantize_static(
            str(prepared), str(staged), reader, quant_format=q.QuantFormat.QDQ, per_channel=cfg.per_channel,
            activation_type=q.QuantType.QUInt8, weight_type=q.QuantType.QInt8, nodes_to_exclude=exclude,
            calibrate_method=methods[cfg.calibration_method],
        )
        proto = onnx.load(str(staged))
        info = dict(meta)
        info["quantization"] = asdict(cfg) | {"calibration_images": reader.count, "format": "QDQ uint8/int8",
                                              "float32_nodes": len(exclude)}
        for entry in proto.metadata_props:
            if entry.key == ONNX_META_KEY:
                entry.value = json.dumps(info, sort_keys=True)
    return save_onnx_atomically(proto, out)


def calibration_images_from_dataset(root: str | os.PathLike[str], limit: int, seed: int = 0,
                                    format: Any = None, split: Literal["train", "val"] = "train") -> list[np.ndarray]:
    """Up to ``limit`` RGB images picked at random (seeded) from one split of a dataset folder (any
    format ``load_dataset`` reads): the training split calibrates, the held-out one checks the result."""
    from activescrew.detection.data.dataset import load_dataset, read_rgb

    if limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    data = load_dataset(Path(root), format, skip_bad=True, seed=seed)
    samples = data.train if split == "train" else data.val
    if not samples:
        raise ValueError(f"dataset folder {root}: no images in its {split} split")
    rng = np.random.default_rng(seed)
    picked = sorted(rng.choice(len(samples), size=min(limit, len(samples)), replace=False).tolist())
    return [read_rgb(samples[i].image_path) for i in picked]


@dataclass(frozen=True)
class Agreement:
    """How the int8 model's detections compare with the float32 model's on the same images."""

    images: int  # images compared
    float_detections: int  # float32 detections at or above the score threshold
    found_again: float  # share of them the int8 model also returns (same class, IoU >= the match IoU)
    extra: float  # share of the int8 detections with no float32 counterpart
    match_iou: float  # the IoU a pair needs
    score_threshold: float  # detections scoring below this were not compared


def compare_detections(
    float_model: str | os.PathLike[str],
    int8_model: str | os.PathLike[str],
    images: Iterable[np.ndarray],
    score_threshold: float = 0.25,
    match_iou: float = 0.75,
) -> Agreement:
    """Run both ONNX files on ``images`` (H x W x 3 uint8 RGB) and match their detections one to one
    (greedy by score, same class, IoU >= ``match_iou``; 0.75 because mAP75 is the paper's key metric)."""
    import torch
    from torchvision.ops import box_iou

    from activescrew.detection.detector import Detector

    dets = [Detector.from_checkpoint(p, conf_threshold=score_threshold) for p in (float_model, int8_model)]
    n_images = n_float = n_int8 = matched = 0
    for rgb in images:
        ref, test = (d.detect(rgb) for d in dets)
        n_images += 1
        n_float, n_int8 = n_float + len(ref), n_int8 + len(test)
        if len(ref) == 0 or len(test) == 0:
            continue
        iou = box_iou(torch.from_numpy(ref.boxes_xyxy), torch.from_numpy(test.boxes_xyxy))  # [R, T]
        iou[torch.from_numpy(ref.labels)[:, None] != torch.from_numpy(test.labels)[None, :]] = 0.0
        taken = torch.zeros(len(test), dtype=torch.bool)
        for r in range(len(ref)):  # ref is sorted by score, highest first
            row = iou[r].masked_fill(taken, 0.0)
            best = int(row.argmax())
            if float(row[best]) >= match_iou:
                taken[best] = True
                matched += 1
    if n_images == 0:
        raise ValueError("compare_detections: no images given")
    return Agreement(images=n_images, float_detections=n_float, found_again=matched / max(n_float, 1),
                     extra=(n_int8 - matched) / max(n_int8, 1), match_iou=match_iou,
                     score_threshold=score_threshold)
