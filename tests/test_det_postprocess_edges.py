"""Edge cases of post-processing (empty outputs, class-aware NMS, arguments) and of the training plots."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from activescrew.detection.postprocess import boxes_to_input, boxes_to_original, letterbox, postprocess


def rows(*r: tuple[float, ...]) -> torch.Tensor:
    return torch.tensor(r, dtype=torch.float32).reshape(1, len(r), -1)  # [1, A, 5 + C]


def test_no_anchor_or_none_above_threshold_gives_empty_typed_detections() -> None:
    for out in (torch.zeros(2, 0, 7), rows((10, 10, 5, 5, 0.1, 0.5, 0.2))):
        for agnostic in (False, True):
            for det in postprocess(out, conf_threshold=0.25, class_agnostic=agnostic):
                assert det["boxes"].shape == (0, 4) and det["boxes"].dtype == torch.float32
                assert det["scores"].shape == (0,) and det["labels"].dtype == torch.int64


def test_class_aware_nms_keeps_overlapping_boxes_of_different_classes() -> None:
    out = rows((50, 50, 20, 20, 0.9, 0.9, 0.1), (50, 50, 20, 20, 0.8, 0.1, 0.9), (51, 50, 20, 20, 0.85, 0.95, 0.1))
    det = postprocess(out, conf_threshold=0.25)[0]
    assert det["labels"].tolist() == [0, 1]  # the class-0 duplicate is suppressed, the class-1 box is not
    assert det["scores"].tolist() == pytest.approx([0.81, 0.72])
    assert postprocess(out, conf_threshold=0.25, class_agnostic=True)[0]["labels"].tolist() == [0]


def test_max_detections_is_validated() -> None:
    out = rows((50, 50, 20, 20, 0.9, 0.9, 0.1), (150, 150, 20, 20, 0.8, 0.9, 0.1))
    assert len(postprocess(out, max_detections=0)[0]["scores"]) == 0
    with pytest.raises(ValueError, match="max_detections"):
        postprocess(out, max_detections=-1)  # used to drop the lowest-scoring detection silently


def test_rescaled_boxes_are_clipped_to_the_image() -> None:
    boxes = torch.tensor([[-10.0, -5.0, 500.0, 400.0]])
    assert boxes_to_original(boxes, (0.5, 0.5), (0.0, 0.0), (600, 800)).tolist() == [[0.0, 0.0, 800.0, 600.0]]


def test_letterbox_degenerate_sizes() -> None:
    import numpy as np

    for size in ((0, 416), (416, 0)):
        with pytest.raises(ValueError, match="input_size"):
            letterbox(np.zeros((10, 10, 3), np.uint8), size)  # used to return an empty [3, 0, 416] tensor
    for hw in ((1, 10000), (10000, 1), (2000, 3)):  # extreme aspect ratios: one side resizes to 1 px
        tensor, scale, pad = letterbox(np.zeros((*hw, 3), np.uint8), (416, 416))
        assert tensor.shape == (3, 416, 416) and min(scale) > 0
        full = torch.tensor([[0.0, 0.0, hw[1], hw[0]]])
        back = boxes_to_original(boxes_to_input(full, scale, pad), scale, pad, hw)
        assert torch.allclose(back, full)


def test_smoothed_loss_curve_survives_a_non_finite_epoch(tmp_path: Path) -> None:
    from activescrew.detection.plots import _smooth, plot_loss_curve

    smooth = _smooth([4.0, math.nan, 2.0, math.inf, 1.0])
    assert math.isnan(smooth[1]) and math.isnan(smooth[3])
    assert smooth[0] == 4.0 and smooth[2] == pytest.approx(0.6 * 4 + 0.4 * 2)
    assert smooth[4] == pytest.approx(0.6 * smooth[2] + 0.4 * 1)
    assert _smooth([1.0, 2.0]) == pytest.approx([1.0, 1.4])  # finite values as before
    history = [{"epoch": e, "train_total_loss": math.inf if e == 3 else 5.0 - 0.1 * e} for e in range(1, 13)]
    assert plot_loss_curve(history, tmp_path / "loss.png").stat().st_size > 0
    assert plot_loss_curve(history[:1], tmp_path / "one.png").stat().st_size > 0  # one epoch
