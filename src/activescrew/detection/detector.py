"""``Detector``: letterbox -> YOLOX (PyTorch or ONNX Runtime) -> score filter + NMS -> original pixels."""

from __future__ import annotations

import os
from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from torch import nn

from activescrew.detection.models import YOLOX, fused_for_inference
from activescrew.detection.postprocess import ChannelOrder, boxes_to_original, letterbox, postprocess

if TYPE_CHECKING:
    from activescrew.detection.tiled import TiledDetector

Precision = Literal["fp32", "bf16"]


@dataclass(frozen=True)
class DetectionResult:
    """Detections in one image, original-image pixels (edge coordinates, CONVENTIONS.md)."""

    boxes_xyxy: np.ndarray  # [K, 4] float32, x1 y1 x2 y2, px
    scores: np.ndarray  # [K] float32, objectness * class score, sorted decreasing
    labels: np.ndarray  # [K] int64 class indices
    class_names: list[str]  # [K] name of each detection's class

    def __len__(self) -> int:
        return int(self.labels.shape[0])


class OnnxModel:
    """An exported YOLOX run with ONNX Runtime on the CPU; called like the eval-mode torch model."""

    def __init__(self, path: str | os.PathLike[str], num_threads: int | None = None,
                 allow_spinning: bool = True) -> None:
        """``num_threads``: intra-op threads (None: ONNX Runtime's default). ``allow_spinning=False`` makes
        those threads sleep as soon as a call ends instead of spinning for the next one (ONNX Runtime's
        default), which would take the cores from whatever runs next on them."""
        import onnxruntime as ort

        options = ort.SessionOptions()
        if num_threads is not None:
            options.intra_op_num_threads = num_threads
        if not allow_spinning:
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.path = Path(path)
        self.allow_spinning = allow_spinning
        self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name
        batch = self.session.get_inputs()[0].shape[0]
        self.fixed_batch = batch if isinstance(batch, int) else None  # export_onnx(dynamic_batch=False): 1

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        array = images.detach().to("cpu", torch.float32).contiguous().numpy()
        step = self.fixed_batch or len(array)
        if step == len(array) or len(array) % step:
            return torch.from_numpy(self.session.run(None, {self.input_name: array})[0])
        return torch.cat([torch.from_numpy(self.session.run(None, {self.input_name: array[i : i + step]})[0])
                          for i in range(0, len(array), step)])


class Detector:
    """Screw/nut detector for H x W x 3 uint8 RGB images.

    ``input_size`` is the network input (height, width) px; ``conf_threshold`` the minimum
    objectness * class score (0.25, an operating point; use ~0.001 for mAP evaluation); ``nms_iou`` the NMS
    IoU (0.45); ``channel_order`` the order the weights expect ("rgb" for our trainings, "bgr" for the
    official COCO weights); ``precision="bf16"`` runs the torch model under CPU bf16 autocast, and
    ``channels_last`` uses the NHWC memory format, ``fuse`` folds BatchNorm into the convs of a private
    copy (the three only for torch models). ``flip_tta`` also runs the mirrored image and keeps the
    union of both passes' boxes through the same NMS (test-time augmentation; about twice the network time).
    """

    def __init__(
        self,
        model: nn.Module | OnnxModel,
        class_names: Sequence[str],
        input_size: Sequence[int] = (416, 416),
        conf_threshold: float = 0.25,
        nms_iou: float = 0.45,
        device: str | torch.device = "cpu",
        channel_order: ChannelOrder = "rgb",
        precision: Precision = "fp32",
        channels_last: bool = False,
        class_agnostic: bool = False,
        max_detections: int = 300,
        fuse: bool = True,
        flip_tta: bool = False,
    ) -> None:
        if len(input_size) != 2 or input_size[0] % 32 or input_size[1] % 32:
            raise ValueError(f"input_size must be (height, width), multiples of 32, got {tuple(input_size)}")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
        if channel_order not in ("rgb", "bgr"):
            raise ValueError(f"channel_order must be 'rgb' or 'bgr', got {channel_order!r}")
        self.device = torch.device(device)
        self.class_names = list(class_names)
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.conf_threshold = float(conf_threshold)
        self.nms_iou = float(nms_iou)
        self.channel_order: ChannelOrder = channel_order
        self.precision: Precision = precision
        self.channels_last = channels_last
        self.class_agnostic = class_agnostic
        self.max_detections = max_detections
        self.flip_tta = flip_tta
        if isinstance(model, nn.Module):
            if fuse and isinstance(model, YOLOX):
                model = fused_for_inference(model)
            model = model.to(self.device).eval()
            if channels_last:
                model = model.to(memory_format=torch.channels_last)
            num_classes = getattr(getattr(model, "head", None), "num_classes", None)
            if num_classes is not None and num_classes != len(self.class_names):
                raise ValueError(
                    f"model predicts {num_classes} classes but {len(self.class_names)} names given"
                )
        self.model = model

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike[str], **overrides: Any) -> Detector:
        """From our checkpoint (stem, ``.safetensors`` or ``.json``) or an ``.onnx`` from ``export_onnx``.

        ``overrides`` go to the constructor (e.g. ``conf_threshold``, ``device``, ``precision``); for an
        ``.onnx`` also ``num_threads`` and ``allow_spinning`` (default False: ONNX Runtime's threads sleep
        after each call, so they leave the cores to the rendering, plane fits and arm control between
        detections, as the map's loop needs; True spins as ONNX Runtime's own default does).
        """
        p = Path(path)
        model: nn.Module | OnnxModel
        if p.suffix == ".onnx":
            from activescrew.detection.export import read_onnx_meta

            if not p.is_file():
                raise FileNotFoundError(f"ONNX model {p} not found")
            meta = read_onnx_meta(p)
            model = OnnxModel(p, num_threads=overrides.pop("num_threads", None),
                              allow_spinning=overrides.pop("allow_spinning", False))
            if "class_names" not in meta:
                raise ValueError(f"{p}: no activescrew metadata (class names); export it with export_onnx")
        else:
            from activescrew.detection.checkpoint import checkpoint_file, load_checkpoint

            model, meta = load_checkpoint(p, device=overrides.get("device", "cpu"))
            p = checkpoint_file(p, ".json")  # the file that holds the class names
            meta["num_classes"] = model.num_classes
        names, num = meta["class_names"], meta.get("num_classes")
        if not isinstance(names, list) or (num is not None and len(names) != num):
            count = f"{len(names)} names" if isinstance(names, list) else repr(names)
            raise ValueError(f"{p}: class_names has {count} but the model predicts {num} classes")
        kwargs: dict[str, Any] = {
            "input_size": tuple(meta.get("input_size") or (416, 416)),
            "channel_order": meta.get("channel_order", "rgb"),
        }
        kwargs.update(overrides)
        return cls(model, meta["class_names"], **kwargs)

    @classmethod
    def from_official_checkpoint(
        cls,
        path: str | os.PathLike[str],
        class_names: Sequence[str],
        name: str | None = None,
        input_size: Sequence[int] | None = None,
        **overrides: Any,
    ) -> Detector:
        """From an official Megvii ``.pth`` (e.g. the COCO ``yolox_s.pth`` with the 80 COCO names).

        Uses BGR input as those weights expect, and the official test size (416 for nano/tiny, else 640)
        unless ``input_size`` is given.
        """
        from activescrew.detection.checkpoint import load_official_checkpoint
        from activescrew.detection.models import MODEL_SPECS

        model, _ = load_official_checkpoint(path, len(class_names), name)
        side = MODEL_SPECS[model.name].default_input
        overrides.setdefault("channel_order", "bgr")
        return cls(model, class_names, input_size=tuple(input_size or (side, side)), **overrides)

    def _forward(self, batch: torch.Tensor) -> torch.Tensor:
        if isinstance(self.model, OnnxModel):
            return self.model(batch)
        batch = batch.to(self.device)
        if self.channels_last:
            batch = batch.contiguous(memory_format=torch.channels_last)
        autocast = (
            torch.autocast(self.device.type, dtype=torch.bfloat16)
            if self.precision == "bf16"
            else nullcontext()
        )
        with torch.inference_mode(), autocast:
            out = self.model(batch)
        return out.float()

    def detect_batch(self, images: Sequence[np.ndarray]) -> list[DetectionResult]:
        """Detect in several H x W x 3 uint8 RGB images (sizes may differ); one forward pass."""
        if len(images) == 0:
            return []
        prepared = [letterbox(img, self.input_size, self.channel_order) for img in images]
        batch = torch.stack([t for t, _, _ in prepared])
        if not self.flip_tta:
            outputs = self._forward(batch)  # [B, A, 5 + C]: cx, cy, w, h (input px), obj, classes
        else:
            n = batch.shape[0]
            if isinstance(self.model, OnnxModel):  # an export may take one image per call
                outputs, mirrored = self._forward(batch), self._forward(batch.flip(-1))
            else:  # one forward of 2B images is cheaper than two of B (117 against 139 ms here)
                both = self._forward(torch.cat([batch, batch.flip(-1)]))
                outputs, mirrored = both[:n], both[n:]
            width = float(batch.shape[-1])
            mirrored = torch.cat([width - mirrored[..., :1], mirrored[..., 1:]], dim=-1)  # back to unmirrored cx
            outputs = torch.cat([outputs, mirrored], dim=1)  # [B, 2A, 5 + C]
        dets = postprocess(
            outputs.cpu(),
            conf_threshold=self.conf_threshold,
            nms_iou=self.nms_iou,
            class_agnostic=self.class_agnostic,
            max_detections=self.max_detections,
        )
        results = []
        for img, (_, scale, pad), det in zip(images, prepared, dets, strict=True):
            boxes = boxes_to_original(det["boxes"], scale, pad, (img.shape[0], img.shape[1]))
            labels = det["labels"].numpy().astype(np.int64)
            results.append(
                DetectionResult(
                    boxes_xyxy=boxes.numpy().astype(np.float32).reshape(-1, 4),
                    scores=det["scores"].numpy().astype(np.float32),
                    labels=labels,
                    class_names=[self.class_names[int(i)] for i in labels],
                )
            )
        return results

    def detect(self, rgb: np.ndarray) -> DetectionResult:
        """Detect in one H x W x 3 uint8 RGB image; boxes in its pixels."""
        return self.detect_batch([rgb])[0]

    def tiled(self, zoom: float = 1.75, max_box_px: float = 40.0) -> TiledDetector:
        """This detector on the whole frame and on overlapping tiles zoomed by ``zoom``, whose boxes up to
        ``max_box_px`` px join the frame's (a ``detection.tiled.TiledDetector``)."""
        from activescrew.detection.tiled import TileConfig, TiledDetector

        return TiledDetector(self, TileConfig(zoom=zoom, max_box_px=max_box_px))
