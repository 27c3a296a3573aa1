"""Dataset readers (VOC/LabelImg, YOLO, COCO) on good and malformed files, splits and augmentation."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from activescrew.detection.data import (
    AnnotationError,
    AnnotationWarning,
    Sample,
    TrainDataset,
    collate,
    detect_format,
    load_dataset,
    load_datasets,
    samples_to_coco,
    split_samples,
)
from activescrew.detection.data.dataset import EvalDataset
from activescrew.detection.data.yolo import _parse_simple_yaml, read_data_yaml
from activescrew.detection.engine.config import AugmentConfig


def write_image(path: Path, w: int = 64, h: int = 48) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((h, w, 3), 40, np.uint8)
    img[10:20, 5:25] = 255
    cv2.imwrite(str(path), img)


def labelimg_xml(name: str, objects: list[tuple[str, int, int, int, int, int]], w: int = 64, h: int = 48) -> str:
    objs = "".join(
        f"<object><name>{c}</name><pose>Unspecified</pose><truncated>0</truncated><difficult>{d}</difficult>"
        f"<bndbox><xmin>{x1}</xmin><ymin>{y1}</ymin><xmax>{x2}</xmax><ymax>{y2}</ymax></bndbox></object>"
        for c, x1, y1, x2, y2, d in objects
    )
    return (
        f"<annotation><folder>images</folder><filename>{name}</filename><path>/x/{name}</path>"
        f"<source><database>Unknown</database></source><size><width>{w}</width><height>{h}</height>"
        f"<depth>3</depth></size><segmented>0</segmented>{objs}</annotation>"
    )


def make_voc(root: Path, objects_per_image: dict[str, list]) -> None:
    for name, objs in objects_per_image.items():
        write_image(root / "JPEGImages" / name)
        (root / "Annotations").mkdir(parents=True, exist_ok=True)
        (root / "Annotations" / (Path(name).stem + ".xml")).write_text(labelimg_xml(name, objs))


def test_voc_labelimg_one_based_inclusive(tmp_path: Path) -> None:
    make_voc(
        tmp_path,
        {
            "a.png": [("hex_screw", 6, 11, 25, 20, 0), ("hex_nut", 30, 5, 40, 15, 1)],
            "b.png": [("hex_nut", 1, 1, 64, 48, 0)],
        },
    )
    assert detect_format(tmp_path) == "voc"
    ds = load_dataset(tmp_path, val_fraction=0.5)
    samples = {s.image_path.name: s for s in ds.train + ds.val}
    a = samples["a.png"]
    # LabelImg's xmin=6..xmax=25 covers pixel columns 5..24 -> edges x1 = 5, x2 = 25
    np.testing.assert_allclose(a.boxes, [[5, 10, 25, 20]])
    assert a.labels.tolist() == [0]
    np.testing.assert_allclose(a.ignore, [[29, 4, 40, 15]])  # difficult -> ignore region
    np.testing.assert_allclose(samples["b.png"].boxes, [[0, 0, 64, 48]])  # full image, no clipping
    assert ds.class_names == ["hex_screw", "hex_nut"]


@pytest.mark.filterwarnings("ignore::activescrew.detection.data.common.AnnotationWarning")
def test_voc_clip_drop_and_errors(tmp_path: Path) -> None:
    make_voc(
        tmp_path,
        {
            "a.png": [("hex_screw", -3, 5, 70, 20, 0), ("hex_screw", 10, 10, 9, 20, 0)],
            "b.png": [("hex_nut", 2, 2, 10, 10, 0)],
        },
    )
    with pytest.warns(AnnotationWarning) as rec:
        ds = load_dataset(tmp_path, val_fraction=0.5)
    msgs = [str(r.message) for r in rec]
    assert any("a.xml" in m and "clipped" in m for m in msgs)
    assert any("a.xml" in m and "zero area" in m for m in msgs)
    a = next(s for s in ds.train + ds.val if s.image_path.name == "a.png")
    np.testing.assert_allclose(a.boxes, [[0, 4, 64, 20]])

    make_voc(tmp_path, {"c.png": [("phillips", 2, 2, 10, 10, 0)]})
    with pytest.raises(AnnotationError, match=r"c\.xml.*unknown class 'phillips'"):
        load_dataset(tmp_path)
    with pytest.warns(AnnotationWarning, match="skipped"):
        ds = load_dataset(tmp_path, skip_bad=True)
    assert len(ds.train + ds.val) == 2

    (tmp_path / "Annotations" / "c.xml").unlink()
    (tmp_path / "JPEGImages" / "b.png").write_bytes(b"not a png")
    with pytest.raises(AnnotationError, match=r"b\.png: unreadable image"):
        load_dataset(tmp_path)
    (tmp_path / "Annotations" / "d.xml").write_text("<annotation><filename>")
    with pytest.raises(AnnotationError, match=r"d\.xml"):
        load_dataset(tmp_path)


def test_voc_rejects_xml_entities(tmp_path: Path) -> None:
    make_voc(tmp_path, {"a.png": [], "b.png": []})
    bomb = '<?xml version="1.0"?><!DOCTYPE x [<!ENTITY a "aaaa">]><annotation><filename>&a;</filename></annotation>'
    (tmp_path / "Annotations" / "a.xml").write_text(bomb)
    with pytest.raises(AnnotationError, match=r"a\.xml"):
        load_dataset(tmp_path)


def make_yolo(root: Path, splits: dict[str, dict[str, str]], yaml: str) -> None:
    (root / "data.yaml").parent.mkdir(parents=True, exist_ok=True)
    (root / "data.yaml").write_text(yaml)
    for split, files in splits.items():
        for name, label in files.items():
            write_image(root / split / "images" / name, 100, 50)
            (root / split / "labels").mkdir(parents=True, exist_ok=True)
            if label is not None:
                (root / split / "labels" / (Path(name).stem + ".txt")).write_text(label)


ROBOFLOW_YAML = """train: ../train/images
val: ../valid/images

nc: 2
names: ['HexScrew', 'PhillipsScrewHead']

roboflow:
  workspace: x
  version: 2
"""


def test_yolo_roboflow_layout_and_grouped_split(tmp_path: Path) -> None:
    files = {f"scene{k}_jpg.rf.{v}.jpg": "1 0.5 0.5 0.2 0.4\n0 0.1 0.1 0.1 0.1\n" for k in range(10) for v in "ab"}
    make_yolo(tmp_path, {"train": files}, ROBOFLOW_YAML)
    assert detect_format(tmp_path) == "yolo"
    ds = load_dataset(tmp_path, seed=3)
    assert ds.class_names == ["HexScrew", "PhillipsScrewHead"]
    s = ds.train[0]
    np.testing.assert_allclose(s.boxes, [[40, 15, 60, 35], [5, 2.5, 15, 7.5]], atol=1e-4)
    assert s.labels.tolist() == [1, 0]
    assert len(ds.val) == 2 and len(ds.train) == 18
    assert {v.group for v in ds.val}.isdisjoint({t.group for t in ds.train})  # variants stay together
    again = load_dataset(tmp_path, seed=3)
    assert [v.image_path for v in again.val] == [v.image_path for v in ds.val]


def test_yolo_bad_labels(tmp_path: Path) -> None:
    make_yolo(
        tmp_path,
        {
            "train": {"a.jpg": "5 0.5 0.5 0.2 0.2\n", "b.jpg": "0 0.95 0.5 0.2 0.2\n", "d.jpg": ""},
            "valid": {"c.jpg": "0 0.5 0.5 0.1\n"},
        },
        ROBOFLOW_YAML,
    )
    with pytest.raises(AnnotationError, match=r"a\.txt:1: unknown class 5"):
        load_dataset(tmp_path)
    with pytest.warns(AnnotationWarning):
        ds = load_dataset(tmp_path, skip_bad=True)
    # c.jpg skipped -> no val images left -> the train pool (b, d) is split instead
    by_name = {s.image_path.name: s for s in ds.train + ds.val}
    assert sorted(by_name) == ["b.jpg", "d.jpg"] and len(ds.val) == 1
    np.testing.assert_allclose(by_name["b.jpg"].boxes, [[85, 20, 100, 30]], atol=1e-4)  # clipped at x = 100
    assert len(by_name["d.jpg"].boxes) == 0


def test_yaml_fallback_parser_matches_formats(tmp_path: Path) -> None:
    assert _parse_simple_yaml(ROBOFLOW_YAML, tmp_path)["names"] == ["HexScrew", "PhillipsScrewHead"]
    block = "names:\n  0: hex_screw\n  1: hex_nut\n"
    assert _parse_simple_yaml(block, tmp_path)["names"] == {0: "hex_screw", 1: "hex_nut"}
    (tmp_path / "data.yaml").write_text("names:\n  - a\n  - b\nnc: 3\n")
    with pytest.raises(AnnotationError, match="nc = 3"):
        read_data_yaml(tmp_path / "data.yaml")


def make_coco(root: Path) -> None:
    for i in range(3):
        write_image(root / "images" / f"{i}.png")
    data = {
        "images": [{"id": i + 1, "file_name": f"{i}.png", "width": 64, "height": 48} for i in range(3)],
        "categories": [{"id": 1, "name": "hex_screw"}, {"id": 2, "name": "hex_nut"}],
        "annotations": [
            {"id": 1, "image_id": 1, "category_id": 2, "bbox": [5, 10, 20, 10], "iscrowd": 0, "area": 200},
            {"id": 2, "image_id": 1, "category_id": 1, "bbox": [30, 10, 8, 8], "iscrowd": 1, "area": 64},
            {"id": 3, "image_id": 2, "category_id": 1, "bbox": [60, 40, 10, 10], "iscrowd": 0, "area": 100},
        ],
    }
    (root / "annotations.json").write_text(json.dumps(data))


def test_coco_reader_and_round_trip(tmp_path: Path) -> None:
    make_coco(tmp_path)
    assert detect_format(tmp_path) == "coco"
    with pytest.warns(AnnotationWarning, match=r"annotations\.json \(image 1\.png\).*clipped"):
        ds = load_dataset(tmp_path, val_fraction=0.34)
    samples = sorted(ds.train + ds.val, key=lambda s: s.image_path.name)
    np.testing.assert_allclose(samples[0].boxes, [[5, 10, 25, 20]])
    assert samples[0].labels.tolist() == [1]
    np.testing.assert_allclose(samples[0].ignore, [[30, 10, 38, 18]])
    np.testing.assert_allclose(samples[1].boxes, [[60, 40, 64, 48]])
    coco = samples_to_coco(samples, ds.class_names)
    crowd = [a for a in coco["annotations"] if a["iscrowd"]]
    assert len(crowd) == 1 and crowd[0]["bbox"] == [30.0, 10.0, 8.0, 8.0]
    assert coco["annotations"][0]["category_id"] == 2


def test_split_is_seeded_nine_to_one() -> None:
    samples = [Sample(Path(f"{i}.png"), 10, 10, np.zeros((0, 4), np.float32), np.zeros(0, np.int64)) for i in range(50)]
    tr, va = split_samples(samples, 0.1, seed=1)
    assert len(va) == 5 and len(tr) == 45
    assert [s.image_path for s in split_samples(samples, 0.1, seed=1)[1]] == [s.image_path for s in va]
    assert [s.image_path for s in split_samples(samples, 0.1, seed=2)[1]] != [s.image_path for s in va]


def test_train_dataset_augmentation_keeps_boxes_valid(tmp_path: Path) -> None:
    make_coco(tmp_path)
    with pytest.warns(AnnotationWarning):
        ds = load_dataset(tmp_path, val_fraction=0.34)
    train = TrainDataset(ds.train + ds.val, 96, AugmentConfig(), seed=0)
    for epoch, mosaic in ((0, True), (1, False)):
        train.set_epoch(epoch, mosaic)
        for i in range(len(train)):
            img, boxes, labels, _ = train[i]
            assert img.shape == (3, 96, 96) and img.dtype == np.float32
            assert len(boxes) == len(labels)
            assert (boxes >= 0).all() and (boxes <= 96).all()
            assert ((boxes[:, 2:] - boxes[:, :2]) > 2).all()
    train.set_epoch(0, True)
    a, b = train[0], train[0]
    np.testing.assert_array_equal(a[0], b[0])  # deterministic per (seed, epoch, index)
    images, targets, _ = collate([train[0], train[1]])
    assert tuple(images.shape) == (2, 3, 96, 96) and targets[0]["boxes"].shape[1] == 4
    # without augmentation the letterboxed box is the original scaled by 96/64
    plain = TrainDataset(ds.train + ds.val, 96, AugmentConfig(flip_prob=0, hsv_prob=0), seed=0)
    plain.set_epoch(0, mosaic=False)
    name = plain.samples[0].image_path.name
    _, boxes, _, _ = plain[0]
    expected = {"0.png": [[7.5, 15, 37.5, 30]], "1.png": [[90, 60, 96, 72]], "2.png": np.zeros((0, 4))}[name]
    np.testing.assert_allclose(boxes.reshape(-1, 4), expected, atol=1e-4)
    ev_img, ev_boxes, _, info = EvalDataset(ds.train + ds.val, 96)[0]
    assert ev_img.shape == (3, 96, 96) and info["scale"] == pytest.approx(1.5)


def test_image_size_follows_exif_orientation_like_read_rgb(tmp_path: Path) -> None:
    from PIL import Image

    from activescrew.detection.data.dataset import read_rgb

    make_yolo(tmp_path, {"train": {"b.jpg": ""}}, ROBOFLOW_YAML)
    exif = Image.Exif()
    exif[0x0112] = 6  # stored 100 x 50 landscape, shown rotated 90 degrees: 50 x 100 portrait
    Image.fromarray(np.zeros((50, 100, 3), np.uint8)).save(tmp_path / "train" / "images" / "a.jpg", exif=exif)
    (tmp_path / "train" / "labels" / "a.txt").write_text("0 0.5 0.5 0.5 0.5\n")
    a = next(s for s in (lambda d: d.train + d.val)(load_dataset(tmp_path)) if s.image_path.name == "a.jpg")
    h, w = read_rgb(a.image_path).shape[:2]
    assert (w, h) == (50, 100)
    assert (a.width, a.height) == (w, h)  # the boxes live in the frame the network is shown
    np.testing.assert_allclose(a.boxes, [[12.5, 25, 37.5, 75]])


def test_voc_size_that_disagrees_with_the_image_is_warned_about(tmp_path: Path) -> None:
    make_voc(tmp_path, {"a.png": [("hex_screw", 6, 11, 25, 20, 0)], "b.png": []})
    xml = tmp_path / "Annotations" / "a.xml"
    swapped = "<width>48</width><height>64</height>"  # e.g. labelled on the image as stored, before EXIF rotation
    xml.write_text(xml.read_text().replace("<width>64</width><height>48</height>", swapped))
    with pytest.warns(AnnotationWarning, match=r"a\.png.*48x64 but the image is 64x48"):
        load_dataset(tmp_path)


@pytest.mark.parametrize("old, new", [
    ("<width>64</width>", "<width>inf</width>"),
    ("<height>48</height>", "<height>nan</height>"),
    ("<xmin>6</xmin>", "<xmin>nan</xmin>"),
])
def test_voc_non_finite_numbers_name_the_file(tmp_path: Path, old: str, new: str) -> None:
    make_voc(tmp_path, {"a.png": [("hex_screw", 6, 11, 25, 20, 0)], "b.png": []})
    xml = tmp_path / "Annotations" / "a.xml"
    xml.write_text(xml.read_text().replace(old, new))
    with pytest.raises(AnnotationError, match=r"a\.xml: <\w+> is not a finite number"):
        load_dataset(tmp_path)


def test_yolo_names_map_order_and_bad_yaml_fields(tmp_path: Path) -> None:
    path = tmp_path / "data.yaml"
    path.write_text("names: {'1': nut, '0': screw}\n")
    assert read_data_yaml(path) == ["screw", "nut"]
    eleven = ", ".join(f"'{i}': c{i}" for i in range(11))  # as strings '10' sorts before '2'
    path.write_text("names: {" + eleven + "}\n")
    assert read_data_yaml(path) == [f"c{i}" for i in range(11)]
    path.write_text("names: {0: screw, 2: nut}\n")  # index 1 missing: label 1 would silently become 'nut'
    with pytest.raises(AnnotationError, match=r"data\.yaml: 'names' indices must be 0\.\.1"):
        read_data_yaml(path)
    path.write_text("names: [a, b]\nnc: two\n")
    with pytest.raises(AnnotationError, match=r"data\.yaml: nc = 'two'"):
        read_data_yaml(path)
    path.write_bytes(b"\xff\xfe\x00names")
    with pytest.raises(AnnotationError, match=r"data\.yaml: cannot read as text"):
        read_data_yaml(path)


def test_yolo_unreadable_or_non_finite_label_files(tmp_path: Path) -> None:
    make_yolo(tmp_path, {"train": {"a.jpg": "0 0.5 0.5 0.2 0.2\n", "b.jpg": "", "c.jpg": ""}}, ROBOFLOW_YAML)
    (tmp_path / "train" / "labels" / "a.txt").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(AnnotationError, match=r"a\.txt: cannot read as text"):
        load_dataset(tmp_path)
    with pytest.warns(AnnotationWarning, match=r"skipped: .*a\.txt"):
        ds = load_dataset(tmp_path, skip_bad=True)
    assert sorted(s.image_path.name for s in ds.train + ds.val) == ["b.jpg", "c.jpg"]
    (tmp_path / "train" / "labels" / "a.txt").write_text("0 nan 0.5 0.2 0.2\n")
    with pytest.raises(AnnotationError, match=r"a\.txt:1: not finite"):
        load_dataset(tmp_path)


def _coco_edit(root: Path, edit) -> None:  # type: ignore[no-untyped-def]
    make_coco(root)
    data = json.loads((root / "annotations.json").read_text())
    edit(data)
    (root / "annotations.json").write_text(json.dumps(data))


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["annotations"][0].pop("bbox"), r"annotation 1 \(image 0\.png\) has no 'bbox'"),
    (lambda d: d["annotations"][0].update(bbox=[1, 2, 3]), r"annotation 1 .*'bbox' of 4"),
    (lambda d: d["annotations"][0].update(bbox=[1, 2, None, 4]), r"annotation 1 .*'bbox' of 4"),
    (lambda d: d["annotations"][0].pop("image_id"), r"annotation 1 has no 'image_id'"),
    (lambda d: d["annotations"][0].pop("category_id"), r"annotation 1 .*has no 'category_id'"),
    (lambda d: d["annotations"].append(5), r"annotation 3 is not an object"),
    (lambda d: d["annotations"][0].update(image_id=99), r"annotation 1 refers to image_id 99"),
    (lambda d: d["images"][0].pop("file_name"), r"image 1 has no 'file_name'"),
    (lambda d: d["images"][0].pop("id"), r"image 0 has no 'id'"),
    (lambda d: d["images"][0].update(id="a"), r"image 0 has a non-integer 'id'"),
    (lambda d: d["images"][1].update(id=1), r"duplicate image ids \[1\]"),
    (lambda d: d["categories"][0].pop("id"), r"category .* has no 'id'"),
    (lambda d: d["categories"][0].pop("name"), r"category 1 has no 'name'"),
    (lambda d: d["categories"][1].update(id=1), r"duplicate category ids"),
    (lambda d: d.update(categories=[], annotations=[]), r"'categories' is empty"),
])
@pytest.mark.filterwarnings("ignore::activescrew.detection.data.common.AnnotationWarning")
def test_coco_malformed_fields_name_the_file_and_field(tmp_path: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    _coco_edit(tmp_path, edit)
    with pytest.raises(AnnotationError, match=r"annotations\.json: " + message):
        load_dataset(tmp_path)


@pytest.mark.filterwarnings("ignore:.*clipped:activescrew.detection.data.common.AnnotationWarning")
def test_coco_skip_bad_drops_annotations_of_unknown_images_and_bad_files(tmp_path: Path) -> None:
    _coco_edit(tmp_path, lambda d: d["annotations"][0].update(image_id=99))
    with pytest.warns(AnnotationWarning, match="refers to image_id 99"):
        ds = load_dataset(tmp_path, skip_bad=True, val_fraction=0.34)
    assert len(ds.train + ds.val) == 3
    (tmp_path / "annotations.json").write_text("[]")
    with pytest.raises(AnnotationError, match=r"annotations\.json: expected a JSON object"):
        load_dataset(tmp_path)
    (tmp_path / "annotations.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(AnnotationError, match=r"annotations\.json: cannot read COCO JSON"):
        load_dataset(tmp_path)


def test_ignore_regions_keep_their_class_through_to_the_evaluation(tmp_path: Path) -> None:
    from activescrew.detection.evaluate import coco_map

    # a difficult hex_nut (VOC) is an ignore region for hex_nut detections only, as COCO's iscrowd
    make_voc(tmp_path, {"a.png": [("hex_nut", 6, 11, 25, 20, 0), ("hex_nut", 31, 21, 50, 40, 1)], "b.png": []})
    ds = load_dataset(tmp_path, val_fraction=0.5)
    a = next(s for s in ds.train + ds.val if s.image_path.name == "a.png")
    coco = samples_to_coco([a], ds.class_names)
    crowd = [x for x in coco["annotations"] if x["iscrowd"]]
    assert [x["category_id"] for x in crowd] == [2]  # hex_nut, not hex_screw
    preds = [{"image_id": 1, "category_id": 2, "bbox": [5.0, 10.0, 20.0, 10.0], "score": 0.9},
             {"image_id": 1, "category_id": 2, "bbox": [30.0, 20.0, 20.0, 20.0], "score": 0.8}]
    m = coco_map(coco, preds)
    assert m["precision"] == 1.0 and m["recall"] == 1.0  # the detection of the difficult nut is not a false positive

    make_coco(tmp_path / "coco")  # its crowd annotation is category 1 = hex_screw; make it a hex_nut one
    data = json.loads((tmp_path / "coco" / "annotations.json").read_text())
    data["annotations"][1]["category_id"] = 2
    (tmp_path / "coco" / "annotations.json").write_text(json.dumps(data))
    with pytest.warns(AnnotationWarning):
        ds = load_dataset(tmp_path / "coco", val_fraction=0.34)
    first = next(s for s in ds.train + ds.val if s.image_path.name == "0.png")
    crowd = [x for x in samples_to_coco([first], ds.class_names)["annotations"] if x["iscrowd"]]
    assert [x["category_id"] for x in crowd] == [2]


def test_yolo_folder_with_only_a_valid_or_test_split_can_be_read(tmp_path: Path) -> None:
    # e.g. a held-out folder to evaluate on: its images are split like a flat folder's, not lost
    for split in ("valid", "test"):
        root = tmp_path / split
        make_yolo(root, {split: {f"{i}.jpg": "0 0.5 0.5 0.2 0.2\n" for i in range(4)}}, ROBOFLOW_YAML)
        ds = load_dataset(root, val_fraction=0.25)
        assert len(ds.train) == 3 and len(ds.val) == 1


def _roboflow_coco(folder: Path, n_images: int, categories: list[dict], stem: str) -> None:
    for i in range(n_images):
        write_image(folder / f"{stem}{i}_jpg.rf.{i:04x}.jpg")
    data = {
        "images": [{"id": i, "file_name": f"{stem}{i}_jpg.rf.{i:04x}.jpg", "width": 64, "height": 48}
                   for i in range(n_images)],
        "categories": categories,
        "annotations": [{"id": i, "image_id": i, "category_id": 1 + i % 2, "bbox": [5, 5, 10, 10], "iscrowd": 0}
                        for i in range(n_images)],
    }
    (folder / "_annotations.coco.json").write_text(json.dumps(data))


ROBOFLOW_CATEGORIES = [
    {"id": 0, "name": "screws-abc", "supercategory": "none"},
    {"id": 1, "name": "HexScrew", "supercategory": "screws-abc"},
    {"id": 2, "name": "PhillipsScrewHead", "supercategory": "screws-abc"},
]


def test_roboflow_coco_export_is_read_with_its_splits_and_without_the_dataset_category(tmp_path: Path) -> None:
    _roboflow_coco(tmp_path / "train", 4, ROBOFLOW_CATEGORIES, "a")
    _roboflow_coco(tmp_path / "valid", 2, ROBOFLOW_CATEGORIES, "b")
    _roboflow_coco(tmp_path / "test", 1, ROBOFLOW_CATEGORIES, "c")
    assert detect_format(tmp_path) == "coco"
    with pytest.warns(AnnotationWarning, match=r"\['screws-abc'\] only group other categories"):
        ds = load_dataset(tmp_path)
    assert ds.class_names == ["HexScrew", "PhillipsScrewHead"]
    assert len(ds.train) == 4 and len(ds.val) == 2  # the export's own split, not a 9:1 one
    assert all(s.image_path.parent.name == "valid" for s in ds.val)
    by_name = {s.image_path.name: s for s in ds.train}
    assert by_name["a0_jpg.rf.0000.jpg"].labels.tolist() == [0]  # category 1 (HexScrew) -> class 0
    assert by_name["a1_jpg.rf.0001.jpg"].labels.tolist() == [1]  # category 2 -> class 1


def test_roboflow_coco_splits_with_other_categories_are_refused(tmp_path: Path) -> None:
    _roboflow_coco(tmp_path / "train", 3, ROBOFLOW_CATEGORIES, "a")
    other = [*ROBOFLOW_CATEGORIES[:2], {"id": 2, "name": "Torx", "supercategory": "screws-abc"}]
    _roboflow_coco(tmp_path / "valid", 2, other, "b")
    with pytest.warns(AnnotationWarning), pytest.raises(AnnotationError, match=r"valid/_annotations\.coco\.json.*Torx"):
        load_dataset(tmp_path)


def test_a_used_or_childless_category_is_kept(tmp_path: Path) -> None:
    # a category that labels something stays, even if others name it as their supercategory
    cats = [{"id": 1, "name": "screw", "supercategory": "none"}, {"id": 2, "name": "hex", "supercategory": "screw"}]
    _roboflow_coco(tmp_path, 4, cats, "a")
    ds = load_dataset(tmp_path)
    assert ds.class_names == ["screw", "hex"]


def test_several_folders_are_joined_each_split_on_its_own(tmp_path: Path) -> None:
    # a COCO folder (ids 1 = hex_screw, 2 = hex_nut) and a LabelImg folder whose classes.txt lists the
    # classes the other way round: VOC labels go by name, so its nut is still class 1
    make_coco(tmp_path / "coco")
    make_voc(tmp_path / "voc", {f"{i}.png": [("hex_nut", 5, 5, 20, 15, 0)] for i in range(4)})
    (tmp_path / "voc" / "classes.txt").write_text("hex_nut\nhex_screw\n")
    data, formats = load_datasets([tmp_path / "coco", tmp_path / "voc"], val_fraction=0.25, seed=0)
    assert formats == ["coco", "voc"] and data.class_names == ["hex_screw", "hex_nut"]
    coco, voc = load_dataset(tmp_path / "coco", val_fraction=0.25), load_dataset(tmp_path / "voc", val_fraction=0.25)
    assert [s.image_path for s in data.train] == [s.image_path for s in coco.train + voc.train]
    assert [s.image_path for s in data.val] == [s.image_path for s in coco.val + voc.val]
    assert len(voc.val) == 1  # each folder keeps its own 9:1-style share
    voc_labels = {int(label) for s in data.train + data.val if s.image_path.parent.name == "JPEGImages"
                  for label in s.labels}
    assert voc_labels == {1}


def test_joined_folders_must_number_the_classes_alike(tmp_path: Path) -> None:
    make_coco(tmp_path / "a")
    make_coco(tmp_path / "b")
    doc = json.loads((tmp_path / "b" / "annotations.json").read_text())
    doc["categories"] = [{"id": 1, "name": "hex_nut"}, {"id": 2, "name": "hex_screw"}]
    (tmp_path / "b" / "annotations.json").write_text(json.dumps(doc))
    with pytest.raises(AnnotationError, match=r"b/annotations\.json: categories \['hex_nut', 'hex_screw'\] differ"):
        load_datasets([tmp_path / "a", tmp_path / "b"])
    with pytest.raises(ValueError, match="no dataset folder"):
        load_datasets([])
    with pytest.raises(FileNotFoundError, match="missing"):
        load_datasets([tmp_path / "a", tmp_path / "missing"])
