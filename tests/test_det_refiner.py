import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from activescrew.detection.refiner import (
    BoxRefiner,
    RefinerConfig,
    apply_offsets,
    build_box_refiner,
    crop_rgbd,
    load_refiner,
    save_refiner,
)
from activescrew.detection.refiner_config import RefinerTrainConfig
from activescrew.detection.refiner_train import _flip, read_rgbd_dataset, target_offsets, train_refiner

SMALL = RefinerConfig(crop_px=16, widths=(8, 8, 8), hidden=16)


def disc_scene(cx, cy, r, size=(64, 80), depth_m=0.3, height_m=0.004):
    """Grey image with a bright disc raised height_m above a flat surface at depth_m; its box (edge px)."""
    h, w = size
    rgb = np.full((h, w, 3), 60, np.uint8)
    cv2.circle(rgb, (cx, cy), r, (200, 200, 200), -1)
    depth = np.full((h, w), depth_m, np.float32)
    mask = np.zeros((h, w), np.uint8)
    cv2.circle(mask, (cx, cy), r, 1, -1)
    depth[mask > 0] -= height_m
    ys, xs = np.nonzero(mask)
    return rgb, depth, np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)


def test_crop_places_the_box_where_the_context_says_and_marks_raised_depth():
    rgb = np.full((60, 80, 3), 50, np.uint8)
    rgb[20:36, 30:46] = 220  # a 16 x 16 px square with edges at x 30..46, y 20..36
    depth = np.full((60, 80), 0.3, np.float32)
    depth[20:36, 30:46] = 0.295
    depth[0:5, :] = 0.0  # a hole far from the box
    cfg = RefinerConfig(crop_px=32, context=0.5)  # crop spans 2 x the box: box at crop px 8..24
    crop = crop_rgbd(rgb, depth, [[30, 20, 46, 36]], cfg)[0]
    assert crop.shape == (5, 32, 32)
    bright = crop[0] > 0
    ys, xs = np.nonzero(bright)
    assert (xs.min(), xs.max() + 1, ys.min(), ys.max() + 1) == (8, 24, 8, 24)
    assert np.all(crop[3][bright] > 0.5) and np.allclose(crop[3][~bright], 0.0)
    assert np.all(crop[4] == 1.0)
    # a box at the border: outside the image is colour 0 and depth invalid
    edge = crop_rgbd(rgb, depth, [[0, 0, 16, 16]], cfg)[0]
    assert edge[4, :8].sum() == 0 and edge[4, 8:, 8:].min() == 0  # the hole rows are invalid too


def test_crop_rejects_bad_input_with_the_shapes():
    rgb = np.zeros((10, 10, 3), np.uint8)
    with pytest.raises(ValueError, match="depth"):
        crop_rgbd(rgb, np.zeros((9, 10)), [[0, 0, 5, 5]])
    with pytest.raises(ValueError, match="uint8"):
        crop_rgbd(rgb.astype(float), np.zeros((10, 10)), [[0, 0, 5, 5]])


def test_mirroring_the_image_mirrors_the_crop_and_the_targets():
    rgb, depth, truth = disc_scene(33, 30, 7)
    box = truth + np.array([-2.0, 1.0, 3.0, -1.0])
    w = rgb.shape[1]
    mirror = lambda b: np.array([w - b[2], b[1], w - b[0], b[3]])  # noqa: E731
    crop = torch.from_numpy(crop_rgbd(rgb, depth, [box], SMALL))
    rgb_m, depth_m = np.ascontiguousarray(rgb[:, ::-1]), depth[:, ::-1].copy()
    crop_m = torch.from_numpy(crop_rgbd(rgb_m, depth_m, [mirror(box)], SMALL))
    y = target_offsets(torch.tensor(np.array([box])), torch.tensor(np.array([truth])))
    y_m = target_offsets(torch.tensor(np.array([mirror(box)])), torch.tensor(np.array([mirror(truth)])))
    flipped_crop, flipped_y = _flip(crop, y, horizontal=True)
    assert torch.allclose(flipped_crop, crop_m, atol=1e-5)
    assert torch.allclose(flipped_y, y_m)
    # and the targets really move the box onto the truth
    assert np.allclose(apply_offsets(torch.tensor(np.array([box])), y, 0.5).numpy(), [truth])


def test_offsets_are_clamped_and_edges_stay_ordered():
    boxes = torch.tensor([[10.0, 10.0, 30.0, 20.0]])
    assert torch.equal(apply_offsets(boxes, torch.zeros(1, 4), 0.5), boxes)
    big = apply_offsets(boxes, torch.tensor([[5.0, 0.0, 0.0, 0.0]]), 0.5)
    assert torch.allclose(big, torch.tensor([[20.0, 10.0, 30.0, 20.0]]))  # x1 moved by at most 0.5 x 20 px
    crossed = apply_offsets(boxes, torch.tensor([[0.5, 0.0, -0.5, 0.0]]), 0.5)
    assert crossed[0, 0] <= crossed[0, 2]


def test_saved_refiner_loads_to_the_same_outputs_without_pickle(tmp_path):
    torch.manual_seed(0)
    net = build_box_refiner(SMALL)
    save_refiner(tmp_path / "r", net, {"note": "test"})
    loaded, meta = load_refiner(tmp_path / "r.safetensors")
    assert meta["note"] == "test" and meta["config"]["crop_px"] == 16
    x = torch.randn(3, 5, 16, 16)
    net.eval()
    assert torch.equal(net(x), loaded(x))
    rgb, depth, truth = disc_scene(30, 30, 6)
    out = BoxRefiner(loaded).refine(rgb, depth, [truth, truth + 1])
    assert out.shape == (2, 4) and out.dtype == np.float32
    assert BoxRefiner(loaded).refine(rgb, depth, np.zeros((0, 4))).shape == (0, 4)
    # two passes refine the once-refined boxes again; the checkpoint's "passes" sets the default
    once = BoxRefiner(loaded).refine(rgb, depth, [truth])
    twice = BoxRefiner(loaded, passes=2).refine(rgb, depth, [truth])
    assert np.allclose(twice, BoxRefiner(loaded).refine(rgb, depth, once))
    save_refiner(tmp_path / "r2", net, {"passes": 2})
    assert BoxRefiner.from_checkpoint(tmp_path / "r2").passes == 2
    with pytest.raises(ValueError, match="passes"):
        BoxRefiner(loaded, passes=0)
    meta_path = tmp_path / "r.json"
    meta_path.write_text(json.dumps({**meta, "format": "activescrew-yolox"}))
    with pytest.raises(ValueError, match="box refiner"):
        load_refiner(tmp_path / "r")
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_refiner(tmp_path / "missing")


def write_disc_dataset(root, n, seed):
    """A simulator-format folder of raised discs (images/, depth/, annotations.json, cameras.json)."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    images, annotations = [], []
    for i in range(n):
        rgb, depth, box = disc_scene(int(rng.integers(20, 60)), int(rng.integers(20, 44)), int(rng.integers(5, 9)))
        name = f"{i:06d}.png"
        cv2.imwrite(str(root / "images" / name), rgb[:, :, ::-1])
        cv2.imwrite(str(root / "depth" / name), np.round(depth / 0.001).astype(np.uint16))
        images.append({"id": i + 1, "file_name": name, "width": 80, "height": 64})
        x1, y1, x2, y2 = box
        annotations.append({"id": i + 1, "image_id": i + 1, "category_id": 1, "bbox": [x1, y1, x2 - x1, y2 - y1],
                            "visible_fraction": 1.0})
    (root / "annotations.json").write_text(json.dumps({"images": images, "annotations": annotations}))
    (root / "cameras.json").write_text(json.dumps({"fx": 100, "fy": 100, "cx": 40, "cy": 32, "depth_scale": 0.001}))


class BiasedDiscDetector:
    """Finds the bright disc and returns its box with a fixed error (x2 + 4 px, y1 - 3 px)."""

    def detect(self, rgb):
        ys, xs = np.nonzero(rgb[..., 0] > 128)
        box = np.array([[xs.min(), ys.min() - 3.0, xs.max() + 1 + 4.0, ys.max() + 1]], np.float32)
        return SimpleNamespace(boxes_xyxy=box, scores=np.ones(1, np.float32), labels=np.zeros(1, np.int64))


def test_training_learns_the_detectors_error_and_resumes_exactly(tmp_path):
    write_disc_dataset(tmp_path / "train", 48, seed=0)
    write_disc_dataset(tmp_path / "val", 12, seed=1)
    cfg = RefinerTrainConfig(
        data=(str(tmp_path / "train"),), val_data=(str(tmp_path / "val"),), out=str(tmp_path / "run"),
        epochs=12, batch_size=8, lr=3e-3, refiner=SMALL, threads=1,
    )
    detector = BiasedDiscDetector()
    metrics = train_refiner(cfg, detector=detector, progress=False)
    assert metrics["samples"] == 12
    assert metrics["mean_iou_before"] < 0.75
    assert metrics["mean_iou_after"] > metrics["mean_iou_before"] + 0.1
    assert (tmp_path / "run" / "best.safetensors").is_file() and (tmp_path / "run" / "history.csv").is_file()

    # killed after epoch 3, then resumed: the same weights as the uninterrupted run
    from dataclasses import replace

    short = replace(cfg, out=str(tmp_path / "run2"))
    train_refiner(short, detector=detector, progress=False, stop_after_epoch=2)
    again = train_refiner(short, resume=tmp_path / "run2", detector=detector, progress=False)
    a, _ = load_refiner(tmp_path / "run" / "last")
    b, _ = load_refiner(tmp_path / "run2" / "last")
    assert again["epoch"] == 12
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb), ka


def test_dataset_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="annotations.json"):
        read_rgbd_dataset(tmp_path, 0.3)
    write_disc_dataset(tmp_path / "d", 2, seed=0)
    (tmp_path / "d" / "depth" / "000001.png").unlink()
    with pytest.raises(FileNotFoundError, match="000001.png"):
        read_rgbd_dataset(tmp_path / "d", 0.3)


def test_cli_names_what_is_missing(tmp_path):
    from activescrew.cli import main

    with pytest.raises(SystemExit, match="--data"):
        main(["train-refiner"])
    with pytest.raises(SystemExit, match="annotations.json"):
        main(["train-refiner", "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    with pytest.raises(SystemExit, match="config.json"):
        main(["train-refiner", "--resume", str(tmp_path / "nothing")])
