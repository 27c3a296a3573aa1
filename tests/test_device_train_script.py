"""scripts/device_train.py: the prepared GPU run's planning and dataset merge (its whole flow: --smoke)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from activescrew.detection.data.dataset import load_dataset

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "device_train.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("device_train", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["device_train"] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


CATEGORIES = [{"id": 1, "name": "hex_screw", "supercategory": "fastener"},
              {"id": 2, "name": "hex_nut", "supercategory": "fastener"}]


def fake_part(root: Path, n: int, categories=CATEGORIES) -> Path:
    (root / "images").mkdir(parents=True)
    images, anns = [], []
    for i in range(n):
        name = f"{i:06d}.png"
        cv2.imwrite(str(root / "images" / name), np.full((48, 64, 3), 40 * i, np.uint8))
        images.append({"id": i + 1, "file_name": name, "width": 64, "height": 48})
        anns.append({"id": 10 + i, "image_id": i + 1, "category_id": 1 + i % 2, "bbox": [4.0 + i, 5.0, 10.0, 8.0],
                     "area": 80.0, "iscrowd": 0})
    (root / "annotations.json").write_text(json.dumps({"images": images, "annotations": anns,
                                                       "categories": categories}))
    return root


def test_merge_keeps_every_image_and_box_under_new_ids(script, tmp_path: Path) -> None:
    a, b = fake_part(tmp_path / "part00", 2), fake_part(tmp_path / "part01", 3)
    counts = script.merge_coco_folders([a, b], tmp_path / "train")
    assert counts == {"images": 5, "boxes": 5}
    doc = json.loads((tmp_path / "train" / "annotations.json").read_text())
    assert [img["id"] for img in doc["images"]] == [1, 2, 3, 4, 5]
    assert len({ann["id"] for ann in doc["annotations"]}) == 5
    by_name = {img["file_name"]: img["id"] for img in doc["images"]}
    # part01's third image keeps its box (x 6) and its class
    third = [ann for ann in doc["annotations"] if ann["image_id"] == by_name["part01_000002.png"]]
    assert [(ann["bbox"][0], ann["category_id"]) for ann in third] == [(6.0, 1)]
    data = load_dataset(tmp_path / "train", None, False, val_fraction=0.2, seed=0)
    assert data.format == "coco" and len(data.train) + len(data.val) == 5
    # the parts keep their images (the validation sets are evaluated on their own afterwards)
    assert len(list((a / "images").glob("*.png"))) == 2


def test_merge_refuses_parts_with_other_categories(script, tmp_path: Path) -> None:
    a = fake_part(tmp_path / "part00", 1)
    b = fake_part(tmp_path / "part01", 1, categories=[{"id": 1, "name": "bolt", "supercategory": "fastener"}])
    with pytest.raises(ValueError, match=r"part01/annotations.json: categories"):
        script.merge_coco_folders([a, b], tmp_path / "train")


def test_plan_epochs_fits_the_budget(script) -> None:
    # 400 s left, 10 s epochs, 7 evaluations of 4 s: (400 / 1.25 - 28) // 10 = 29 more epochs
    assert script.plan_epochs(10.0, 4.0, 400.0, done=2, evaluations=7) == 31
    total = script.plan_epochs(7.3, 2.1, 455.0)
    assert (total - 2) * 7.3 + 7 * 2.1 <= 455.0 / 1.25 < (total - 1) * 7.3 + 7 * 2.1
    assert script.plan_epochs(10.0, 4.0, 5.0) == 3  # nothing fits: one more epoch, the run still ends plain
    assert script.plan_epochs(0.01, 0.0, 1e6, at_most=300) == 300
    with pytest.raises(ValueError, match="epoch_s"):
        script.plan_epochs(0.0, 1.0, 100.0)


def test_training_parts_alternate_mixed_and_steep_views(script, tmp_path: Path) -> None:
    parts = script.training_parts(tmp_path, 4, 150, 700)
    assert [p.seed for p in parts] == [700, 701, 702, 703]
    assert [p.oblique_deg for p in parts] == [(25.0, 65.0), (30.0, 68.0)] * 2
    cmd = parts[1].command()
    assert cmd[1:3] == ["-m", "activescrew"] and cmd[cmd.index("--top-fraction") + 1] == "0.3"


def test_python_m_activescrew_is_the_cli() -> None:
    proc = subprocess.run([sys.executable, "-m", "activescrew", "sim", "dataset", "--help"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0 and "--oblique-deg" in proc.stdout
