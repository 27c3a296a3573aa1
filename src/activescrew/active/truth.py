"""A detector double for the simulator: it returns the simulator's ground-truth boxes.

Used by tests and by `activescrew run --sim --truth-detector` to exercise the loop apart from the
network. It is labelled as such wherever its results are reported.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from activescrew.active.records import Detections2D


class SimTruthDetector:
    """Boxes of the screws visible in the cell's last capture (visible fraction >= min_visible_fraction)."""

    def __init__(
        self, cell: Any, min_visible_fraction: float = 0.3, class_names: tuple[str, ...] = ("hex_screw", "hex_nut")
    ):
        self.cell = cell
        self.min_visible_fraction = min_visible_fraction
        self.class_names = class_names

    def detect(self, rgb: NDArray[np.uint8]) -> Detections2D:
        truth = [
            s
            for s in self.cell.ground_truth()
            if s.box_xyxy is not None and s.visible_fraction >= self.min_visible_fraction
        ]
        return Detections2D(
            boxes_xyxy=np.array([s.box_xyxy for s in truth], dtype=np.float32).reshape(-1, 4),
            scores=np.ones(len(truth), dtype=np.float32),
            labels=np.array([s.class_id for s in truth], dtype=np.int64),
            class_names=[self.class_names[s.class_id] for s in truth],
        )
