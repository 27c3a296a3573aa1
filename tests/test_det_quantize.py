"""int8 export: ONNX Runtime static quantisation of our ONNX file, calibration images, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from activescrew.detection.checkpoint import save_checkpoint
from activescrew.detection.detector import Detector, OnnxModel

from .test_det_export import _trained_looking

pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

torch.set_num_threads(1)
META = {"class_names": ["hex_screw", "hex_nut"], "input_size": [96, 128], "channel_order": "rgb"}


def _scenes(n: int, seed: int = 0) -> list[np.ndarray]:
    """Grey scenes with bright and dark discs: image statistics closer to real ones than noise."""
    rng = np.random.default_rng(seed)
    images = []
    for _ in range(n):
        img = np.full((120, 160, 3), int(rng.integers(60, 200)), np.uint8)
        for _ in range(6):
            centre = (int(rng.integers(10, 150)), int(rng.integers(10, 110)))
            cv2.circle(img, centre, int(rng.integers(4, 14)), tuple(int(v) for v in rng.integers(0, 256, 3)), -1)
        images.append(img)
    return images


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, torch.nn.Module]:
    from activescrew.detection.export import export_onnx

    model = _trained_looking()
    path = export_onnx(model, tmp_path_factory.mktemp("q") / "fp32.onnx", input_size=(96, 128), meta=META)
    return path, model


def _producers(graph: object) -> dict[str, object]:
    return {out: node for node in graph.node for out in node.output}  # type: ignore[attr-defined]


def _weight_is_quantised(graph: object, conv: object) -> bool:
    producer = _producers(graph).get(conv.input[1])  # type: ignore[attr-defined]
    return producer is not None and producer.op_type == "DequantizeLinear"  # type: ignore[attr-defined]


def test_int8_model_quantises_the_convs_keeps_stem_and_decode_float_and_stays_close(
    exported: tuple[Path, torch.nn.Module], tmp_path: Path
) -> None:
    from activescrew.detection.export import read_onnx_meta
    from activescrew.detection.quantize import QuantizeConfig, decode_tail_nodes, quantize_onnx

    fp32_path, model = exported
    out = quantize_onnx(fp32_path, tmp_path / "int8.onnx", _scenes(6))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["int8.onnx"]  # no temp files left
    meta = read_onnx_meta(out)
    assert meta["class_names"] == META["class_names"] and meta["input_size"] == [96, 128]
    assert meta["quantization"]["calibration_images"] == 6
    assert meta["quantization"]["float_modules"] == list(QuantizeConfig().float_modules)

    graph = onnx.load(str(out)).graph
    convs = [n for n in graph.node if n.op_type == "Conv"]
    quantised = [c for c in convs if _weight_is_quantised(graph, c)]
    assert len(quantised) > 0.7 * len(convs)
    first = convs[0]  # the stem conv, kept in float32 by default
    assert not _weight_is_quantised(graph, first)
    # The prediction convs and the decode after them (sigmoid, exp, grid offsets) stay float32: only
    # the prediction convs' inputs come dequantised.
    producers = _producers(graph)
    tail = set(decode_tail_nodes(graph))
    assert any(n.op_type == "Exp" for n in graph.node if n.name in tail)
    assert sum(n.op_type == "Conv" for n in graph.node if n.name in tail) == 9  # 3 levels x cls, reg, obj
    for node in graph.node:
        if node.name in tail and node.op_type != "Conv":
            assert all(producers.get(i) is None or producers[i].op_type != "DequantizeLinear" for i in node.input)
        if node.name in tail and node.op_type == "Conv":
            assert not _weight_is_quantised(graph, node)

    x = torch.from_numpy(np.stack([t.numpy() for t in _letterboxed(_scenes(3, seed=7))]))
    with torch.no_grad():
        expected = model(x)
    got = OnnxModel(out)(x)
    assert got.shape == expected.shape
    box_err = (got[..., :4] - expected[..., :4]).abs()
    assert float(box_err.median()) < 1.0  # px
    assert float((got[..., 4:] - expected[..., 4:]).abs().mean()) < 0.05  # probabilities
    assert not torch.equal(got, OnnxModel(fp32_path)(x))  # it is not the float32 model

    det = Detector.from_checkpoint(out, conf_threshold=0.0)
    assert det.input_size == (96, 128) and len(det.detect(_scenes(1)[0])) > 0

    everything = quantize_onnx(fp32_path, tmp_path / "all.onnx", _scenes(2), QuantizeConfig(float_modules=()))
    graph_all = onnx.load(str(everything)).graph
    assert _weight_is_quantised(graph_all, [n for n in graph_all.node if n.op_type == "Conv"][0])


def _letterboxed(images: list[np.ndarray]) -> list[torch.Tensor]:
    from activescrew.detection.postprocess import letterbox

    return [letterbox(img, (96, 128), "rgb")[0] for img in images]


def test_quantize_errors_name_the_problem(exported: tuple[Path, torch.nn.Module], tmp_path: Path) -> None:
    from activescrew.detection.quantize import QuantizeConfig, quantize_onnx

    fp32_path, _ = exported
    with pytest.raises(ValueError, match="no calibration images"):
        quantize_onnx(fp32_path, tmp_path / "a.onnx", [])
    with pytest.raises(FileNotFoundError, match="missing.onnx"):
        quantize_onnx(tmp_path / "missing.onnx", tmp_path / "a.onnx", _scenes(1))
    bare = onnx.load(str(fp32_path))
    del bare.metadata_props[:]
    onnx.save(bare, str(tmp_path / "bare.onnx"))
    with pytest.raises(ValueError, match="bare.onnx: no activescrew metadata"):
        quantize_onnx(tmp_path / "bare.onnx", tmp_path / "a.onnx", _scenes(1))
    once = quantize_onnx(fp32_path, tmp_path / "once.onnx", _scenes(1))
    with pytest.raises(ValueError, match="once.onnx: already quantised"):
        quantize_onnx(once, tmp_path / "twice.onnx", _scenes(1))
    with pytest.raises(ValueError, match="'haed' names no module"):
        quantize_onnx(fp32_path, tmp_path / "a.onnx", _scenes(1), QuantizeConfig(float_modules=("haed",)))
    with pytest.raises(ValueError, match="calibration_method"):
        quantize_onnx(fp32_path, tmp_path / "a.onnx", _scenes(1), QuantizeConfig(calibration_method="mean"))  # type: ignore[arg-type]
    assert not (tmp_path / "a.onnx").exists() and not (tmp_path / "twice.onnx").exists()


def test_decode_tail_is_what_follows_the_last_conv() -> None:
    from onnx import TensorProto, helper

    from activescrew.detection.quantize import decode_tail_nodes

    nodes = [
        helper.make_node("Conv", ["x", "w1"], ["a"], name="conv1"),
        helper.make_node("Sigmoid", ["a"], ["b"], name="act"),
        helper.make_node("Conv", ["b", "w2"], ["c"], name="conv2"),  # a prediction conv
        helper.make_node("Exp", ["c"], ["d"], name="exp"),
        helper.make_node("Mul", ["d", "b2"], ["e"], name="scale"),
        helper.make_node("Relu", ["x"], ["b2"], name="side"),  # feeds only the tail: no conv after it
    ]
    graph = helper.make_graph(
        [nodes[i] for i in (0, 1, 2, 5, 3, 4)], "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 4, 4])],
        [helper.make_tensor_value_info("e", TensorProto.FLOAT, [1, 1, 4, 4])],
        [helper.make_tensor("w1", TensorProto.FLOAT, [1, 1, 1, 1], [1.0]),
         helper.make_tensor("w2", TensorProto.FLOAT, [1, 1, 1, 1], [1.0])],
    )
    assert decode_tail_nodes(graph) == ["conv2", "side", "exp", "scale"]


def _coco_dataset(root: Path, n: int) -> list[int]:
    """n images of constant grey level 10 * i, one box each; returns the grey levels."""
    (root / "images").mkdir(parents=True)
    images, anns = [], []
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"{i:02d}.png"), np.full((64, 80, 3), 10 * i, np.uint8))
        images.append({"id": i + 1, "file_name": f"images/{i:02d}.png", "width": 80, "height": 64})
        anns.append({"id": i + 1, "image_id": i + 1, "category_id": 1, "bbox": [10, 10, 20, 20], "area": 400,
                     "iscrowd": 0})
    cats = [{"id": 1, "name": "hex_screw"}, {"id": 2, "name": "hex_nut"}]
    (root / "annotations.json").write_text(json.dumps({"images": images, "annotations": anns, "categories": cats}))
    return [10 * i for i in range(n)]


def test_calibration_images_come_from_the_training_split(tmp_path: Path) -> None:
    from activescrew.detection.data.dataset import load_dataset, read_rgb
    from activescrew.detection.quantize import calibration_images_from_dataset

    _coco_dataset(tmp_path / "data", 20)
    split = load_dataset(tmp_path / "data")
    train_levels = {int(read_rgb(s.image_path)[0, 0, 0]) for s in split.train}
    val_levels = {int(read_rgb(s.image_path)[0, 0, 0]) for s in split.val}
    picked = calibration_images_from_dataset(tmp_path / "data", 8)
    levels = [int(img[0, 0, 0]) for img in picked]
    assert len(levels) == 8 and len(set(levels)) == 8
    assert set(levels) <= train_levels and not set(levels) & val_levels
    assert len(calibration_images_from_dataset(tmp_path / "data", 100)) == len(split.train)
    with pytest.raises(ValueError, match="limit"):
        calibration_images_from_dataset(tmp_path / "data", 0)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        calibration_images_from_dataset(tmp_path / "nowhere", 4)


def test_export_command_writes_an_int8_model_and_compares_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from activescrew.cli import main
    from activescrew.detection.export import read_onnx_meta

    save_checkpoint(tmp_path / "ckpt", _trained_looking(), META)
    _coco_dataset(tmp_path / "data", 6)
    out = tmp_path / "model_int8.onnx"
    assert main(["export", "--weights", str(tmp_path / "ckpt"), "--onnx", str(out), "--int8",
                 "--calib", str(tmp_path / "data"), "--calib-images", "3"]) == 0
    assert read_onnx_meta(out)["quantization"]["calibration_images"] == 3
    printed = capsys.readouterr().out
    assert "int8 against float32 on 1 held-out images" in printed  # 6 images: a 5 / 1 split
    assert Detector.from_checkpoint(out).input_size == (96, 128)
    with pytest.raises(SystemExit, match="needs --calib"):
        main(["export", "--weights", str(tmp_path / "ckpt"), "--onnx", str(tmp_path / "x.onnx"), "--int8"])
    with pytest.raises(SystemExit, match="only used with --int8"):
        main(["export", "--weights", str(tmp_path / "ckpt"), "--onnx", str(tmp_path / "x.onnx"),
              "--calib", str(tmp_path / "data")])
    assert not (tmp_path / "x.onnx").exists()


def test_compare_detections_counts_matches_and_extras(exported: tuple[Path, torch.nn.Module], tmp_path: Path) -> None:
    from activescrew.detection.quantize import compare_detections

    fp32_path, _ = exported
    same = compare_detections(fp32_path, fp32_path, _scenes(2), score_threshold=0.0)
    assert same.images == 2 and same.float_detections > 0
    assert same.found_again == 1.0 and same.extra == 0.0
    with pytest.raises(ValueError, match="no images"):
        compare_detections(fp32_path, fp32_path, [])
