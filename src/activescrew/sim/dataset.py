"""Synthetic datasets from the simulated cell: PNG colour and 16-bit depth, COCO JSON, Pascal VOC XML.

Layout of ``out``:
  images/NNNNNN.png        colour (RGB on disk as PNG)
  depth/NNNNNN.png         uint16 depth in ``depth_unit_m`` (1 mm by default), 0 = no data
  annotations.json         COCO, categories 1 = hex_screw, 2 = hex_nut
  Annotations/NNNNNN.xml   Pascal VOC as LabelImg writes it (1-based inclusive pixel indices)
  cameras.json             intrinsics (width, height, fx, fy, cx, cy, depth_scale) and every T_base_camera
Screws seen with a visible fraction under the threshold are kept and marked ``iscrowd = 1`` (COCO)
and ``<difficult>1</difficult>`` (VOC), so evaluation ignores rather than penalises them.
``truth_labeller`` gives the same VOC labels for the frames a run records in the simulator
(``--record DIR``), which makes such a recording a dataset of the views the run itself takes.
``out`` must not exist or be empty: everything is written to a staging folder beside it that is moved
to ``out`` only when complete, so a failed or interrupted run leaves no partial dataset at ``out``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from activescrew.hardware.interfaces import CollisionError, RGBDFrame, UnreachablePose
from activescrew.sim.cell import ScrewTruth, SimCell
from activescrew.sim.config import RenderConfig, SimConfig
from activescrew.sim.pack import CLASS_NAMES

VIEWS = ("top", "oblique", "mixed")
COCO_CATEGORIES = [{"id": i + 1, "name": name, "supercategory": "fastener"} for i, name in enumerate(CLASS_NAMES)]


@dataclass(frozen=True)
class DatasetConfig:
    """What ``write_dataset`` generates."""

    images: int = 100  # number of images
    seed: int = 0  # seeds packs, views, lighting and sensor noise
    views: str = "mixed"  # "top" (aligned, the paper's bias), "oblique" (``oblique_deg``) or "mixed" (both)
    oblique_deg: tuple[float, float] = (25.0, 65.0)  # oblique views are drawn uniformly this far off the normal, deg
    top_fraction: float = 0.5  # share of top views in "mixed"
    width: int = 640  # image width, px
    height: int = 480  # image height, px
    images_per_pack: int = 25  # a new pack is generated after this many images
    min_visible_pixels: int = 6  # screws with fewer visible pixels are not annotated at all
    visible_fraction_threshold: float = 0.3  # below this a screw is crowd (COCO) / difficult (VOC)
    shadows: bool = True  # render shadows (slower, more realistic)

    def __post_init__(self) -> None:
        if self.views not in VIEWS:
            raise ValueError(f"DatasetConfig.views must be one of {VIEWS}, got {self.views!r}")
        if self.images < 1:
            raise ValueError(f"DatasetConfig.images must be >= 1, got {self.images}")
        if self.images_per_pack < 1:
            raise ValueError(f"DatasetConfig.images_per_pack must be >= 1, got {self.images_per_pack}")
        lo, hi = self.oblique_deg
        if not 0.0 <= lo <= hi < 90.0:
            raise ValueError(f"DatasetConfig.oblique_deg must satisfy 0 <= low <= high < 90, got {self.oblique_deg}")
        if not 0.0 <= self.top_fraction <= 1.0:
            raise ValueError(f"DatasetConfig.top_fraction must be in [0, 1], got {self.top_fraction}")
        self.sim_config()  # image size and crowd threshold are checked there

    def sim_config(self) -> SimConfig:
        """The simulated cell the images are rendered in."""
        return SimConfig(width=self.width, height=self.height, render=RenderConfig(shadows=self.shadows),
                         visible_fraction_threshold=self.visible_fraction_threshold)


def labelled_truths(truths: Sequence[ScrewTruth], min_visible_pixels: int = 6,
                    crowd_below: float = 0.3) -> list[tuple[ScrewTruth, bool]]:
    """The screws of one frame worth a label, each with its crowd flag: those with a box and at least
    ``min_visible_pixels`` visible pixels, crowd when less than ``crowd_below`` of them is visible."""
    return [(t, t.visible_fraction < crowd_below) for t in truths
            if t.box_xyxy is not None and t.visible_pixels >= min_visible_pixels]


def truth_voc_xml(file_name: str, width: int, height: int, objects: Sequence[tuple[ScrewTruth, bool]]) -> str:
    """Pascal VOC XML as LabelImg writes it for one image (px, 1-based inclusive indices), each object
    ``(truth, crowd)`` with crowd ones marked ``difficult``."""
    root = ET.Element("annotation")
    ET.SubElement(root, "folder").text = "images"
    ET.SubElement(root, "filename").text = file_name
    ET.SubElement(root, "path").text = f"images/{file_name}"
    source = ET.SubElement(root, "source")
    ET.SubElement(source, "database").text = "Unknown"
    size = ET.SubElement(root, "size")
    ET.SubElement(size, "width").text = str(width)
    ET.SubElement(size, "height").text = str(height)
    ET.SubElement(size, "depth").text = "3"
    ET.SubElement(root, "segmented").text = "0"
    for truth, difficult in objects:
        assert truth.box_xyxy is not None
        x1, y1, x2, y2 = (int(round(v)) for v in truth.box_xyxy)
        obj = ET.SubElement(root, "object")
        ET.SubElement(obj, "name").text = truth.class_name
        ET.SubElement(obj, "pose").text = "Unspecified"
        truncated = x1 <= 0 or y1 <= 0 or x2 >= width or y2 >= height
        ET.SubElement(obj, "truncated").text = "1" if truncated else "0"
        ET.SubElement(obj, "difficult").text = "1" if difficult else "0"
        box = ET.SubElement(obj, "bndbox")
        # LabelImg: 1-based inclusive pixel indices (CONVENTIONS.md)
        ET.SubElement(box, "xmin").text = str(x1 + 1)
        ET.SubElement(box, "ymin").text = str(y1 + 1)
        ET.SubElement(box, "xmax").text = str(x2)
        ET.SubElement(box, "ymax").text = str(y2)
    ET.indent(root, space="\t")
    return ET.tostring(root, encoding="unicode")


def truth_labeller(cell: SimCell, min_visible_pixels: int = 6) -> Callable[[RGBDFrame, str], str]:
    """Labels for ``RecordingCamera``: the VOC XML of the cell's true screws in the frame just captured
    (call it right after the read, before the cell renders again), crowd below the cell's
    ``visible_fraction_threshold``."""
    crowd_below = cell.config.visible_fraction_threshold

    def label(frame: RGBDFrame, file_name: str) -> str:
        height, width = frame.rgb.shape[:2]
        objects = labelled_truths(cell.ground_truth(), min_visible_pixels, crowd_below)
        return truth_voc_xml(file_name, width, height, objects)

    return label


def _imwrite(path: Path, image: np.ndarray) -> None:
    """cv2.imwrite, which reports a failure (disk full, bad path) only by returning False."""
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: could not write the image")


def _rle(mask: np.ndarray) -> dict[str, object]:
    from pycocotools import mask as mask_utils

    enc = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(enc["size"][0]), int(enc["size"][1])], "counts": enc["counts"].decode("ascii")}


def write_dataset(out: str | Path, cfg: DatasetConfig,
                  progress: Callable[[int], None] | None = None) -> dict[str, object]:
    """Render ``cfg.images`` frames into ``out`` (see the module docstring); returns a summary dict.

    Raises FileExistsError when ``out`` exists and is not an empty directory (a dataset is never
    written over or mixed into another one).
    """
    target = Path(out).resolve()
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise FileExistsError(f"{out}: already exists and is not an empty directory; choose a new output "
                              "directory or remove this one")
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    try:
        summary = _write_dataset(staging, cfg, progress)
        umask = os.umask(0)
        os.umask(umask)
        staging.chmod(0o777 & ~umask)  # mkdtemp made it private
        os.replace(staging, target)  # also replaces an empty directory
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return {**summary, "out": str(out)}


def _write_dataset(out: Path, cfg: DatasetConfig, progress: Callable[[int], None] | None) -> dict[str, object]:
    for sub in ("images", "depth", "Annotations"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([cfg.seed, 11])
    sim_cfg = cfg.sim_config()
    images, annotations, frames = [], [], []
    cell: SimCell | None = None
    ann_id = 0
    n_crowd = 0
    try:
        for index in range(cfg.images):
            if index % cfg.images_per_pack == 0:
                if cell is not None:
                    cell.close()
                cell = SimCell(int(rng.integers(0, 2**31 - 1)), sim_cfg)
            assert cell is not None
            view = cfg.views if cfg.views != "mixed" else ("top" if rng.random() < cfg.top_fraction else "oblique")
            T = _sample_view(cell, view, rng, cfg.oblique_deg)
            cell.randomize_lighting(rng)
            frame = cell.capture()
            truth = cell.ground_truth()
            name = f"{index:06d}.png"
            _imwrite(out / "images" / name, cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
            unit = cell.config.depth_noise.depth_unit_m
            depth_u16 = np.clip(np.round(frame.depth_m / unit), 0, 65535).astype(np.uint16)
            _imwrite(out / "depth" / name, depth_u16)
            images.append({"id": index + 1, "file_name": name, "width": cfg.width, "height": cfg.height})
            screw_map = frame.meta["screw_id_map"]
            assert isinstance(screw_map, np.ndarray)
            voc_objects = labelled_truths(truth, cfg.min_visible_pixels, cfg.visible_fraction_threshold)
            for t, crowd in voc_objects:
                n_crowd += int(crowd)
                assert t.box_xyxy is not None  # labelled_truths keeps only boxed screws
                x1, y1, x2, y2 = t.box_xyxy
                ann_id += 1
                annotations.append({
                    "id": ann_id,
                    "image_id": index + 1,
                    "category_id": t.class_id + 1,
                    "bbox": [x1, y1, x2 - x1, y2 - y1],
                    "area": float(t.visible_pixels),
                    "iscrowd": int(crowd),
                    "segmentation": _rle(screw_map == t.screw_id),
                    "visible_fraction": round(t.visible_fraction, 4),
                    "screw_id": t.screw_id,
                    "position_base_m": [round(float(v), 6) for v in t.position_base_m],
                    "axis_base": [round(float(v), 6) for v in t.axis_base],
                })
            (out / "Annotations" / f"{index:06d}.xml").write_text(
                truth_voc_xml(name, cfg.width, cfg.height, voc_objects), encoding="utf-8")
            frames.append({"file_name": name, "view": view, "pack_seed": cell.seed,
                           "T_base_camera": np.round(T, 9).tolist()})
            if progress is not None:
                progress(1)
    finally:
        if cell is not None:
            cell.close()
    intr = cell.intrinsics if cell is not None else None
    assert intr is not None
    coco = {
        "info": {"description": "activescrew synthetic battery-pack screws", "seed": cfg.seed, "views": cfg.views,
                 "oblique_deg": list(cfg.oblique_deg), "top_fraction": cfg.top_fraction},
        "images": images,
        "annotations": annotations,
        "categories": COCO_CATEGORIES,
    }
    (out / "annotations.json").write_text(json.dumps(coco))
    cameras = {**intr.to_dict(), "depth_scale": unit, "frames": frames}
    (out / "cameras.json").write_text(json.dumps(cameras, indent=1))
    return {"images": len(images), "annotations": len(annotations), "crowd": n_crowd}


def _sample_view(cell: SimCell, view: str, rng: np.random.Generator,
                 oblique_deg: tuple[float, float] = (25.0, 65.0)) -> np.ndarray:
    """Teleport the camera to a fresh view; top views favour horizontal surfaces (the paper's bias)."""
    specs = cell.pack.screws
    kinds = {s.name: s.kind for s in cell.pack.surfaces}
    weights = np.array([1.0 if kinds.get(s.surface_name) == "horizontal" or view == "oblique" else 0.15
                        for s in specs])
    weights /= weights.sum()
    for _ in range(30):
        sid = int(rng.choice(len(specs), p=weights))
        try:
            T = cell.top_view_pose(sid, rng, tries=30) if view == "top" else cell.oblique_start_pose(
                sid, rng, angle_range_deg=oblique_deg, tries=30)
            cell.teleport_camera(T)
            return T
        except (UnreachablePose, CollisionError):
            continue
    raise UnreachablePose(f"no usable {view} view found for pack seed {cell.seed}")


def with_size(cfg: DatasetConfig, size: str) -> DatasetConfig:
    """``cfg`` with the image size parsed from ``WIDTHxHEIGHT``."""
    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise ValueError(f"--img-size must look like 640x480, got {size!r}") from None
    return replace(cfg, width=w, height=h)
