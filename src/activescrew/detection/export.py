"""ONNX export of a YOLOX with decoded outputs (the eval-mode ``[B, A, 5 + C]`` tensor)."""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from activescrew.detection.checkpoint import load_checkpoint
from activescrew.detection.models import YOLOX

ONNX_META_KEY = "activescrew"  # metadata_props entry holding the checkpoint's JSON metadata
INPUT_NAME = "images"  # [batch, 3, H, W] float32 pixel values 0..255 in the metadata's channel_order
OUTPUT_NAME = "outputs"  # [batch, A, 5 + C] float32: cx, cy, w, h (input px), objectness, class scores
DEFAULT_OPSET = 18


def export_onnx(
    model_or_checkpoint: nn.Module | str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    input_size: Sequence[int] | None = None,
    opset: int = DEFAULT_OPSET,
    dynamic_batch: bool = True,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Export to ONNX (torch.export-based exporter), written atomically; returns the output path.

    ``input_size`` is (height, width) px, multiples of 32; by default the checkpoint's ``input_size`` or
    416 x 416. The checkpoint metadata (class names, channel order, input size) is embedded in the file's
    metadata so that ``Detector.from_checkpoint(out_path)`` needs nothing else.
    """
    import onnx

    info: dict[str, Any]
    if isinstance(model_or_checkpoint, nn.Module):
        model = model_or_checkpoint
        info = dict(meta or {})
    else:
        model, info = load_checkpoint(model_or_checkpoint)
        info.update(meta or {})
    net = getattr(model, "module", model)
    if not isinstance(net, YOLOX):
        raise TypeError(f"expected a YOLOX model or a checkpoint path, got {type(model).__name__}")
    size = tuple(int(v) for v in (input_size or info.get("input_size") or (416, 416)))
    if len(size) != 2 or size[0] % 32 or size[1] % 32 or min(size) <= 0:
        raise ValueError(f"input_size must be (height, width), positive multiples of 32, got {size}")
    if opset < 17:
        raise ValueError(f"opset must be >= 17, got {opset}")
    net = copy.deepcopy(net).float().cpu().eval()
    info.update(model=net.name, num_classes=net.num_classes, input_size=list(size))
    info.setdefault("class_names", [f"class_{i}" for i in range(net.num_classes)])
    info.setdefault("channel_order", "rgb")

    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    dummy = torch.zeros(2 if dynamic_batch else 1, 3, *size)
    shapes = {"images": {0: torch.export.Dim("batch", min=1, max=1024)}} if dynamic_batch else None
    try:
        with torch.no_grad():
            torch.onnx.export(
                net,
                (dummy,),
                str(tmp),
                input_names=[INPUT_NAME],
                output_names=[OUTPUT_NAME],
                opset_version=opset,
                dynamo=True,
                dynamic_shapes=shapes,
                external_data=False,
                verbose=False,
            )
        proto = onnx.load(str(tmp))
        del proto.metadata_props[:]
        entry = proto.metadata_props.add()
        entry.key, entry.value = ONNX_META_KEY, json.dumps(info, sort_keys=True)
        onnx.checker.check_model(proto)
    finally:
        if tmp.exists():
            tmp.unlink()
    return save_onnx_atomically(proto, out)


def save_onnx_atomically(proto: Any, out_path: str | os.PathLike[str]) -> Path:
    """Write an ONNX ModelProto to ``out_path`` through a temporary file beside it (no partial file)."""
    import onnx

    out = Path(out_path)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        onnx.save(proto, str(tmp))
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def read_onnx_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The metadata ``export_onnx`` embedded (empty dict for other ONNX files); ValueError naming the file
    when it is not an ONNX model or its metadata is not a JSON object."""
    import onnx
    from google.protobuf.message import DecodeError

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except (DecodeError, OSError) as exc:
        raise ValueError(f"{path}: not a readable ONNX model: {exc}") from exc
    for entry in proto.metadata_props:
        if entry.key == ONNX_META_KEY:
            try:
                meta = json.loads(entry.value)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}: invalid {ONNX_META_KEY!r} metadata: {exc}") from exc
            if not isinstance(meta, dict):
                raise ValueError(f"{path}: {ONNX_META_KEY!r} metadata is not a JSON object")
            return meta
    return {}
