"""Checkpoints: our safetensors + JSON pair, and the official Megvii YOLOX ``.pth`` files.

No pickle is executed: official files are read with ``torch.load(weights_only=True)``. The JSON is also
stored inside the safetensors header (``EMBEDDED_META_KEY``): a save killed between the two files
leaves an older, stale JSON, and the copy inside the weights is read instead.
"""

from __future__ import annotations

import json
import logging
import os
import re
import uuid
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from activescrew.atomic import write_bytes_atomically
from activescrew.detection.models import MODEL_SPECS, YOLOX, build_model, canonical_name

log = logging.getLogger(__name__)

FORMAT = "activescrew-yolox"
FORMAT_VERSION = 1
_CLS_PREFIX = "head.cls_preds."
EMBEDDED_META_KEY = "activescrew_meta"  # safetensors header entry holding the sidecar's JSON


@dataclass(frozen=True)
class OfficialLoadReport:
    """What ``load_official_checkpoint`` did."""

    path: str  # the checkpoint file read
    model_name: str  # e.g. "yolox-s", given or inferred from the tensor shapes
    checkpoint_num_classes: int  # classes the checkpoint was trained for (80 for the COCO weights)
    num_classes: int  # classes of the returned model
    reinitialized: tuple[str, ...]  # state-dict keys that were freshly initialised instead of loaded
    message: str  # one line for the user


def _stem(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    return p.with_suffix("") if p.suffix in (".safetensors", ".json") else p


def checkpoint_file(path: str | os.PathLike[str], extension: str) -> Path:
    """``<stem><extension>`` of a checkpoint given as its stem, its .json or its .safetensors: the
    extension is appended, so a stem with a dot in its name (``runs/screws.v2``) keeps its whole name."""
    stem = _stem(path)
    return stem.with_name(stem.name + extension)


def _unwrap(model: nn.Module) -> YOLOX:
    inner = getattr(model, "module", model)  # DistributedDataParallel / EMA wrappers
    if not isinstance(inner, YOLOX):
        raise TypeError(f"expected a YOLOX model, got {type(model).__name__}")
    return inner


def save_checkpoint(
    path_stem: str | os.PathLike[str], model: nn.Module, meta: dict[str, Any]
) -> tuple[Path, Path]:
    """Write ``<stem>.safetensors`` (weights) and ``<stem>.json`` (model name, class names, input size,
    channel order, training config from ``meta``), each atomically. Returns both paths.

    ``meta`` keys used by ``Detector``: ``class_names`` (list[str]), ``input_size`` ((h, w) px),
    ``channel_order`` ("rgb" default); any other JSON-serialisable keys are stored as given.
    """
    from safetensors.torch import save

    net = _unwrap(model)
    info: dict[str, Any] = {"channel_order": "rgb", **meta}
    info.update(format=FORMAT, format_version=FORMAT_VERSION, model=net.name, num_classes=net.num_classes,
                save_id=uuid.uuid4().hex)  # pairs the two files of this save (_pair_meta)
    names = info.get("class_names")
    if names is not None and (not isinstance(names, list | tuple) or len(names) != net.num_classes):
        raise ValueError(f"meta['class_names'] must list {net.num_classes} names, got {names!r}")
    if info["channel_order"] not in ("rgb", "bgr"):
        raise ValueError(f"meta['channel_order'] must be 'rgb' or 'bgr', got {info['channel_order']!r}")
    try:
        text = json.dumps(info, indent=2, sort_keys=True)
    except TypeError as exc:
        raise ValueError(f"checkpoint meta is not JSON-serialisable: {exc}") from exc
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in net.state_dict().items()}
    weights, sidecar = checkpoint_file(path_stem, ".safetensors"), checkpoint_file(path_stem, ".json")
    write_bytes_atomically(weights, save(tensors, metadata={"format": FORMAT, "model": net.name,
                                                            EMBEDDED_META_KEY: text}))
    write_bytes_atomically(sidecar, (text + "\n").encode())
    return weights, sidecar


def _embedded_meta(weights: Path) -> tuple[str, dict[str, Any]] | None:
    """The JSON text saved inside a safetensors file's header and its object, or None (no such file or
    entry, or unreadable: loading the weights reports that)."""
    from safetensors import SafetensorError, safe_open

    if not weights.is_file():
        return None
    try:
        with safe_open(str(weights), "pt") as f:
            text = (f.metadata() or {}).get(EMBEDDED_META_KEY)
        meta = json.loads(text) if text is not None else None
    except (SafetensorError, OSError, json.JSONDecodeError):
        return None
    return (text, meta) if isinstance(text, str) and isinstance(meta, dict) else None


def _pair_meta(sidecar: Path, weights: Path, what: str) -> dict[str, Any]:
    """A pair's metadata. A save writes the weights, then the sidecar, both with the save's ``save_id``.
    A sidecar that differs from the copy inside the weights is one of two things:
    - left from an interrupted save: it names another save (or, without ids, is older than the
      weights), and the copy is used, with a warning;
    - edited by hand after this save: it names this save (or, without ids, is not older), and it is used
      as it is. The ids decide where both files have one, so a copy that loses the files' modification
      times does not turn an edited sidecar stale."""
    embedded = _embedded_meta(weights)
    if embedded is None:
        return read_sidecar(sidecar, what)
    text, meta = embedded
    if not sidecar.is_file():
        return meta
    try:
        side_text: str | None = sidecar.read_text()
    except (OSError, UnicodeDecodeError):
        side_text = None
    if side_text is not None and side_text.rstrip("\n") == text:
        return meta
    own_id, side_id = meta.get("save_id"), _save_id(side_text)
    if own_id is not None and side_id is not None:
        if side_id == own_id:
            return read_sidecar(sidecar, what)
        reason = f"was written by another save than {weights.name}"
    elif sidecar.stat().st_mtime >= weights.stat().st_mtime:
        return read_sidecar(sidecar, what)
    else:
        reason = f"is older than {weights}"
    warnings.warn(f"{sidecar} {reason} and differs from the metadata saved inside it (a save interrupted "
                  f"between the two files); using the copy inside {weights.name}", stacklevel=3)
    return meta


def _save_id(text: str | None) -> str | None:
    """The ``save_id`` of a sidecar's JSON text (None: unreadable, not an object, or no id)."""
    try:
        doc = json.loads(text) if text is not None else None
    except json.JSONDecodeError:
        return None
    value = doc.get("save_id") if isinstance(doc, dict) else None
    return value if isinstance(value, str) else None


def read_sidecar(sidecar: Path, what: str = "checkpoint metadata") -> dict[str, Any]:
    """A JSON object file; FileNotFoundError or ValueError naming the file when it is missing or bad."""
    if not sidecar.is_file():
        raise FileNotFoundError(f"{what} {sidecar} not found")
    try:
        meta = json.loads(sidecar.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{sidecar}: invalid JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"{sidecar}: expected a JSON object, got {type(meta).__name__}")
    return meta


def read_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON sidecar of one of our checkpoints (``path`` is the stem, the .json or the .safetensors)."""
    sidecar = checkpoint_file(path, ".json")
    meta = _pair_meta(sidecar, checkpoint_file(path, ".safetensors"), "checkpoint metadata")
    for key in ("model", "num_classes"):
        if key not in meta:
            raise ValueError(f"{sidecar}: missing field {key!r}")
    if isinstance(meta["num_classes"], bool) or not isinstance(meta["num_classes"], int) or meta["num_classes"] < 1:
        raise ValueError(f"{sidecar}: num_classes must be a positive whole number, got {meta['num_classes']!r}")
    meta.setdefault("class_names", [f"class_{i}" for i in range(int(meta["num_classes"]))])
    meta.setdefault("channel_order", "rgb")
    return dict(meta)


def load_checkpoint(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[YOLOX, dict[str, Any]]:
    """Load one of our checkpoints; returns the model (eval mode) and its metadata dict."""
    meta = read_meta(path)
    weights = checkpoint_file(path, ".safetensors")
    if not weights.is_file():
        raise FileNotFoundError(f"checkpoint weights {weights} not found")
    try:
        model = build_model(str(meta["model"]), int(meta["num_classes"]))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{checkpoint_file(path, '.json')}: {exc}") from exc
    state = _load_safetensors(weights, device=str(device))
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{weights}: does not match model {meta['model']!r}: {exc}") from exc
    return model.to(device).eval(), meta


def _load_safetensors(path: Path, device: str = "cpu") -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file; ValueError naming the file when it is not one."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device=device)
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"{path}: not a readable safetensors file: {exc}") from exc


def read_state_dict(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """Tensors of an official ``.pth`` (``{"model": state_dict, ...}`` or a bare state dict) or a
    ``.safetensors`` file, without executing pickled code."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {p} not found")
    state: Any
    if p.suffix == ".safetensors":
        state = _load_safetensors(p)
    else:
        try:
            state = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as exc:  # UnpicklingError and friends: name the file, keep the cause
            raise ValueError(f"{p}: cannot be read as a tensor-only PyTorch checkpoint: {exc}") from exc
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{p}: no state dict found (expected a 'model' entry of tensors)")
    return {re.sub(r"^module\.", "", k): v for k, v in state.items()}


def infer_model_name(state: dict[str, torch.Tensor]) -> str:
    """Which YOLOX variant a state dict belongs to, from its tensor shapes."""
    if "backbone.out1_cbl.conv.weight" in state:
        return "yolox-darknet53"
    key = "backbone.backbone.stem.conv.conv.weight"
    if key not in state:
        raise ValueError(f"not a YOLOX state dict: key {key!r} missing")
    base = int(state[key].shape[0])
    n_dark3 = len({k.split(".")[5] for k in state if k.startswith("backbone.backbone.dark3.1.m.")})
    depthwise = any(k.startswith("backbone.backbone.dark2.0.dconv.") for k in state)
    for name, spec in MODEL_SPECS.items():
        if spec.darknet53:
            continue
        n = 3 * max(round(spec.depth * 3), 1)
        if int(spec.width * 64) == base and n == n_dark3 and spec.depthwise == depthwise:
            return name
    raise ValueError(
        f"no known YOLOX size has stem width {base}, {n_dark3} dark3 bottlenecks, depthwise={depthwise}"
    )


def load_official_checkpoint(
    path: str | os.PathLike[str], num_classes: int, name: str | None = None
) -> tuple[YOLOX, OfficialLoadReport]:
    """Build a YOLOX and load an official Megvii checkpoint (e.g. the COCO ``yolox_s.pth``) into it.

    ``name`` is inferred from the tensor shapes when None. If the checkpoint's class count differs from
    ``num_classes``, the class-prediction convs ``head.cls_preds.*`` are re-initialised (warned about
    and listed in the report); everything else must match exactly. The model is returned in eval mode.
    The official COCO weights expect BGR input (record ``channel_order="bgr"`` when fine-tuning from them
    without further training, see ``Detector``).
    """
    state = read_state_dict(path)
    inferred = infer_model_name(state)
    model_name = canonical_name(name) if name is not None else inferred
    if model_name != inferred:
        raise ValueError(f"{path}: checkpoint has the shapes of {inferred!r}, not {model_name!r}")
    ckpt_classes = int(state["head.cls_preds.0.weight"].shape[0])
    model = build_model(model_name, num_classes)
    reinit: tuple[str, ...] = ()
    try:
        if ckpt_classes == num_classes:
            model.load_state_dict(state, strict=True)
        else:
            reinit = tuple(sorted(k for k in state if k.startswith(_CLS_PREFIX)))
            kept = {k: v for k, v in state.items() if not k.startswith(_CLS_PREFIX)}
            result = model.load_state_dict(kept, strict=False)
            missing = set(result.missing_keys) - set(reinit)
            if missing or result.unexpected_keys:
                raise RuntimeError(
                    f"missing keys {sorted(missing)}, unexpected keys {result.unexpected_keys}"
                )
    except RuntimeError as exc:
        raise ValueError(f"{path}: does not match {model_name!r}: {exc}") from exc
    if reinit:
        message = (
            f"{Path(path).name}: checkpoint has {ckpt_classes} classes, model has {num_classes}: "
            f"class predictions (head.cls_preds.*) re-initialised, all other weights loaded"
        )
        warnings.warn(message, UserWarning, stacklevel=2)
        log.warning(message)
    else:
        message = f"{Path(path).name}: all {len(state)} tensors loaded into {model_name}"
    report = OfficialLoadReport(str(path), model_name, ckpt_classes, num_classes, reinit, message)
    return model.eval(), report


def save_crop_net(
    path_stem: str | os.PathLike[str], net: nn.Module, config: Any, meta: dict[str, Any], fmt: str, version: int
) -> tuple[Path, Path]:
    """Write a small second-stage network as ``<stem>.safetensors`` and ``<stem>.json`` (``meta``, its
    format and its config dataclass), each atomically; the box refiner's and the verifier's layout."""
    from dataclasses import asdict

    from safetensors.torch import save

    info = {**meta, "format": fmt, "format_version": version, "config": asdict(config),
            "save_id": uuid.uuid4().hex}  # pairs the two files of this save (_pair_meta)
    tensors = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    weights, sidecar = checkpoint_file(path_stem, ".safetensors"), checkpoint_file(path_stem, ".json")
    text = json.dumps(info, indent=2, sort_keys=True)
    write_bytes_atomically(weights, save(tensors, metadata={"format": fmt, EMBEDDED_META_KEY: text}))
    write_bytes_atomically(sidecar, (text + "\n").encode())
    return weights, sidecar


def load_crop_net(
    path: str | os.PathLike[str], fmt: str, what: str, build: Callable[[dict[str, Any]], nn.Module]
) -> tuple[nn.Module, dict[str, Any]]:
    """A network saved by ``save_crop_net`` in format ``fmt`` (eval mode) and its metadata; ``build``
    makes the empty network from the saved config dict; errors name the file and ``what`` it should be."""
    sidecar, weights = checkpoint_file(path, ".json"), checkpoint_file(path, ".safetensors")
    if not weights.is_file():
        if not sidecar.is_file():
            raise FileNotFoundError(f"{what} file {sidecar} not found")
        raise FileNotFoundError(f"{what} file {weights} not found")
    meta = _pair_meta(sidecar, weights, f"{what} file")
    if meta.get("format") != fmt:
        raise ValueError(f"{sidecar}: format is {meta.get('format')!r}, expected {fmt!r} (a {what})")
    net = build(dict(meta.get("config", {})))
    try:
        net.load_state_dict(_load_safetensors(weights), strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{weights}: does not match the {what} described in {sidecar}: {exc}") from exc
    return net.eval(), meta
