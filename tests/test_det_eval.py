"""coco_map against pycocotools itself and against hand-computed 101-point APs."""

from __future__ import annotations

import contextlib
import io

import pytest

from activescrew.detection.evaluate import coco_map, format_table


def gt_dict(boxes: list[tuple[int, int, list[float]]], crowd: set[int] | None = None) -> dict:
    crowd = crowd or set()
    return {
        "images": [{"id": i, "width": 640, "height": 480, "file_name": f"{i}.png"} for i in (1, 2)],
        "categories": [{"id": 1, "name": "hex_screw"}, {"id": 2, "name": "hex_nut"}],
        "annotations": [
            {"id": k + 1, "image_id": im, "category_id": c, "bbox": b, "area": b[2] * b[3], "iscrowd": int(k in crowd)}
            for k, (im, c, b) in enumerate(boxes)
        ],
    }


GTS = [
    (1, 1, [10.0, 10.0, 40.0, 40.0]),
    (1, 2, [100.0, 100.0, 30.0, 20.0]),
    (2, 1, [200.0, 50.0, 50.0, 60.0]),
    (2, 1, [300.0, 300.0, 40.0, 40.0]),
]


def test_perfect_predictions_give_one() -> None:
    preds = [{"image_id": im, "category_id": c, "bbox": b, "score": 0.9} for im, c, b in GTS]
    m = coco_map(gt_dict(GTS), preds)
    assert m["mAP"] == pytest.approx(1.0) and m["mAP50"] == pytest.approx(1.0) and m["mAP75"] == pytest.approx(1.0)
    assert m["precision"] == 1.0 and m["recall"] == 1.0
    assert m["per_class"]["hex_nut"]["AP75"] == pytest.approx(1.0)


def test_half_recall_hand_computed() -> None:
    # hex_screw: 3 gts, one found -> precision 1 up to recall 1/3: 34 of 101 recall points (0..0.33).
    # hex_nut: its one gt found exactly -> AP 1.
    preds = [
        {"image_id": 1, "category_id": 1, "bbox": [10.0, 10.0, 40.0, 40.0], "score": 0.8},
        {"image_id": 1, "category_id": 2, "bbox": [100.0, 100.0, 30.0, 20.0], "score": 0.7},
    ]
    m = coco_map(gt_dict(GTS), preds)
    assert m["per_class"]["hex_screw"]["AP50"] == pytest.approx(34 / 101)
    assert m["mAP50"] == pytest.approx((34 / 101 + 1) / 2)
    assert m["recall"] == pytest.approx(2 / 4) and m["precision"] == 1.0


def test_false_positive_first_hand_computed() -> None:
    one = [(1, 1, [10.0, 10.0, 40.0, 40.0])]
    g = gt_dict(one)
    g["categories"] = g["categories"][:1]
    preds = [
        {"image_id": 1, "category_id": 1, "bbox": [400.0, 400.0, 40.0, 40.0], "score": 0.9},
        {"image_id": 1, "category_id": 1, "bbox": [10.0, 10.0, 40.0, 40.0], "score": 0.6},
        {"image_id": 1, "category_id": 1, "bbox": [12.0, 12.0, 40.0, 40.0], "score": 0.3},
    ]
    m = coco_map(g, preds, score_threshold=0.5)
    assert m["mAP50"] == pytest.approx(0.5)  # precision 1/2 at recall 1, interpolated to all points
    assert m["precision"] == pytest.approx(0.5) and m["recall"] == 1.0  # the 0.3 duplicate is below threshold


def test_a_class_without_ground_truth_has_no_ap_rather_than_zero() -> None:
    screws_only = [g for g in GTS if g[1] == 1]
    preds = [{"image_id": im, "category_id": c, "bbox": b, "score": 0.9} for im, c, b in screws_only]
    preds.append({"image_id": 1, "category_id": 2, "bbox": [100.0, 100.0, 30.0, 20.0], "score": 0.8})  # a false nut
    m = coco_map(gt_dict(screws_only), preds)
    assert m["per_class"]["hex_nut"] == {"AP": None, "AP50": None, "AP75": None}
    assert m["per_class"]["hex_screw"]["AP50"] == pytest.approx(1.0) and m["mAP50"] == pytest.approx(1.0)
    table = format_table(m)
    assert "| hex_nut (no ground truth) | — | — | — |" in table and "| hex_screw | 100.00 |" in table
    # no predictions at all: a class with ground truth scores 0, one without has none
    empty = coco_map(gt_dict(screws_only), [])
    assert empty["per_class"] == {"hex_screw": {"AP": 0.0, "AP50": 0.0, "AP75": 0.0},
                                  "hex_nut": {"AP": None, "AP50": None, "AP75": None}}


def test_equals_pycocotools_on_crafted_case() -> None:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    preds = [
        {"image_id": 1, "category_id": 1, "bbox": [12.0, 9.0, 38.0, 42.0], "score": 0.9},
        {"image_id": 1, "category_id": 2, "bbox": [104.0, 100.0, 30.0, 24.0], "score": 0.6},
        {"image_id": 2, "category_id": 1, "bbox": [205.0, 55.0, 50.0, 60.0], "score": 0.8},
        {"image_id": 2, "category_id": 1, "bbox": [0.0, 0.0, 50.0, 60.0], "score": 0.95},
        {"image_id": 2, "category_id": 2, "bbox": [300.0, 300.0, 40.0, 40.0], "score": 0.5},
    ]
    g = gt_dict(GTS, crowd={3})
    m = coco_map(g, preds)
    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO()
        coco.dataset = gt_dict(GTS, crowd={3})
        coco.createIndex()
        ev = COCOeval(coco, coco.loadRes(preds), "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    assert m["mAP"] == pytest.approx(ev.stats[0])
    assert m["mAP50"] == pytest.approx(ev.stats[1])
    assert m["mAP75"] == pytest.approx(ev.stats[2])
    assert 0 < m["mAP75"] < m["mAP50"] < 1


def test_no_predictions_and_table() -> None:
    m = coco_map(gt_dict(GTS), [])
    assert m["mAP50"] == 0.0 and m["recall"] == 0.0
    table = format_table(coco_map(gt_dict(GTS), [{"image_id": 1, "category_id": 1, "bbox": GTS[0][2], "score": 1}]))
    assert "| all |" in table and "hex_nut" in table


def test_cli_train_eval_detect(tmp_path) -> None:
    import json as _json

    import torch

    from activescrew.cli import main
    from tests.test_det_train import make_squares

    torch.set_num_threads(1)
    data = make_squares(tmp_path / "data", n=4, size=64)
    run = tmp_path / "run"
    rc = main(["train", "--data", str(data), "--epochs", "1", "--batch", "2", "--img-size", "64", "--out", str(run),
               "--precision", "fp32", "--device", "cpu", "--multiscale-range", "0", "--no-progress",
               "--val-fraction", "0.25"])
    assert rc == 0
    assert (run / "last.safetensors").is_file() and (run / "config.json").is_file()
    assert _json.loads((run / "config.json").read_text())["box_loss"] == "logpolar"
    out_json = tmp_path / "m.json"
    assert main(["eval", "--data", str(data), "--weights", str(run / "last"), "--json", str(out_json),
                 "--val-fraction", "0.25"]) == 0
    m = _json.loads(out_json.read_text())
    assert {"mAP", "mAP50", "mAP75", "per_class"} <= set(m) and 0.0 <= m["mAP50"] <= 1.0
    assert main(["eval", "--data", str(data), "--weights", str(run / "last"), "--input-size", "96",
                 "--json", str(out_json), "--val-fraction", "0.25"]) == 0
    assert 0.0 <= _json.loads(out_json.read_text())["mAP50"] <= 1.0
    with pytest.raises(SystemExit):
        main(["eval", "--data", str(data), "--weights", str(run / "last"), "--input-size", "70"])
    out = tmp_path / "det"
    assert main(["detect", "--weights", str(run / "last"), str(data / "images" / "0.png"), "--out", str(out),
                 "--json", "--conf", "0.0"]) == 0
    assert (out / "0.png").is_file()
    dets = _json.loads((out / "detections.json").read_text())
    assert dets[0]["image"].endswith("0.png") and len(dets[0]["scores"]) > 0


def test_cli_bad_inputs_give_one_line_errors_naming_the_file(tmp_path, capsys) -> None:
    from activescrew.cli import main
    from activescrew.models import DEFAULT_WEIGHTS

    (tmp_path / "empty").mkdir()
    (tmp_path / "coco").mkdir()
    (tmp_path / "coco" / "annotations.json").write_text('{"images": [{"id": 1}], "annotations": [], '
                                                         '"categories": [{"id": 1, "name": "hex_screw"}]}')
    cases = [
        (["eval", "--data", str(tmp_path / "missing"), "--weights", str(DEFAULT_WEIGHTS)], "missing not found"),
        (["eval", "--data", str(tmp_path / "empty"), "--weights", str(DEFAULT_WEIGHTS)], "cannot tell the dataset"),
        (["eval", "--data", str(tmp_path / "coco"), "--weights", str(DEFAULT_WEIGHTS)], "annotations.json: image 1"),
        (["eval", "--data", str(tmp_path / "empty"), "--weights", str(tmp_path / "nope")], "nope.json not found"),
        (["detect", "--weights", str(DEFAULT_WEIGHTS), str(tmp_path / "no.png"), "--out", str(tmp_path / "o")],
         "no.png: image file not found"),
        (["export", "--weights", str(tmp_path / "nope"), "--onnx", str(tmp_path / "x.onnx")], "nope.json not found"),
        (["train", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "run")], "cannot tell the dataset"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert f"activescrew {argv[0]}: error:" in err and message in err and "Traceback" not in err, (argv, err)


def test_a_one_image_dataset_is_evaluated_with_split_all_and_refused_for_training(tmp_path, capsys) -> None:
    import json

    from activescrew.cli import main
    from activescrew.models import DEFAULT_WEIGHTS
    from tests.test_det_data import write_image

    data = tmp_path / "one"
    write_image(data / "images" / "0.png")
    (data / "annotations.json").write_text(json.dumps({
        "images": [{"id": 1, "file_name": "0.png", "width": 64, "height": 48}],
        "categories": [{"id": 1, "name": "hex_screw"}, {"id": 2, "name": "hex_nut"}],
        "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 12, 12], "iscrowd": 0}],
    }))
    out = tmp_path / "m.json"
    assert main(["eval", "--data", str(data), "--weights", str(DEFAULT_WEIGHTS), "--split", "all",
                 "--json", str(out)]) == 0
    assert "1 images (all split" in capsys.readouterr().out and "mAP50" in json.loads(out.read_text())
    assert main(["eval", "--data", str(data), "--weights", str(DEFAULT_WEIGHTS)]) == 2
    assert "no images in its val split (1 in all; --split all" in capsys.readouterr().err
    # several folders are evaluated as one set
    import shutil

    shutil.copytree(data, tmp_path / "two")
    assert main(["eval", "--data", str(data), str(tmp_path / "two"), "--weights", str(DEFAULT_WEIGHTS), "--split",
                 "all"]) == 0
    assert f"2 images (all split of {data}, {tmp_path / 'two'})" in capsys.readouterr().out
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--epochs", "1"]) == 2
    err = capsys.readouterr().err
    assert "need at least 2 images to split into train/val, found 1" in err and "--val-data" in err
    assert not (tmp_path / "run").exists()
