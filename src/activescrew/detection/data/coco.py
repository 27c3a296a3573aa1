"""COCO detection JSON (``[x, y, w, h]`` edge coordinates; ``iscrowd=1`` = ignore region)."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from activescrew.detection.data.common import AnnotationError, AnnotationWarning, Sample, clean_boxes, image_size


def read_coco(json_path: Path, skip_bad: bool = False, verify_images: bool = True) -> tuple[list[Sample], list[str]]:
    """Samples and class names (categories sorted by id) of a COCO file; images are looked up in
    ``<json dir>/images/`` and ``<json dir>/``."""
    try:
        data: dict[str, Any] = json.loads(json_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise AnnotationError(f"{json_path}: cannot read COCO JSON: {exc}") from exc
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise AnnotationError(f"{json_path}: missing list {key!r}")
    cats = sorted(data["categories"], key=lambda c: int(c["id"]))
    names = [str(c["name"]) for c in cats]
    cat_index = {int(c["id"]): i for i, c in enumerate(cats)}
    per_image: dict[int, list[dict[str, Any]]] = {}
    for ann in data["annotations"]:
        per_image.setdefault(int(ann["image_id"]), []).append(ann)
    root = json_path.parent
    samples = []
    for im in data["images"]:
        try:
            path = next((p for p in (root / "images" / im["file_name"], root / im["file_name"]) if p.is_file()),
                        root / "images" / im["file_name"])
            w, h = int(im["width"]), int(im["height"])
            if verify_images:
                w, h = image_size(path)
            boxes, labels, ignore = [], [], []
            for ann in per_image.get(int(im["id"]), []):
                cid = int(ann["category_id"])
                if cid not in cat_index:
                    raise AnnotationError(f"{json_path}: annotation {ann.get('id')} has unknown category_id {cid}")
                x, y, bw, bh = (float(v) for v in ann["bbox"])
                if ann.get("iscrowd", 0):
                    ignore.append([x, y, x + bw, y + bh])
                else:
                    boxes.append([x, y, x + bw, y + bh])
                    labels.append(cat_index[cid])
            src = f"{json_path} (image {im['file_name']})"
            b, lab = clean_boxes(np.array(boxes, np.float32), np.array(labels, np.int64), w, h, src)
            ign, _ = clean_boxes(np.array(ignore, np.float32), np.zeros(len(ignore), np.int64), w, h, src)
            samples.append(Sample(path, w, h, b, lab, ign))
        except AnnotationError as exc:
            if not skip_bad:
                raise
            warnings.warn(f"skipped: {exc}", AnnotationWarning, stacklevel=2)
    return samples, names
