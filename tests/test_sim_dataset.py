"""Synthetic dataset writer: COCO loads with pycocotools, VOC parses and agrees, determinism, crowd flags."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from defusedxml import ElementTree

pytest.importorskip("mujoco")

from activescrew.cli import main  # noqa: E402
from activescrew.geometry.camera import Intrinsics  # noqa: E402
from activescrew.sim.dataset import DatasetConfig, write_dataset  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("simds")
    rc = main(["sim", "dataset", "--out", str(out), "--images", "4", "--seed", "3", "--views", "mixed",
               "--img-size", "320x240", "--images-per-pack", "2", "--no-shadows"])
    assert rc == 0
    return out


def test_layout_and_depth_png(dataset: Path) -> None:
    names = sorted(p.name for p in (dataset / "images").glob("*.png"))
    assert names == [f"{i:06d}.png" for i in range(4)]
    assert sorted(p.name for p in (dataset / "depth").glob("*.png")) == names
    assert len(list((dataset / "Annotations").glob("*.xml"))) == 4
    rgb = cv2.imread(str(dataset / "images" / names[0]), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(dataset / "depth" / names[0]), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (240, 320, 3)
    assert depth.dtype == np.uint16 and depth.shape == (240, 320)
    valid = depth[depth > 0]
    assert valid.size > 0.5 * depth.size and valid.min() >= 150 and valid.max() < 1500  # mm


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools' own numpy 2 warning
def test_coco_loads_with_pycocotools(dataset: Path) -> None:
    from pycocotools import mask as mask_utils
    from pycocotools.coco import COCO

    coco = COCO(str(dataset / "annotations.json"))
    assert {c["id"]: c["name"] for c in coco.loadCats(coco.getCatIds())} == {1: "hex_screw", 2: "hex_nut"}
    anns = coco.loadAnns(coco.getAnnIds())
    assert len(anns) > 10
    for a in anns:
        x, y, w, h = a["bbox"]
        assert w > 0 and h > 0 and x >= 0 and y >= 0 and x + w <= 320 and y + h <= 240
        m = mask_utils.decode(a["segmentation"])
        ys, xs = np.nonzero(m)
        assert (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) == (x, y, x + w, y + h)
        assert m.sum() == a["area"]
        assert a["iscrowd"] == int(a["visible_fraction"] < 0.3)


def test_voc_matches_coco(dataset: Path) -> None:
    coco = json.loads((dataset / "annotations.json").read_text())
    by_image: dict[int, list[dict]] = {}
    for a in coco["annotations"]:
        by_image.setdefault(a["image_id"], []).append(a)
    for img in coco["images"]:
        root = ElementTree.parse(str(dataset / "Annotations" / img["file_name"].replace(".png", ".xml"))).getroot()
        assert root.findtext("filename") == img["file_name"]
        assert int(root.findtext("size/width")) == 320 and int(root.findtext("size/height")) == 240
        voc = sorted(
            (o.findtext("name"), int(o.findtext("bndbox/xmin")) - 1, int(o.findtext("bndbox/ymin")) - 1,
             int(o.findtext("bndbox/xmax")), int(o.findtext("bndbox/ymax")), int(o.findtext("difficult")))
            for o in root.findall("object")
        )
        names = {c["id"]: c["name"] for c in coco["categories"]}
        ref = sorted(
            (names[a["category_id"]], a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2],
             a["bbox"][1] + a["bbox"][3], a["iscrowd"])
            for a in by_image.get(img["id"], [])
        )
        assert voc == ref


def test_project_voc_reader_reads_it(dataset: Path) -> None:
    voc = pytest.importorskip("activescrew.detection.data.voc")
    samples = voc.read_voc(dataset, ["hex_screw", "hex_nut"])
    assert len(samples) == 4
    coco = json.loads((dataset / "annotations.json").read_text())
    n_plain = sum(1 for a in coco["annotations"] if not a["iscrowd"])
    assert sum(len(s.boxes) for s in samples) == n_plain


def test_cameras_json(dataset: Path) -> None:
    intr = Intrinsics.from_json(dataset / "cameras.json")
    assert intr == Intrinsics.d435(320, 240)
    cams = json.loads((dataset / "cameras.json").read_text())
    assert cams["depth_scale"] == 0.001
    assert [f["file_name"] for f in cams["frames"]] == [f"{i:06d}.png" for i in range(4)]
    for f in cams["frames"]:
        T = np.array(f["T_base_camera"])
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6)
        assert f["view"] in ("top", "oblique")


def test_top_views_are_aligned_and_deterministic(tmp_path: Path) -> None:
    cfg = DatasetConfig(images=2, seed=9, views="top", width=320, height=240, shadows=False)
    write_dataset(tmp_path / "a", cfg)
    write_dataset(tmp_path / "b", cfg)
    for rel in ("annotations.json", "cameras.json", "images/000001.png", "depth/000001.png",
                "Annotations/000000.xml"):
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    cams = json.loads((tmp_path / "a" / "cameras.json").read_text())
    coco = json.loads((tmp_path / "a" / "annotations.json").read_text())
    for image_id, frame in enumerate(cams["frames"], start=1):
        z = np.array(frame["T_base_camera"])[:3, 2]
        axes = [np.array(a["axis_base"]) for a in coco["annotations"] if a["image_id"] == image_id]
        # a top view looks (nearly) straight down some screw's axis
        assert max(float(-z @ a) for a in axes) > np.cos(np.radians(6.5))


def test_oblique_range_and_top_fraction(tmp_path: Path) -> None:
    cfg = DatasetConfig(images=3, seed=4, views="mixed", top_fraction=0.0, oblique_deg=(60.0, 66.0),
                        width=320, height=240, shadows=False)
    write_dataset(tmp_path, cfg)
    cams = json.loads((tmp_path / "cameras.json").read_text())
    coco = json.loads((tmp_path / "annotations.json").read_text())
    assert [f["view"] for f in cams["frames"]] == ["oblique"] * 3  # no top views at a top fraction of 0
    for image_id, frame in enumerate(cams["frames"], start=1):
        T = np.array(frame["T_base_camera"])
        z, origin = T[:3, 2], T[:3, 3]
        anns = [a for a in coco["annotations"] if a["image_id"] == image_id]
        # the view is aimed at one screw's top centre: the annotation nearest the optical axis
        offsets = [np.array(a["position_base_m"]) - origin for a in anns]
        off_axis = [float(np.linalg.norm(v - (v @ z) * z)) for v in offsets]
        aimed = anns[int(np.argmin(off_axis))]
        assert min(off_axis) < 0.02
        angle = np.degrees(np.arccos(float(-z @ np.array(aimed["axis_base"]))))
        assert 59.0 < angle < 67.0


@pytest.mark.parametrize("field, value", [("oblique_deg", (50.0, 40.0)), ("oblique_deg", (10.0, 90.0)),
                                          ("top_fraction", 1.5)])
def test_bad_view_settings_are_refused(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        DatasetConfig(**{field: value})  # type: ignore[arg-type]


def test_preview_montage(tmp_path: Path) -> None:
    from activescrew.sim.config import RenderConfig, SimConfig
    from activescrew.sim.preview import write_montage

    cfg = SimConfig(width=320, height=240, render=RenderConfig(shadows=False))
    path = write_montage(tmp_path / "m.png", seed=1, tiles=2, tile_width=160, boxes=True, config=cfg)
    img = cv2.imread(str(path))
    assert img.shape == (120, 320, 3)
    assert img.std() > 10  # a rendered scene, not a blank canvas


def test_cli_refuses_a_reversed_oblique_range(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="oblique_deg"):
        main(["sim", "dataset", "--out", str(tmp_path / "ds"), "--images", "1", "--oblique-deg", "70", "60"])
    assert not (tmp_path / "ds").exists()  # refused before anything is written


def test_an_existing_dataset_is_never_written_over(tmp_path: Path) -> None:
    cfg = DatasetConfig(images=2, seed=1, width=320, height=240, shadows=False)
    write_dataset(tmp_path / "ds", cfg)
    before = {p: p.read_bytes() for p in (tmp_path / "ds").rglob("*") if p.is_file()}
    # a smaller, different dataset into the same folder would leave the old VOC files beside the new COCO
    with pytest.raises(FileExistsError, match="ds"):
        write_dataset(tmp_path / "ds", DatasetConfig(images=1, seed=2, width=320, height=240, shadows=False))
    with pytest.raises(SystemExit, match="already exists"):
        main(["sim", "dataset", "--out", str(tmp_path / "ds"), "--images", "1", "--seed", "2",
              "--img-size", "320x240", "--no-shadows"])
    assert {p: p.read_bytes() for p in (tmp_path / "ds").rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no staging folder left behind


def test_an_interrupted_run_leaves_no_partial_dataset(tmp_path: Path) -> None:
    def interrupt(_: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_dataset(tmp_path / "ds", DatasetConfig(images=2, width=320, height=240, shadows=False), interrupt)
    # nothing a reader could take for a dataset (VOC XML without annotations.json), no staging folder
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, text", [(["--img-size", "100x100"], "image size 100x100"),
                                        (["--crowd-below", "1.5"], "visible_fraction_threshold")])
def test_cli_refuses_bad_size_and_crowd_threshold_before_writing(tmp_path: Path, args: list[str], text: str) -> None:
    with pytest.raises(SystemExit, match=text):
        main(["sim", "dataset", "--out", str(tmp_path / "ds"), "--images", "1", *args])
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize("args, text", [(["--tiles", "0"], "--tiles"), (["--tile-width", "0"], "--tile-width")])
def test_preview_refuses_bad_tiles(tmp_path: Path, args: list[str], text: str) -> None:
    with pytest.raises(SystemExit, match=text):
        main(["sim", "preview", "--out", str(tmp_path / "m.png"), *args])
    assert not (tmp_path / "m.png").exists()


def test_truth_labeller_labels_the_frame_just_captured(tmp_path: Path) -> None:
    from activescrew.detection.data.voc import read_voc_file
    from activescrew.sim import SimCell
    from activescrew.sim.config import SimConfig
    from activescrew.sim.dataset import truth_labeller
    from activescrew.sim.pack import CLASS_NAMES

    with SimCell(12, SimConfig(width=320, height=240, visible_fraction_threshold=0.5)) as cell:
        label = truth_labeller(cell)
        cell.teleport_camera(cell.oblique_start_pose(0, np.random.default_rng(4)))
        frame = cell.capture()
        truths = [t for t in cell.ground_truth() if t.box_xyxy is not None and t.visible_pixels >= 6]
        xml = label(frame, "000001.png")
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "000001.png"), frame.rgb[:, :, ::-1])
    (tmp_path / "000001.xml").write_text(xml)
    sample = read_voc_file(tmp_path / "000001.xml", CLASS_NAMES, [tmp_path / "images"])
    assert (sample.width, sample.height) == (320, 240)
    clear = [t for t in truths if t.visible_fraction >= 0.5]
    crowd = [t for t in truths if t.visible_fraction < 0.5]
    assert clear and crowd  # the cell's own crowd threshold splits them
    for kept, boxes, labels in ((clear, sample.boxes, sample.labels), (crowd, sample.ignore, sample.ignore_labels)):
        want = np.array([[round(v) for v in t.box_xyxy] for t in kept], np.float32)
        order = np.lexsort(want.T[::-1])
        got_order = np.lexsort(np.asarray(boxes).T[::-1])
        np.testing.assert_array_equal(np.asarray(boxes)[got_order], want[order])
        np.testing.assert_array_equal(np.asarray(labels)[got_order], np.array([t.class_id for t in kept])[order])
