"""Typed records of every loop step: the report, the JSON output and the tests read the same data."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activescrew.geometry.plane import PlaneFit
from activescrew.hardware.interfaces import RGBDFrame
from activescrew.perception.segment import ScrewSegmentation

FloatArray = NDArray[np.float64]

OUTCOMES = (
    "converged",  # aligned within tolerance (also in the view the last allowed move reached); post-detection done
    "not_converged",  # max_iterations moves made and the view they reached is still off; post-detection done there
    "partially_aligned",  # the aligned pose is out of the arm's reach; post-detection from the nearest it reached
    "no_screws",  # nothing detected, also after backing off
    "too_few_background_points",  # the crop has too little valid depth around the screw, also widened
    "plane_fit_failed",  # RANSAC found no plane in the background points
    "segmentation_failed",  # Otsu/hull could not split the box
    "unsafe_motion",  # the safety envelope refused the move
    "unreachable",  # no joint solution or a move that never arrives
    "collision",  # the move would collide with the scene
    "arm_failed",  # the arm reported a stop or lost connection
    "camera_failed",  # frames missing or stale after retries, or the camera is gone
)


@dataclass
class Detections2D:
    """Detector output in original pixels (the fields of activescrew.detection.detector.DetectionResult)."""

    boxes_xyxy: NDArray[np.float32]  # [K, 4] edge coordinates, px
    scores: NDArray[np.float32]  # [K]
    labels: NDArray[np.int64]  # [K]
    class_names: list[str]  # [K]
    # [K] the detection verifier's most likely class and its probability; None: no verifier checked them
    verified: list[tuple[str, float]] | None = None

    def __len__(self) -> int:
        return int(len(self.labels))


@dataclass
class LocalizedScrew:
    """One detected screw with its 3-D top centre and axis."""

    class_name: str
    score: float
    box_xyxy: FloatArray  # [4] px
    position_camera_m: FloatArray  # [3] top centre, camera frame, m
    axis_camera: FloatArray  # [3] unit, out of the surface, camera frame
    position_base_m: FloatArray  # [3] base frame, m
    axis_base: FloatArray  # [3] base frame
    plane_inliers: int  # inliers of the local background plane (0 when the target's plane was reused)
    head_height_m: float  # top of the screw part above its background plane, m
    head_height_points: int = 0  # depth points the height was taken from (0: no depth on the head)
    verified: tuple[str, float] | None = None  # the detection verifier's class and probability, if one ran

    def to_json(self) -> dict[str, Any]:
        return {
            "class": self.class_name,
            "score": round(float(self.score), 4),
            "box_xyxy": [round(float(v), 2) for v in self.box_xyxy],
            "position_base_m": [round(float(v), 6) for v in self.position_base_m],
            "axis_base": [round(float(v), 6) for v in self.axis_base],
            "position_camera_m": [round(float(v), 6) for v in self.position_camera_m],
            "axis_camera": [round(float(v), 6) for v in self.axis_camera],
        }


@dataclass
class IterationRecord:
    """One capture -> detect -> split -> fit -> move cycle."""

    index: int
    frame: RGBDFrame
    T_base_camera: FloatArray  # where the camera was for this frame
    detections: Detections2D
    target_index: int | None = None  # row in detections chosen as b_min
    margin_px: int = 0  # crop margin finally used
    segmentation: ScrewSegmentation | None = None
    background_points_camera: FloatArray | None = None  # [N, 3]
    plane: PlaneFit | None = None
    normal_camera: FloatArray | None = None  # [3] fitted normal, camera frame
    normal_base: FloatArray | None = None  # [3] fitted normal, base frame
    target_position_base_m: FloatArray | None = None  # [3] estimated top centre of the target
    angle_error_deg: float | None = None  # optical axis vs -normal: the loop's own estimate, deg
    centre_error_px: float | None = None  # target box centre to principal point, px
    T_base_camera_target: FloatArray | None = None  # the pose the loop asked for next
    # how far that move turned toward the aligned pose: 1 all the way, < 1 when the arm refused the
    # aligned pose (config.partial_alignment_fractions); None when no move followed
    alignment_fraction: float | None = None
    move_s: float = 0.0  # simulated or measured motion time, s
    move_steps: int = 0  # safety-capped steps the move took
    timings_ms: dict[str, float] = field(default_factory=dict)  # capture, detect, perception, move

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "angle_error_deg": None if self.angle_error_deg is None else round(self.angle_error_deg, 4),
            "centre_error_px": None if self.centre_error_px is None else round(self.centre_error_px, 2),
            "normal_camera": None if self.normal_camera is None else [round(float(v), 6) for v in self.normal_camera],
            "normal_base": None if self.normal_base is None else [round(float(v), 6) for v in self.normal_base],
            "T_base_camera": np.round(self.T_base_camera, 6).tolist(),
            "inliers": None if self.plane is None else int(self.plane.inliers.sum()),
            "background_points": 0 if self.background_points_camera is None else len(self.background_points_camera),
            "detections": len(self.detections),
            "margin_px": self.margin_px,
            "alignment_fraction": self.alignment_fraction,
            "move_s": round(self.move_s, 3),
            "ms": round(sum(v for k, v in self.timings_ms.items() if k != "move"), 2),
            "timings_ms": {k: round(v, 2) for k, v in self.timings_ms.items()},
        }


@dataclass
class LoopResult:
    """Everything one run of the loop produced."""

    outcome: str  # one of OUTCOMES
    message: str  # human-readable reason, names what failed
    iterations: list[IterationRecord]
    screws: list[LocalizedScrew]  # post-detection, localised (empty on failures before it)
    post_frame: RGBDFrame | None = None  # the aligned view used for post-detection
    post_detections: Detections2D | None = None  # boxes refined with the depth when the config says so
    post_detections_as_detected: Detections2D | None = None  # the detector's own boxes for the same view
    post_T_base_camera: FloatArray | None = None

    @property
    def converged(self) -> bool:
        return self.outcome == "converged"

    @property
    def post_detected(self) -> bool:
        """True when the run got as far as post-detection (converged, not_converged, partially_aligned)."""
        return self.post_frame is not None

    def to_json(self) -> dict[str, Any]:
        return {
            "converged": self.converged,
            "outcome": self.outcome,
            "message": self.message,
            "iterations": [it.to_json() for it in self.iterations],
            "screws": [s.to_json() for s in self.screws],
        }
