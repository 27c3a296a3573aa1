"""The node's ROS-free frame processing: boxes that cannot be localised, and the annotated image."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from activescrew.geometry.camera import Intrinsics
from activescrew.ros.pipeline import FrameResult, LocatedScrew, annotate, locate_screws


@dataclass
class _FixedBoxes:
    """A detector double: the same boxes for every image."""

    boxes_xyxy: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    class_names: list[str]

    def detect(self, rgb: np.ndarray) -> _FixedBoxes:
        return self


def test_box_without_depth_is_reported_not_localised_with_the_reason():
    k = Intrinsics.d435(640, 480)
    rgb = np.full((480, 640, 3), 100, np.uint8)
    rgb[220:260, 300:340] = 200  # something bright inside the box for the split
    depth = np.zeros((480, 640), np.float32)  # no depth anywhere
    detector = _FixedBoxes(np.array([[300.0, 220.0, 340.0, 260.0]]), np.array([0.8]), np.array([1]), ["hex_nut"])
    result = locate_screws(rgb, depth, k, detector)
    assert result.screws == []
    (skipped,) = result.not_localised
    assert skipped["class"] == "hex_nut" and skipped["box_xyxy"] == [300.0, 220.0, 340.0, 260.0]
    assert "background depth points" in skipped["reason"]
    doc = result.to_json("cam", 12.5)
    assert doc["frame_id"] == "cam" and doc["stamp_s"] == 12.5 and doc["screws"] == []


def test_annotate_draws_boxes_on_a_copy():
    rgb = np.zeros((60, 80, 3), np.uint8)
    located = LocatedScrew("hex_screw", 0.9, np.array([10.0, 10.0, 30.0, 30.0]), np.array([0.0, 0.0, 0.3]),
                           np.array([0.0, 0.0, -1.0]))
    skipped = {"class": "hex_nut", "score": 0.5, "box_xyxy": [50.0, 20.0, 70.0, 40.0], "reason": "x"}
    out = annotate(rgb, FrameResult([located], [skipped]))
    assert rgb.max() == 0  # input untouched
    # box edges: pixel columns 10..29 are inside [10, 30), so the outline runs along column 10 and 29
    assert out[20, 10].any() and out[20, 29].any() and not out[20, 20].any()
    assert tuple(out[30, 50]) == (160, 160, 160)  # not localised: grey


def _spin_calls(monkeypatch) -> list[tuple[object, object]]:
    """Run `activescrew ros` without ROS: each (detector, box_refiner) the command would spin with."""
    import pytest

    pytest.importorskip("rclpy")
    import activescrew.ros.node as node

    calls: list[tuple[object, object]] = []

    def fake_spin(detector, ros_args=None, box_refiner=None):
        calls.append((detector, box_refiner))
        return 0

    monkeypatch.setattr(node, "spin", fake_spin)
    monkeypatch.setattr(node, "ros_environment_defaults", lambda: None)  # no ROS environment is touched
    return calls


def test_ros_command_builds_the_detector_with_flip_tta_only_when_asked(monkeypatch):
    from activescrew.cli import main

    calls = _spin_calls(monkeypatch)
    assert main(["ros"]) == 0
    assert main(["ros", "--flip-tta"]) == 0
    assert [d.flip_tta for d, _ in calls] == [False, True]

class _ShiftRefiner:
    """A box-refiner double: moves every box 5 px right and records what it was given."""

    def __init__(self) -> None:
        self.calls: list[tuple[tuple[int, ...], np.ndarray]] = []

    def refine(self, rgb, depth_m, boxes_xyxy):
        self.calls.append((np.asarray(depth_m).shape, np.asarray(boxes_xyxy).copy()))
        return np.asarray(boxes_xyxy, dtype=np.float32) + np.array([5, 0, 5, 0], np.float32)


def test_boxes_are_refined_before_they_are_localised_and_reported():
    k = Intrinsics.d435(640, 480)
    rgb = np.full((480, 640, 3), 100, np.uint8)
    depth = np.zeros((480, 640), np.float32)
    detector = _FixedBoxes(np.array([[300.0, 220.0, 340.0, 260.0]]), np.array([0.8]), np.array([1]), ["hex_nut"])
    refiner = _ShiftRefiner()
    result = locate_screws(rgb, depth, k, detector, box_refiner=refiner)
    ((shape, given),) = refiner.calls
    assert shape == (480, 640) and given.tolist() == [[300.0, 220.0, 340.0, 260.0]]
    assert result.not_localised[0]["box_xyxy"] == [305.0, 220.0, 345.0, 260.0]
    assert locate_screws(rgb, depth, k, detector).not_localised[0]["box_xyxy"] == [300.0, 220.0, 340.0, 260.0]


def test_ros_command_loads_the_box_refiner_only_when_asked(monkeypatch, tmp_path):
    from activescrew.cli import main
    from activescrew.detection.refiner import BoxRefiner

    calls = _spin_calls(monkeypatch)
    assert main(["ros"]) == 0
    assert main(["ros", "--box-refiner"]) == 0
    assert calls[0][1] is None and isinstance(calls[1][1], BoxRefiner)
    assert main(["ros", "--box-refiner", str(tmp_path / "missing")]) == 2
    assert len(calls) == 2
