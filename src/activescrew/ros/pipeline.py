"""Detect and localise the screws of one RGB-D frame (camera frame), without ROS types."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.active.localize import TooFewPoints, fit_screw
from activescrew.active.loop import BoxRefiner
from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.plane import PlaneFitError
from activescrew.perception.segment import SegmentationError

FloatArray = NDArray[np.float64]


class Detections(Protocol):
    """What a detector returns: boxes (edge coordinates, px), scores, labels and class names."""

    boxes_xyxy: NDArray[Any]
    scores: NDArray[Any]
    labels: NDArray[Any]
    class_names: list[str]


class ScrewDetector(Protocol):
    """Anything with ``detect(rgb) -> Detections`` (the YOLOX Detector, or a test double)."""

    def detect(self, rgb: NDArray[np.uint8]) -> Any: ...


@dataclass(frozen=True)
class LocaliseConfig:
    """Parameters of the per-box localisation (``activescrew.active.localize.fit_screw``)."""

    margin_px: int = 10  # crop margin around each box for the background plane, px
    min_background_points: int = 60  # fewer valid background depth points and the box is skipped
    ransac_threshold_m: float = 0.001  # RANSAC inlier distance of the background plane, m
    min_depth_m: float = 0.1  # nearer depth is ignored (D435 minimum range), m
    max_depth_m: float = 2.0  # farther depth is ignored, m
    top_percentile: float = 90.0  # height percentile of the screw points taken as its top
    seed: int = 0  # RANSAC seed; box i uses seed + i


@dataclass(frozen=True)
class LocatedScrew:
    """One screw: its box and, camera frame, its top centre (m) and unit axis out of the surface."""

    class_name: str
    score: float
    box_xyxy: FloatArray  # [4] edge coordinates, px
    position_camera_m: FloatArray  # [3] top centre, camera frame, m
    axis_camera: FloatArray  # [3] unit, out of the surface toward the camera, camera frame

    def to_json(self) -> dict[str, Any]:
        """The CLI's ``screws`` entry: class, score, box_xyxy, position_camera_m, axis_camera."""
        return {
            "class": self.class_name,
            "score": round(float(self.score), 4),
            "box_xyxy": [round(float(v), 2) for v in self.box_xyxy],
            "position_camera_m": [round(float(v), 6) for v in self.position_camera_m],
            "axis_camera": [round(float(v), 6) for v in self.axis_camera],
        }


@dataclass(frozen=True)
class FrameResult:
    """Screws localised in one frame, and the boxes that could not be (with the reason)."""

    screws: list[LocatedScrew]
    not_localised: list[dict[str, Any]] = field(default_factory=list)  # {class, score, box_xyxy, reason}

    def to_json(self, frame_id: str, stamp_s: float) -> dict[str, Any]:
        return {
            "frame_id": frame_id,
            "stamp_s": round(float(stamp_s), 9),
            "screws": [s.to_json() for s in self.screws],
            "not_localised": self.not_localised,
        }


def locate_screws(
    rgb: NDArray[np.uint8],
    depth_m: NDArray[np.floating],
    intrinsics: Intrinsics,
    detector: ScrewDetector,
    config: LocaliseConfig | None = None,
    box_refiner: BoxRefiner | None = None,
) -> FrameResult:
    """Detect boxes in ``rgb`` and place each screw's top centre and axis (camera frame, m).

    ``box_refiner`` first tightens every detector box on the RGB-D crop around it (the boxes
    published and localised are the refined ones).
    """
    cfg = config or LocaliseConfig()
    det = detector.detect(rgb)
    boxes = np.asarray(det.boxes_xyxy, dtype=float).reshape(-1, 4)
    if box_refiner is not None and len(boxes):
        boxes = np.asarray(box_refiner.refine(rgb, np.asarray(depth_m, np.float32), boxes), dtype=float).reshape(-1, 4)
    screws: list[LocatedScrew] = []
    skipped: list[dict[str, Any]] = []
    for i, box in enumerate(boxes):
        name, score = str(det.class_names[i]), float(det.scores[i])
        try:
            fit = fit_screw(
                rgb,
                depth_m,
                box,
                intrinsics,
                margin_px=cfg.margin_px,
                min_background_points=cfg.min_background_points,
                threshold_m=cfg.ransac_threshold_m,
                min_depth_m=cfg.min_depth_m,
                max_depth_m=cfg.max_depth_m,
                top_percentile=cfg.top_percentile,
                seed=cfg.seed + i,
            )
        except (SegmentationError, TooFewPoints, PlaneFitError) as exc:
            skipped.append(
                {"class": name, "score": round(score, 4), "box_xyxy": [round(float(v), 2) for v in box],
                 "reason": str(exc)}
            )
            continue
        screws.append(LocatedScrew(name, score, box.copy(), np.asarray(fit.top_centre_m, float),
                                   np.asarray(fit.plane.normal, float)))
    return FrameResult(screws, skipped)


def axis_rotation(axis: ArrayLike) -> FloatArray:
    """A rotation (3x3) whose +z is ``axis``; +x is the camera's +x projected off the axis (or +y)."""
    z = np.asarray(axis, dtype=float).reshape(3)
    z = z / np.linalg.norm(z)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def quaternion_xyzw(R: ArrayLike) -> FloatArray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix."""
    m = np.asarray(R, dtype=float)[:3, :3]
    # Shepperd's method: branch on the largest diagonal term for numerical stability
    trace = float(np.trace(m))
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.zeros(4)
        q[i] = s / 4
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
        q[3] = (m[k, j] - m[j, k]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


CLASS_COLOURS_RGB = {"hex_screw": (255, 64, 64), "hex_nut": (64, 160, 255)}  # drawing colours by class


def annotate(rgb: NDArray[np.uint8], result: FrameResult) -> NDArray[np.uint8]:
    """A copy of ``rgb`` with localised boxes (class colour, depth label) and skipped boxes (grey)."""
    import cv2

    out = np.ascontiguousarray(rgb.copy())
    for s in result.screws:
        colour = CLASS_COLOURS_RGB.get(s.class_name, (255, 255, 0))
        x1, y1, x2, y2 = (int(round(v)) for v in s.box_xyxy)
        cv2.rectangle(out, (x1, y1), (x2 - 1, y2 - 1), colour, 1)
        label = f"{s.class_name} {s.score:.2f} z={s.position_camera_m[2]:.3f}m"
        cv2.putText(out, label, (x1, max(y1 - 3, 8)), cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
    for skipped in result.not_localised:
        x1, y1, x2, y2 = (int(round(v)) for v in skipped["box_xyxy"])
        cv2.rectangle(out, (x1, y1), (x2 - 1, y2 - 1), (160, 160, 160), 1)
    return out
