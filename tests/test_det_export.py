"""Post-processing, letterbox, Detector, our checkpoints and ONNX export."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torchvision
from torch import nn

from activescrew.detection.checkpoint import load_checkpoint, save_checkpoint
from activescrew.detection.detector import DetectionResult, Detector, OnnxModel
from activescrew.detection.models import build_model
from activescrew.detection.postprocess import (
    boxes_to_input,
    boxes_to_original,
    letterbox,
    per_class_nms,
    postprocess,
)

torch.set_num_threads(1)


def row(cx: float, cy: float, w: float, h: float, obj: float, cls: list[float]) -> list[float]:
    return [cx, cy, w, h, obj, *cls]


# --- postprocess ---------------------------------------------------------------------------------


def test_postprocess_threshold_nms_and_order() -> None:
    out = torch.tensor(
        [
            [
                row(50, 50, 20, 20, 0.9, [0.9, 0.1]),  # score 0.81, class 0
                row(51, 50, 20, 20, 0.8, [0.9, 0.1]),  # IoU ~0.9 with the first, same class: suppressed
                row(51, 50, 20, 20, 0.8, [0.1, 0.7]),  # same place, class 1: kept (class-aware)
                row(150, 150, 10, 10, 0.5, [0.6, 0.0]),  # score 0.30: kept
                row(200, 20, 10, 10, 0.4, [0.5, 0.0]),  # score 0.20 < 0.25: dropped
            ]
        ]
    )
    (det,) = postprocess(out, conf_threshold=0.25, nms_iou=0.45)
    assert det["scores"].tolist() == pytest.approx([0.81, 0.56, 0.30])
    assert det["labels"].tolist() == [0, 1, 0]
    assert det["labels"].dtype == torch.int64
    torch.testing.assert_close(det["boxes"][0], torch.tensor([40.0, 40.0, 60.0, 60.0]))
    (agnostic,) = postprocess(out, conf_threshold=0.25, nms_iou=0.45, class_agnostic=True)
    assert agnostic["labels"].tolist() == [0, 0]
    (top1,) = postprocess(out, conf_threshold=0.25, max_detections=1)
    assert top1["scores"].tolist() == pytest.approx([0.81])
    # A score exactly at the threshold is kept; non-overlapping boxes of one class all survive.
    (low,) = postprocess(out, conf_threshold=0.2, nms_iou=0.45)
    assert len(low["scores"]) == 4


def test_postprocess_suppresses_duplicates_beside_a_huge_low_score_box() -> None:
    # at an evaluation threshold some anchor's box can be ~1e9 px wide; duplicates of the other class
    # must still be suppressed (torchvision's one-call batched_nms loses them in float32), and a box
    # that overflowed to inf is dropped
    duplicates = [row(300 + 0.5 * i, 200, 24, 24, 0.9 - 0.01 * i, [0.0, 0.9]) for i in range(6)]
    out = torch.tensor([[row(100, 100, 4e9, 4e9, 0.05, [0.9, 0.0]), row(50, 50, float("inf"), 8, 0.9, [0.9, 0.0]),
                         *duplicates]])
    (det,) = postprocess(out, conf_threshold=0.001, nms_iou=0.45)
    assert det["labels"].tolist() == [1, 0]
    assert det["scores"][0].item() == pytest.approx(0.81)
    assert torch.isfinite(det["boxes"]).all()
    (reference,) = postprocess(out[:, 2:], conf_threshold=0.25, nms_iou=0.45)
    torch.testing.assert_close(det["boxes"][:1], reference["boxes"])


def test_per_class_nms_equals_batched_nms_on_ordinary_boxes() -> None:
    gen = torch.Generator().manual_seed(0)
    xy = torch.rand(200, 2, generator=gen) * 400
    boxes = torch.cat([xy, xy + 10 + torch.rand(200, 2, generator=gen) * 40], dim=1)
    scores = torch.rand(200, generator=gen)
    labels = torch.randint(0, 3, (200,), generator=gen)
    expected = torchvision.ops.batched_nms(boxes, scores, labels, 0.5)
    assert per_class_nms(boxes, scores, labels, 0.5).tolist() == expected.tolist()
    assert per_class_nms(boxes[:0], scores[:0], labels[:0], 0.5).shape == (0,)


def test_postprocess_empty_batch_items_and_bad_shape() -> None:
    out = torch.zeros(2, 10, 7)
    dets = postprocess(out)
    assert len(dets) == 2 and all(d["boxes"].shape == (0, 4) for d in dets)
    with pytest.raises(ValueError, match="5 \\+ num_classes"):
        postprocess(torch.zeros(10, 7))


# --- letterbox -------------------------------------------------------------------------------------


def test_letterbox_places_the_resized_image_top_left_on_grey() -> None:
    img = np.zeros((200, 400, 3), np.uint8)
    img[50:150, 100:200] = (255, 0, 0)  # a red block: rows 50..149, columns 100..199
    tensor, scale, pad = letterbox(img, (160, 160))
    assert tensor.shape == (3, 160, 160) and tensor.dtype == torch.float32
    assert scale == (0.4, 0.4) and pad == (0.0, 0.0)
    assert bool((tensor[:, 80:, :] == 114).all())  # padding below the 160 x 80 resized image
    # The block maps to columns 40..80, rows 20..60 (edge coordinates times the scale).
    assert tensor[:, 21:59, 41:79].mean(dim=(1, 2)).tolist() == [255.0, 0.0, 0.0]
    assert tensor[0, 10, 30] == 0 and tensor[0, 65, 60] == 0
    bgr, _, _ = letterbox(img, (160, 160), channel_order="bgr")
    assert torch.equal(bgr, tensor.flip(0))


def test_letterbox_box_round_trip_and_clipping() -> None:
    img = np.zeros((999, 500, 3), np.uint8)
    _, scale, pad = letterbox(img, (416, 416))
    assert scale[1] * 999 == pytest.approx(416)  # no pixel lost to float truncation
    boxes = torch.tensor([[10.0, 20.0, 110.0, 220.0], [0.0, 0.0, 500.0, 999.0]])
    inp = boxes_to_input(boxes, scale, pad)
    assert inp[1, 3].item() == pytest.approx(416.0, abs=1e-3)
    torch.testing.assert_close(boxes_to_original(inp, scale, pad, (999, 500)), boxes)
    outside = torch.tensor([[-5.0, -5.0, 600.0, 1200.0]])
    assert boxes_to_original(outside, (1.0, 1.0), (0.0, 0.0), (999, 500)).tolist() == [[0, 0, 500, 999]]


def test_letterbox_rejects_bad_images() -> None:
    with pytest.raises(ValueError, match="uint8"):
        letterbox(np.zeros((10, 10, 3), np.float32), (64, 64))
    with pytest.raises(ValueError, match="H x W x 3"):
        letterbox(np.zeros((10, 10), np.uint8), (64, 64))


# --- Detector ---------------------------------------------------------------------------------------


class _Planted(nn.Module):
    """Returns one confident class-1 box at input pixels (40, 20)-(80, 60), whatever the input."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = torch.zeros(x.shape[0], 5, 7)
        out[:, 0] = torch.tensor(row(60, 40, 40, 40, 0.9, [0.1, 0.8]))
        return out


def test_detector_maps_boxes_back_to_original_pixels() -> None:
    det = Detector(_Planted(), ["hex_screw", "hex_nut"], input_size=(160, 160))
    small = np.zeros((200, 400, 3), np.uint8)  # scale 0.4
    big = np.zeros((320, 160, 3), np.uint8)  # scale 0.5
    r_small, r_big = det.detect_batch([small, big])
    np.testing.assert_allclose(r_small.boxes_xyxy, [[100, 50, 200, 150]], atol=1e-4)
    np.testing.assert_allclose(r_big.boxes_xyxy, [[80, 40, 160, 120]], atol=1e-4)
    assert r_small.class_names == ["hex_nut"] and r_small.labels.tolist() == [1]
    assert r_small.scores == pytest.approx([0.72])


def test_flip_tta_unmirrors_the_second_pass() -> None:
    # the planted box ignores the image, so the mirrored pass reports it mirrored: unmirrored, it lies
    # at input x 160 - 80 .. 160 - 40, beside the first, and both survive NMS
    det = Detector(_Planted(), ["hex_screw", "hex_nut"], input_size=(160, 160), flip_tta=True)
    result = det.detect(np.zeros((200, 400, 3), np.uint8))  # scale 0.4
    boxes = sorted(result.boxes_xyxy.tolist())
    np.testing.assert_allclose(boxes, [[100, 50, 200, 150], [200, 50, 300, 150]], atol=1e-4)


class _BrightSpot(nn.Module):
    """One class-0 box of 20 x 20 input px centred on the bright pixels: mirror-equivariant."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = torch.zeros(x.shape[0], 5, 7)
        for b in range(x.shape[0]):
            ys, xs = torch.nonzero(x[b].sum(0) > 300, as_tuple=True)
            out[b, 0] = torch.tensor(row(float(xs.float().mean()) + 0.5, float(ys.float().mean()) + 0.5,
                                         20, 20, 0.9, [0.9, 0.1]))
        return out


def test_flip_tta_of_a_mirror_equivariant_detector_merges_into_the_same_box() -> None:
    image = np.zeros((160, 160, 3), np.uint8)
    image[30:50, 100:120] = 255
    plain = Detector(_BrightSpot(), ["hex_screw", "hex_nut"], input_size=(160, 160)).detect(image)
    tta = Detector(_BrightSpot(), ["hex_screw", "hex_nut"], input_size=(160, 160), flip_tta=True).detect(image)
    np.testing.assert_allclose(plain.boxes_xyxy, [[100, 30, 120, 50]], atol=1e-4)
    np.testing.assert_allclose(tta.boxes_xyxy, plain.boxes_xyxy, atol=1e-4)


def test_detector_on_a_blank_image_returns_an_empty_typed_result() -> None:
    torch.manual_seed(0)
    det = Detector(build_model("yolox-nano", 2), ["hex_screw", "hex_nut"], input_size=(128, 128))
    result = det.detect(np.zeros((100, 150, 3), np.uint8))
    assert isinstance(result, DetectionResult) and len(result) == 0
    assert result.boxes_xyxy.shape == (0, 4) and result.boxes_xyxy.dtype == np.float32
    assert result.scores.shape == (0,) and result.scores.dtype == np.float32
    assert result.labels.shape == (0,) and result.labels.dtype == np.int64
    assert result.class_names == []
    with pytest.raises(ValueError, match="uint8"):
        det.detect(np.zeros((10, 10, 3)))
    with pytest.raises(ValueError, match="2 classes but 3 names"):
        Detector(build_model("yolox-nano", 2), ["a", "b", "c"])


def test_detector_bf16_channels_last_close_to_fp32() -> None:
    torch.manual_seed(0)
    model = build_model("yolox-nano", 2)
    fp32 = Detector(model, ["a", "b"], input_size=(96, 96), fuse=False)
    bf16 = Detector(model, ["a", "b"], input_size=(96, 96), precision="bf16", channels_last=True)
    x = torch.rand(1, 3, 96, 96) * 255
    a, b = fp32._forward(x), bf16._forward(x)
    assert b.dtype == torch.float32
    torch.testing.assert_close(b[..., :4], a[..., :4], atol=0.5, rtol=0.0)  # px
    torch.testing.assert_close(b[..., 4:], a[..., 4:], atol=1e-4, rtol=0.05)


# --- our checkpoints ---------------------------------------------------------------------------


def _trained_looking(name: str = "yolox-nano", num_classes: int = 2) -> nn.Module:
    torch.manual_seed(1)
    model = build_model(name, num_classes)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    return model.eval()


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    model = _trained_looking()
    meta = {
        "class_names": ["hex_screw", "hex_nut"],
        "input_size": [128, 160],
        "training_config": {"epochs": 3},
    }
    weights, sidecar = save_checkpoint(tmp_path / "run" / "best", model, meta)
    assert weights.name == "best.safetensors" and sidecar.name == "best.json"
    assert sorted(p.name for p in weights.parent.iterdir()) == [
        "best.json",
        "best.safetensors",
    ]  # no temp files
    stored = json.loads(sidecar.read_text())
    assert stored["model"] == "yolox-nano" and stored["num_classes"] == 2
    assert stored["channel_order"] == "rgb" and stored["training_config"] == {"epochs": 3}
    loaded, loaded_meta = load_checkpoint(weights)
    assert loaded_meta["class_names"] == ["hex_screw", "hex_nut"] and loaded_meta["input_size"] == [128, 160]
    x = torch.rand(2, 3, 128, 160) * 255
    with torch.no_grad():
        assert torch.equal(loaded(x), model(x))
    det = Detector.from_checkpoint(tmp_path / "run" / "best")
    assert det.input_size == (128, 160) and det.class_names == ["hex_screw", "hex_nut"]


@pytest.mark.parametrize("given", ["screws.v2", "screws.v2.json", "screws.v2.safetensors"])
def test_a_checkpoint_name_with_a_dot_keeps_its_whole_name(tmp_path: Path, given: str) -> None:
    model = _trained_looking()
    weights, sidecar = save_checkpoint(tmp_path / "screws.v2", model, {"class_names": ["hex_screw", "hex_nut"]})
    assert (weights.name, sidecar.name) == ("screws.v2.safetensors", "screws.v2.json")
    save_checkpoint(tmp_path / "screws", build_model("yolox-nano", 3), {})  # a neighbour the old rule hit
    loaded, meta = load_checkpoint(tmp_path / given)
    assert meta["num_classes"] == 2 and loaded.num_classes == 2
    assert Detector.from_checkpoint(tmp_path / given).class_names == ["hex_screw", "hex_nut"]


def test_checkpoint_errors(tmp_path: Path) -> None:
    model = _trained_looking()
    with pytest.raises(ValueError, match="class_names"):
        save_checkpoint(tmp_path / "x", model, {"class_names": ["only_one"]})
    with pytest.raises(ValueError, match="JSON"):
        save_checkpoint(tmp_path / "x", model, {"training_config": {"path": Path("a")}})
    with pytest.raises(FileNotFoundError, match="nothing.json"):
        load_checkpoint(tmp_path / "nothing")
    save_checkpoint(tmp_path / "y", model, {})
    (tmp_path / "y.json").write_text(json.dumps({"model": "yolox-s", "num_classes": 2}))
    with pytest.raises(ValueError, match="y.safetensors"):
        load_checkpoint(tmp_path / "y")


def test_corrupt_checkpoint_files_name_the_file(tmp_path: Path) -> None:
    from activescrew.detection.checkpoint import read_state_dict

    save_checkpoint(tmp_path / "z", _trained_looking(), {})
    (tmp_path / "z.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match=r"z\.safetensors: not a readable safetensors file"):
        load_checkpoint(tmp_path / "z")
    with pytest.raises(ValueError, match=r"z\.safetensors: not a readable safetensors file"):
        read_state_dict(tmp_path / "z.safetensors")
    save_checkpoint(tmp_path / "w", _trained_looking(), {})
    (tmp_path / "w.json").write_text(json.dumps({"model": "yolox-nano", "num_classes": "two"}))
    with pytest.raises(ValueError, match=r"w\.json: "):
        load_checkpoint(tmp_path / "w")
    (tmp_path / "w.json").write_text(json.dumps({"model": "yolox-huge", "num_classes": 2}))
    with pytest.raises(ValueError, match=r"w\.json: unknown model 'yolox-huge'"):
        load_checkpoint(tmp_path / "w")


# --- ONNX ----------------------------------------------------------------------------------------


def test_onnx_export_parity_dynamic_batch_and_detector(tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    model = _trained_looking()
    meta = {"class_names": ["hex_screw", "hex_nut"], "input_size": [96, 128], "channel_order": "bgr"}
    save_checkpoint(tmp_path / "ckpt", model, meta)
    from activescrew.detection.export import export_onnx, read_onnx_meta

    path = export_onnx(tmp_path / "ckpt.safetensors", tmp_path / "model.onnx")
    assert read_onnx_meta(path)["class_names"] == ["hex_screw", "hex_nut"]
    ort = OnnxModel(path)
    x = torch.rand(3, 3, 96, 128) * 255  # exported with batch 2: the batch axis is dynamic
    with torch.no_grad():
        expected = model(x)
    got = ort(x)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)
    # threads that sleep after each call (the inference benchmark's setting) give the same numbers
    quiet = OnnxModel(path, num_threads=2, allow_spinning=False)
    assert quiet.session.get_session_options().get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert ort.session.get_session_options().intra_op_num_threads == 0  # ONNX Runtime's own default
    torch.testing.assert_close(quiet(x), got, rtol=0, atol=1e-5)
    det = Detector.from_checkpoint(path)
    assert det.input_size == (96, 128) and det.channel_order == "bgr"
    spin_entry = "session.intra_op.allow_spinning"
    assert det.model.session.get_session_options().get_session_config_entry(spin_entry) == "0"  # a Detector's sleep
    spinning = Detector.from_checkpoint(path, allow_spinning=True)
    assert spinning.model.allow_spinning and not det.model.allow_spinning
    with pytest.raises(Exception, match=spin_entry):  # not set: ONNX Runtime's spinning default
        spinning.model.session.get_session_options().get_session_config_entry(spin_entry)
    assert len(det.detect(np.zeros((50, 60, 3), np.uint8))) == 0
    with pytest.raises(ValueError, match="multiples of 32"):
        export_onnx(model, tmp_path / "bad.onnx", input_size=(100, 100))


def test_loop_commands_detect_with_flip_tta_and_the_map_without_unless_told() -> None:
    from activescrew.active.commands import load_detector
    from activescrew.cli import build_parser

    parser = build_parser()
    cases = [(["run", "--sim"], True), (["demo"], True), (["experiment", "active-vs-static"], True),
             (["map", "--sim"], False)]
    for command, default in cases:
        for extra, expected in (([], default), (["--no-flip-tta"], False), (["--flip-tta"], True)):
            args = parser.parse_args(command + extra)
            detector, label = load_detector(args.weights, args.conf, args.flip_tta)
            assert detector.flip_tta is expected, command + extra
            assert ("flip test-time augmentation" in label) is expected


def test_read_onnx_meta_names_a_file_that_is_not_onnx(tmp_path: Path) -> None:
    from activescrew.detection.export import read_onnx_meta

    (tmp_path / "bad.onnx").write_bytes(b"junk\n")
    with pytest.raises(ValueError, match=r"bad\.onnx: not a readable ONNX model"):
        read_onnx_meta(tmp_path / "bad.onnx")
    with pytest.raises(ValueError, match=r"bad\.onnx: not a readable ONNX model"):
        Detector.from_checkpoint(tmp_path / "bad.onnx")
