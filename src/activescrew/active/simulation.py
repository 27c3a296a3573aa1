"""Running the loop in the simulated cell and scoring it against the simulator's truth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from activescrew.active.config import ActiveLoopConfig
from activescrew.active.loop import ActiveScrewDetector, BoxRefiner, ScrewDetector
from activescrew.active.records import Detections2D, LoopResult
from activescrew.geometry.transforms import angle_between

# A post-detected screw matches a truth screw of the same class within this distance, m.
MATCH_RADIUS_M = 0.010
# Truth screws less visible than this in a frame are ignore regions for mAP (as in the datasets).
CROWD_VISIBLE_FRACTION = 0.3
CLASS_NAMES = ("hex_screw", "hex_nut")


@dataclass
class Episode:
    """One simulated run: the loop's result, the start frame's detections and truth, and the scores."""

    seed: int
    result: LoopResult
    truth: dict[str, Any]  # the JSON "truth" block
    start_truth: list[Any]  # ScrewTruth of the start frame
    final_truth: list[Any]  # ScrewTruth of the post-detection frame
    start_detections: Detections2D | None
    final_detections: Detections2D | None


def score_episode(cell: Any, result: LoopResult) -> dict[str, Any]:
    """Final angle error (deg), target position error (mm) and per-screw matches against the truth."""
    truth: dict[str, Any] = {"final_angle_error_deg": None, "target_position_error_mm": None, "screws": []}
    screws = cell.screws
    if result.iterations and result.iterations[-1].target_position_base_m is not None:
        last = result.iterations[-1]
        estimate = last.target_position_base_m
        target = min(screws, key=lambda s: float(np.linalg.norm(s.position_base_m - estimate)))
        truth["target_screw_id"] = int(target.screw_id)
        truth["target_position_error_mm"] = round(1000 * float(np.linalg.norm(target.position_base_m - estimate)), 4)
        camera_z = last.T_base_camera[:3, 2]
        truth["final_angle_error_deg"] = round(
            float(np.degrees(angle_between(camera_z, -target.surface_normal_base))), 4
        )
        if last.normal_base is not None:
            truth["normal_error_deg"] = round(
                float(np.degrees(angle_between(last.normal_base, target.surface_normal_base))), 4
            )
    used: set[int] = set()
    for screw in result.screws:
        candidates = [s for s in screws if s.class_name == screw.class_name and s.screw_id not in used]
        row: dict[str, Any] = {"class": screw.class_name, "matched_screw_id": None}
        if candidates:
            best = min(candidates, key=lambda s: float(np.linalg.norm(s.position_base_m - screw.position_base_m)))
            distance = float(np.linalg.norm(best.position_base_m - screw.position_base_m))
            if distance <= MATCH_RADIUS_M:
                used.add(best.screw_id)
                row.update(
                    matched_screw_id=int(best.screw_id),
                    position_error_mm=round(1000 * distance, 4),
                    axis_error_deg=round(float(np.degrees(angle_between(best.axis_base, screw.axis_base))), 4),
                )
        truth["screws"].append(row)
    matched = [r for r in truth["screws"] if r["matched_screw_id"] is not None]
    truth["matched"] = len(matched)
    truth["median_position_error_mm"] = (
        round(float(np.median([r["position_error_mm"] for r in matched])), 4) if matched else None
    )
    return truth


def run_episode(
    cell: Any,
    detector: ScrewDetector,
    seed: int,
    config: ActiveLoopConfig | None = None,
    start: str = "oblique",
    box_refiner: BoxRefiner | None = None,
) -> Episode:
    """Put the camera at a sampled start view (``oblique``: 25-65 deg off a screw's normal), run the loop."""
    cell.reset_view(start, rng=seed)
    start_frame_truth: list[Any] = []
    start_detections: list[Detections2D] = []

    def remember_start(record: Any) -> None:
        # called before the next capture, so the cell's truth is still that of this record's frame
        if record.index == 0:
            start_detections.append(record.detections)
            start_frame_truth.append(list(cell.ground_truth()))

    loop = ActiveScrewDetector(
        detector,
        cell.camera,
        cell.arm,
        config,
        cell.config.limits,
        on_iteration=remember_start,
        box_refiner=box_refiner,
    )
    result = loop.run()
    if not start_detections and result.iterations:
        # the loop stopped during its first move, before the callback; no frame was captured since,
        # so the start view still counts for the "Normal" row
        start_detections.append(result.iterations[0].detections)
        start_frame_truth.append(list(cell.ground_truth()))
    final_truth = list(cell.ground_truth())
    return Episode(
        seed=seed,
        result=result,
        truth=score_episode(cell, result),
        start_truth=start_frame_truth[0] if start_frame_truth else [],
        final_truth=final_truth,
        start_detections=start_detections[0] if start_detections else None,
        final_detections=result.post_detections,
    )


def coco_frame(image_id: int, truth: list[Any], width: int, height: int) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """COCO image entry and annotations of one frame's truth (hardly visible screws are crowd)."""
    image = {"id": image_id, "width": width, "height": height, "file_name": f"{image_id}.png"}
    annotations = []
    for s in truth:
        if s.box_xyxy is None:
            continue
        x1, y1, x2, y2 = s.box_xyxy
        annotations.append(
            {
                "image_id": image_id,
                "category_id": int(s.class_id) + 1,
                "bbox": [float(x1), float(y1), float(x2 - x1), float(y2 - y1)],
                "area": float((x2 - x1) * (y2 - y1)),
                "iscrowd": int(s.visible_fraction < CROWD_VISIBLE_FRACTION),
            }
        )
    return image, annotations


def coco_predictions(image_id: int, detections: Detections2D | None) -> list[dict[str, Any]]:
    if detections is None:
        return []
    out = []
    for box, score, label in zip(detections.boxes_xyxy, detections.scores, detections.labels, strict=True):
        x1, y1, x2, y2 = (float(v) for v in box)
        out.append(
            {
                "image_id": image_id,
                "category_id": int(label) + 1,
                "bbox": [x1, y1, x2 - x1, y2 - y1],
                "score": float(score),
            }
        )
    return out


def coco_categories() -> list[dict[str, Any]]:
    return [{"id": i + 1, "name": n} for i, n in enumerate(CLASS_NAMES)]
