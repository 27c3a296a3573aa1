"""Pascal VOC XML as LabelImg writes it (1-based inclusive pixel indices: x1 = xmin - 1, x2 = xmax)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from defusedxml import ElementTree

from activescrew.detection.data.common import AnnotationError, AnnotationWarning, Sample, clean_boxes, find_image


def _number(node: object, tag: str, xml_path: Path) -> float:
    el = node.find(tag)  # type: ignore[attr-defined]
    if el is None or el.text is None:
        raise AnnotationError(f"{xml_path}: missing <{tag}>")
    try:
        value = float(el.text.strip())
    except ValueError as exc:
        raise AnnotationError(f"{xml_path}: <{tag}> is not a number: {el.text!r}") from exc
    if not math.isfinite(value):
        raise AnnotationError(f"{xml_path}: <{tag}> is not a finite number: {el.text!r}")
    return value


def read_voc_file(xml_path: Path, class_names: Sequence[str], image_dirs: list[Path]) -> Sample:
    """One LabelImg XML -> Sample; ``difficult`` objects become ignore regions."""
    try:
        root = ElementTree.parse(str(xml_path)).getroot()
    except Exception as exc:  # ParseError and defusedxml's refusals (entities, DTDs)
        raise AnnotationError(f"{xml_path}: not a valid annotation XML: {exc}") from exc
    name_el = root.find("filename")
    if name_el is None or not (name_el.text or "").strip():
        raise AnnotationError(f"{xml_path}: missing <filename>")
    image_path = find_image(name_el.text.strip(), [*image_dirs, xml_path.parent])
    if image_path is None:
        raise AnnotationError(f"{xml_path}: image {name_el.text.strip()!r} not found in {[str(d) for d in image_dirs]}")
    size = root.find("size")
    if size is None:
        raise AnnotationError(f"{xml_path}: missing <size>")
    width, height = int(_number(size, "width", xml_path)), int(_number(size, "height", xml_path))
    if width <= 0 or height <= 0:
        raise AnnotationError(f"{xml_path}: image size {width}x{height} is not positive")
    boxes, labels, ignore, ignore_labels = [], [], [], []
    for i, obj in enumerate(root.findall("object")):
        cls_el = obj.find("name")
        cls = (cls_el.text or "").strip() if cls_el is not None else ""
        if cls not in class_names:
            raise AnnotationError(f"{xml_path}: object {i} has unknown class {cls!r} (known: {list(class_names)})")
        bb = obj.find("bndbox")
        if bb is None:
            raise AnnotationError(f"{xml_path}: object {i} has no <bndbox>")
        box = [_number(bb, "xmin", xml_path) - 1, _number(bb, "ymin", xml_path) - 1,
               _number(bb, "xmax", xml_path), _number(bb, "ymax", xml_path)]
        diff = obj.find("difficult")
        if diff is not None and (diff.text or "0").strip() == "1":
            ignore.append(box)
            ignore_labels.append(class_names.index(cls))
        else:
            boxes.append(box)
            labels.append(class_names.index(cls))
    b, lab = clean_boxes(np.array(boxes, np.float32), np.array(labels, np.int64), width, height, xml_path)
    ign, ign_lab = clean_boxes(np.array(ignore, np.float32), np.array(ignore_labels, np.int64), width, height,
                               xml_path)
    return Sample(image_path, width, height, b, lab, ign, ignore_labels=ign_lab)


def read_voc(root: Path, class_names: Sequence[str], skip_bad: bool = False) -> list[Sample]:
    """All ``root/Annotations/*.xml`` (images in ``root/JPEGImages`` or ``root/images``)."""
    ann_dir = root / "Annotations" if (root / "Annotations").is_dir() else root
    xmls = sorted(ann_dir.glob("*.xml"))
    if not xmls:
        raise AnnotationError(f"{ann_dir}: no .xml annotation files")
    image_dirs = [d for d in (root / "JPEGImages", root / "images", root) if d.is_dir()]
    samples = []
    for xml in xmls:
        try:
            samples.append(read_voc_file(xml, class_names, image_dirs))
        except AnnotationError as exc:
            if not skip_bad:
                raise
            warnings.warn(f"skipped: {exc}", AnnotationWarning, stacklevel=2)
    return samples
