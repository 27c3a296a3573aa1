import json
from dataclasses import replace
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from activescrew.active.loop import detect_frame
from activescrew.detection.detector import DetectionResult
from activescrew.detection.verifier import (
    DetectionVerifier,
    VerifiedDetector,
    box_features,
    build_verifier,
    load_verifier,
    save_verifier,
)
from activescrew.detection.verifier_config import VerifierConfig, VerifierTrainConfig
from activescrew.detection.verifier_train import average_precision, build_verifier_samples, train_verifier
from activescrew.geometry.camera import Intrinsics
from activescrew.hardware.interfaces import RGBDFrame

SMALL = VerifierConfig(crop_px=16, widths=(8, 8, 8), hidden=16)


def result(boxes, scores, names):
    labels = np.array([SMALL.class_names.index(n) for n in names], np.int64)
    return DetectionResult(np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(scores, np.float32), labels,
                           list(names))


def constant_verifier(logits):
    """A verifier whose output ignores its input: the given logits (background, hex_screw, hex_nut)."""
    net = build_verifier(SMALL)
    last = net.head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor(logits, dtype=torch.float32))
    return DetectionVerifier(net.eval())


def test_box_features_are_score_log_size_and_class():
    f = box_features([0.7, 0.2], [[0, 0, 20, 10], [5, 5, 6, 6]], [1, 0], 2)
    assert f.shape == (2, 5)
    assert np.allclose(f[0], [0.7, np.log(20) / 3 - 1, np.log(10) / 3 - 1, 0, 1])
    assert np.allclose(f[1, 1:3], [-1, -1]) and np.allclose(f[1, 3:], [1, 0])
    with pytest.raises(ValueError, match="labels"):
        box_features([0.5], [[0, 0, 1, 1]], [2], 2)
    with pytest.raises(ValueError, match="2 scores"):
        box_features([0.5, 0.5], [[0, 0, 1, 1]], [0], 2)


def test_verify_takes_the_verifiers_class_and_probability_and_drops_the_unlikely():
    rgb, depth = np.full((40, 40, 3), 90, np.uint8), np.full((40, 40), 0.3, np.float32)
    dets = result([[2, 2, 12, 12], [20, 20, 30, 30]], [0.9, 0.3], ["hex_screw", "hex_screw"])
    # background 0, hex_screw 0, hex_nut 2: every box becomes a nut with p = e^2 / (2 + e^2) = 0.79
    out = constant_verifier([0.0, 0.0, 2.0]).verify(rgb, depth, dets)
    p = np.exp(2.0) / (2 + np.exp(2.0))
    assert out.class_names == ["hex_nut", "hex_nut"] and np.array_equal(out.labels, [1, 1])
    assert np.allclose(out.scores, p) and np.array_equal(out.boxes_xyxy, dets.boxes_xyxy)
    # a background-heavy verifier drops every box; the threshold decides
    assert len(constant_verifier([3.0, 0.0, 0.0]).verify(rgb, depth, dets)) == 0
    assert len(constant_verifier([3.0, 0.0, 0.0]).verify(rgb, depth, dets, keep_threshold=0.04)) == 2
    empty = constant_verifier([0.0, 0.0, 2.0]).verify(rgb, depth, result(np.zeros((0, 4)), [], []))
    assert len(empty) == 0 and empty.boxes_xyxy.shape == (0, 4)
    other = SimpleNamespace(boxes_xyxy=np.zeros((1, 4)), scores=np.ones(1), class_names=["phillips"])
    with pytest.raises(ValueError, match="phillips"):
        constant_verifier([0.0, 0.0, 2.0]).probabilities(rgb, depth, other)


def test_verified_detector_needs_depth_and_the_loop_passes_it():
    seen = {}

    class Recorder:
        def detect(self, rgb):
            seen["rgb"] = rgb.shape
            return result([[2, 2, 12, 12]], [0.9], ["hex_screw"])

    verified = VerifiedDetector(Recorder(), constant_verifier([0.0, 2.0, 0.0]))
    rgb, depth = np.full((40, 40, 3), 90, np.uint8), np.full((40, 40), 0.3, np.float32)
    with pytest.raises(TypeError, match="depth"):
        verified.detect(rgb)
    frame = RGBDFrame(rgb=rgb, depth_m=depth, intrinsics=Intrinsics(width=40, height=40, fx=50, fy=50, cx=20, cy=20))
    d = detect_frame(verified, frame)
    # the detector's class and score stay; the verdict comes beside them
    assert d.class_names == ["hex_screw"] and d.scores[0] == pytest.approx(0.9)
    assert d.verified is not None and d.verified[0][0] == "hex_screw"
    assert d.verified[0][1] == pytest.approx(np.exp(2) / (2 + np.exp(2)), abs=1e-6)
    plain = detect_frame(Recorder(), frame)
    assert plain.scores[0] == pytest.approx(0.9) and plain.verified is None


def test_saved_verifier_loads_to_the_same_outputs_without_pickle(tmp_path):
    torch.manual_seed(0)
    net = build_verifier(SMALL).eval()
    save_verifier(tmp_path / "v", net, {"note": "test"})
    loaded, meta = load_verifier(tmp_path / "v.safetensors")
    assert meta["note"] == "test" and meta["config"]["class_names"] == ["hex_screw", "hex_nut"]
    assert loaded.config == SMALL
    x, f = torch.randn(3, 5, 16, 16), torch.randn(3, 5)
    assert torch.equal(net(x, f), loaded(x, f))
    meta_path = tmp_path / "v.json"
    meta_path.write_text(json.dumps({**meta, "format": "activescrew-box-refiner"}))
    with pytest.raises(ValueError, match="detection verifier"):
        load_verifier(tmp_path / "v")
    meta_path.write_text(json.dumps({**meta, "config": {**meta["config"], "hidden": 8}}))
    with pytest.raises(ValueError, match="does not match"):
        load_verifier(tmp_path / "v")
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_verifier(tmp_path / "missing")


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="class_names"):
        VerifierConfig(class_names=("a", "a"))
    with pytest.raises(ValueError, match="crop_px"):
        VerifierConfig(crop_px=12)
    with pytest.raises(ValueError, match="detect_conf"):
        VerifierTrainConfig(data=("x",), detect_conf=1.5)
    cfg = VerifierTrainConfig(data=("x",), verifier=SMALL)
    assert VerifierTrainConfig.from_json(cfg.to_json()) == cfg


def test_average_precision_ranks_right_boxes_first():
    assert average_precision(np.array([0.9, 0.8, 0.1]), np.array([True, True, False])) == pytest.approx(1.0)
    assert average_precision(np.array([0.9, 0.8, 0.1]), np.array([False, True, True])) == pytest.approx(
        (1 / 2 + 2 / 3) / 2
    )
    assert average_precision(np.array([0.5]), np.array([False])) == 0.0


def two_disc_scene(rng, size=(64, 80)):
    """A bright disc raised 4 mm above a flat surface and a painted one, as bright, flat on it."""
    h, w = size
    rgb = np.full((h, w, 3), 60, np.uint8)
    depth = np.full((h, w), 0.3, np.float32)
    raised_x, painted_x = (int(rng.integers(14, 28)), int(rng.integers(52, 66)))
    if rng.random() < 0.5:
        raised_x, painted_x = w - raised_x, w - painted_x
    boxes = []
    for x, lift in ((raised_x, 0.004), (painted_x, 0.0)):
        y, r = int(rng.integers(16, 48)), int(rng.integers(5, 9))
        cv2.circle(rgb, (x, y), r, (200, 200, 200), -1)
        mask = np.zeros((h, w), np.uint8)
        cv2.circle(mask, (x, y), r, 1, -1)
        depth[mask > 0] -= lift
        ys, xs = np.nonzero(mask)
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    return rgb, depth, np.array(boxes, float)


def write_two_disc_dataset(root, n, seed):
    """Simulator-format folder: only the raised disc is a screw (hex_screw) in annotations.json."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    images, annotations = [], []
    for i in range(n):
        rgb, depth, boxes = two_disc_scene(rng)
        name = f"{i:06d}.png"
        cv2.imwrite(str(root / "images" / name), rgb[:, :, ::-1])
        cv2.imwrite(str(root / "depth" / name), np.round(depth / 0.001).astype(np.uint16))
        images.append({"id": i + 1, "file_name": name, "width": 80, "height": 64})
        x1, y1, x2, y2 = boxes[0]
        annotations.append({"id": i + 1, "image_id": i + 1, "category_id": 1, "bbox": [x1, y1, x2 - x1, y2 - y1]})
    categories = [{"id": 1, "name": "hex_screw"}, {"id": 2, "name": "hex_nut"}]
    (root / "annotations.json").write_text(
        json.dumps({"images": images, "annotations": annotations, "categories": categories})
    )
    (root / "cameras.json").write_text(json.dumps({"fx": 100, "fy": 100, "cx": 40, "cy": 32, "depth_scale": 0.001}))


class BrightBlobDetector:
    """Boxes every bright blob as a hex_screw with score 0.5: colour cannot tell raised from painted."""

    def detect(self, rgb):
        n, _, stats, _ = cv2.connectedComponentsWithStats((rgb[..., 0] > 128).astype(np.uint8))
        boxes = [[x, y, x + w, y + h] for x, y, w, h, _ in stats[1:n]]
        return result(boxes, [0.5] * len(boxes), ["hex_screw"] * len(boxes))


def test_samples_label_each_box_by_its_truth_class_or_background(tmp_path):
    write_two_disc_dataset(tmp_path / "d", 4, seed=3)
    from activescrew.detection.refiner_train import read_rgbd_dataset

    images = read_rgbd_dataset(tmp_path / "d", 0.0)
    cfg = VerifierTrainConfig(data=("x",), verifier=SMALL)
    s = build_verifier_samples(BrightBlobDetector(), images, cfg, progress=False)
    assert s["crops"].shape == (8, 5, 16, 16) and s["features"].shape == (8, 5)
    assert sorted(s["labels"].tolist()) == [0, 0, 0, 0, 1, 1, 1, 1]
    # a truth class the verifier does not know is an error naming the file
    bad = VerifierTrainConfig(data=("x",), verifier=replace(SMALL, class_names=("phillips",)))
    with pytest.raises(ValueError, match="000000.png"):
        build_verifier_samples(BrightBlobDetector(), images, bad, progress=False)


class SmallBlobNetwork:
    """A stand-in network (``detect_batch``) that boxes bright blobs only when they are at least
    ``min_input_px`` wide at its 640-px input scale: the 10-18 px discs only in zoomed tiles."""

    nms_iou = 0.45
    max_detections = 100
    class_names = ["hex_screw", "hex_nut"]

    def __init__(self, min_input_px: float = 150.0) -> None:
        self.min_input_px = min_input_px

    def detect_batch(self, images):
        out = []
        for img in images:
            scale = 640 / max(img.shape[:2])
            n, _, stats, _ = cv2.connectedComponentsWithStats((img[..., 0] > 128).astype(np.uint8))
            boxes = [[x, y, x + w, y + h] for x, y, w, h, _ in stats[1:n] if max(w, h) * scale >= self.min_input_px]
            out.append(result(boxes, [0.5] * len(boxes), ["hex_screw"] * len(boxes)))
        return out

    def detect(self, rgb):
        return self.detect_batch([rgb])[0]


def test_samples_take_in_the_boxes_that_zoomed_tiles_add(tmp_path):
    write_two_disc_dataset(tmp_path / "d", 3, seed=5)
    from activescrew.detection.refiner_train import read_rgbd_dataset

    images = read_rgbd_dataset(tmp_path / "d", 0.0)
    network = SmallBlobNetwork()
    frame_only = build_verifier_samples(network, images, VerifierTrainConfig(data=("x",), verifier=SMALL), False)
    assert len(frame_only["labels"]) == 0  # the whole frame shows no disc large enough
    tiled_cfg = VerifierTrainConfig(data=("x",), verifier=SMALL, tile_zoom=1.75)
    tiled = build_verifier_samples(network, images, tiled_cfg, progress=False)
    # each image's raised disc (the screw) and painted one, each once although several tiles hold it
    assert sorted(tiled["labels"].tolist()) == [0, 0, 0, 1, 1, 1]
    assert VerifierTrainConfig.from_json(tiled_cfg.to_json()) == tiled_cfg
    with pytest.raises(ValueError, match="detect_batch"):
        build_verifier_samples(BrightBlobDetector(), images, tiled_cfg, progress=False)
    with pytest.raises(ValueError, match="tile_zoom"):
        VerifierTrainConfig(data=("x",), tile_zoom=0.5)


def test_training_learns_what_the_detector_cannot_see_and_resumes_exactly(tmp_path):
    write_two_disc_dataset(tmp_path / "train", 40, seed=0)
    write_two_disc_dataset(tmp_path / "val", 12, seed=1)
    cfg = VerifierTrainConfig(
        data=(str(tmp_path / "train"),), val_data=(str(tmp_path / "val"),), out=str(tmp_path / "run"),
        epochs=10, batch_size=8, lr=3e-3, verifier=SMALL, threads=1,
    )
    detector = BrightBlobDetector()
    metrics = train_verifier(cfg, detector=detector, progress=False)
    assert metrics["samples"] == 24
    assert metrics["ap_detector"] < 0.8  # equal scores: raised and painted discs in no order
    assert metrics["ap_verified"] > 0.95 and metrics["accuracy"] > 0.9
    verifier = DetectionVerifier.from_checkpoint(tmp_path / "run" / "best")
    rgb, depth, boxes = two_disc_scene(np.random.default_rng(7))
    p = verifier.probabilities(rgb, depth, result(boxes, [0.5, 0.5], ["hex_screw", "hex_screw"]))
    assert p[0, 1] > p[1, 1] + 0.2, p  # the raised disc is the screw
    assert (tmp_path / "run" / "history.csv").is_file()

    # fine-tuning starts from the given verifier: with no learning rate its weights stay those
    tuned_cfg = replace(cfg, out=str(tmp_path / "tuned"), init=str(tmp_path / "run" / "best"), lr=0.0, epochs=1)
    train_verifier(tuned_cfg, detector=detector, progress=False)
    start, _ = load_verifier(tmp_path / "run" / "best")
    tuned, meta = load_verifier(tmp_path / "tuned" / "last")
    assert meta["init"] == str(tmp_path / "run" / "best")
    for (name, a_), (_, b_) in zip(start.named_parameters(), tuned.named_parameters(), strict=True):
        assert torch.equal(a_, b_), name
    with pytest.raises(ValueError, match="input layout"):
        other = replace(tuned_cfg, out=str(tmp_path / "other"), verifier=replace(SMALL, crop_px=24))
        train_verifier(other, detector=detector, progress=False)

    # killed after epoch 3, then resumed: the same weights as the uninterrupted run
    short = replace(cfg, out=str(tmp_path / "run2"))
    train_verifier(short, detector=detector, progress=False, stop_after_epoch=2)
    again = train_verifier(short, resume=tmp_path / "run2", detector=detector, progress=False)
    a, _ = load_verifier(tmp_path / "run" / "last")
    b, _ = load_verifier(tmp_path / "run2" / "last")
    assert again["epoch"] == 10
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb), ka


def test_cli_names_what_is_missing(tmp_path):
    from activescrew.cli import main

    with pytest.raises(SystemExit, match="--data"):
        main(["train-verifier"])
    with pytest.raises(SystemExit, match="annotations.json"):
        main(["train-verifier", "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    with pytest.raises(SystemExit, match="config.json"):
        main(["train-verifier", "--resume", str(tmp_path / "nothing")])
    with pytest.raises(SystemExit, match="nothing.json"):
        main(["train-verifier", "--data", str(tmp_path), "--weights", str(tmp_path / "nothing.safetensors")])
    with pytest.raises(SystemExit, match="nothing"):
        main(["train-verifier", "--data", str(tmp_path), "--init", str(tmp_path / "nothing")])
    with pytest.raises(SystemExit, match="tile_zoom must be >= 1"):
        main(["train-verifier", "--data", str(tmp_path), "--tile-zoom", "0.5"])


def test_the_map_options_load_the_verifier_and_refuse_a_wrong_one(tmp_path):
    from argparse import Namespace

    from activescrew.mapping.commands import with_verifier

    save_verifier(tmp_path / "v", build_verifier(SMALL), {})
    detector = SimpleNamespace(class_names=["hex_screw", "hex_nut"], detect=lambda rgb: None)
    wrapped, label = with_verifier(Namespace(verifier=str(tmp_path / "v"), no_verifier=False), detector, "net")
    assert isinstance(wrapped, VerifiedDetector) and wrapped.detector is detector and "verifier" in label
    off = Namespace(verifier=str(tmp_path / "v"), no_verifier=True)
    assert with_verifier(off, detector, "net") == (detector, "net")
    with pytest.raises(SystemExit, match="missing"):
        with_verifier(Namespace(verifier=str(tmp_path / "missing"), no_verifier=False), detector, "net")
    other = SimpleNamespace(class_names=["phillips"], detect=lambda rgb: None)
    with pytest.raises(SystemExit, match="phillips"):
        with_verifier(Namespace(verifier=str(tmp_path / "v"), no_verifier=False), other, "net")
