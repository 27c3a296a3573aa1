"""The closed alignment loop of Active Screw Detection (paper Fig. 2 and Fig. 4)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.active.config import ActiveLoopConfig
from activescrew.active.localize import ScrewFit, TooFewPoints, box_depth_m, fit_screw, plausible_head_height
from activescrew.active.records import Detections2D, IterationRecord, LocalizedScrew, LoopResult
from activescrew.geometry.plane import PlaneFitError
from activescrew.geometry.transforms import (
    angle_between,
    invert,
    look_along,
    make_transform,
    rotate_vectors,
    rotation_from_rotvec,
    transform_points,
)
from activescrew.hardware.interfaces import (
    Arm,
    ArmError,
    Camera,
    CollisionError,
    FrameError,
    RGBDFrame,
    UnreachablePose,
)
from activescrew.hardware.safety import SafetyLimits, UnsafeMotion, check_standoff
from activescrew.perception.refine import BoxRefineConfig, refine_boxes
from activescrew.perception.segment import SegmentationError

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

# Two boxes whose screw depths differ by less than this are tied for "nearest to the arm", m.
_DEPTH_TIE_M = 0.005
# A box whose centre is within its own size (or this many px) of where the previous target estimate
# projects is the same screw.
_TRACK_RADIUS_PX = 20.0


class ScrewDetector(Protocol):
    """Anything with ``detect(rgb) -> result`` whose result has boxes_xyxy, scores, labels, class_names."""

    def detect(self, rgb: NDArray[np.uint8]) -> Any: ...


class _Abort(Exception):
    def __init__(self, outcome: str, message: str) -> None:
        super().__init__(message)
        self.outcome = outcome
        self.message = message


class BoxRefiner(Protocol):
    """Anything with ``refine(rgb, depth_m, boxes_xyxy) -> boxes [N, 4]`` (px), such as
    ``activescrew.detection.refiner.BoxRefiner`` (a network trained on RGB-D crops)."""

    def refine(self, rgb: NDArray[np.uint8], depth_m: NDArray[np.float32], boxes_xyxy: Any) -> Any: ...


def refined_detections(
    frame: RGBDFrame,
    detections: Detections2D,
    config: BoxRefineConfig | None,
    seed: int = 0,
    refiner: BoxRefiner | None = None,
) -> Detections2D:
    """The detections with every box tightened: by ``refiner`` when given, else to the raised depth
    region of ``frame`` (``refine_boxes`` with ``config``); unchanged when both are None."""
    if len(detections) == 0 or (refiner is None and config is None):
        return detections
    if refiner is not None:
        boxes = np.asarray(refiner.refine(frame.rgb, frame.depth_m, detections.boxes_xyxy), dtype=np.float32)
        if boxes.shape != detections.boxes_xyxy.shape:
            raise ValueError(
                f"box refiner returned boxes of shape {boxes.shape} for {detections.boxes_xyxy.shape}"
            )
    else:
        assert config is not None
        boxes = refine_boxes(
            frame.depth_m, frame.intrinsics, detections.boxes_xyxy, config, seed
        ).astype(np.float32)
    return replace(detections, boxes_xyxy=boxes)


def as_detections(result: Any) -> Detections2D:
    """Normalise a detector's result into Detections2D (float32 boxes [K, 4], scores, int64 labels)."""
    boxes = np.asarray(result.boxes_xyxy, dtype=np.float32).reshape(-1, 4)
    return Detections2D(
        boxes_xyxy=boxes,
        scores=np.asarray(result.scores, dtype=np.float32).reshape(-1),
        labels=np.asarray(result.labels, dtype=np.int64).reshape(-1),
        class_names=list(result.class_names),
        verified=None if getattr(result, "verified", None) is None else list(result.verified),
    )


def detect_frame(detector: ScrewDetector, frame: RGBDFrame) -> Detections2D:
    """``detector``'s boxes in ``frame``; a detector that also reads depth (``detect_rgbd(rgb, depth_m)``,
    such as a verified one) gets the frame's depth."""
    with_depth = getattr(detector, "detect_rgbd", None)
    if with_depth is not None:
        return as_detections(with_depth(frame.rgb, frame.depth_m))
    return as_detections(detector.detect(frame.rgb))


class ActiveScrewDetector:
    """Aligns the eye-in-hand camera with the nearest screw's surface normal, then localises every screw.

    ``run()`` never raises for the failures the loop knows (see records.OUTCOMES); after any abort it
    commands no further motion (a move refused midway is first taken back along its path,
    ``config.retrace_refused_moves``, and the alternatives are tried from there). ``on_iteration``
    is called with each finished IterationRecord.
    ``box_refiner`` (a trained network, ``activescrew.detection.refiner``) tightens the
    post-detection boxes; without one, ``config.box_refinement``'s depth rule does.
    """

    def __init__(
        self,
        detector: ScrewDetector,
        camera: Camera,
        arm: Arm,
        config: ActiveLoopConfig | None = None,
        limits: SafetyLimits | None = None,
        on_iteration: Callable[[IterationRecord], None] | None = None,
        box_refiner: BoxRefiner | None = None,
    ) -> None:
        self.detector = detector
        self.box_refiner = box_refiner
        self.camera = camera
        self.arm = arm
        self.config = config or ActiveLoopConfig()
        self.limits = limits or SafetyLimits()
        self.on_iteration = on_iteration

    # --- public ------------------------------------------------------------------------------
    def run(self, first_target_base_m: ArrayLike | None = None) -> LoopResult:
        """Align, post-detect and localise; failures are outcomes of the result, never exceptions.

        ``first_target_base_m`` (base frame, m): align with the box where this point projects in the
        first view (the way later iterations track their target) instead of b_min, the nearest box.
        """
        cfg = self.config
        iterations: list[IterationRecord] = []
        previous_target: FloatArray | None = (
            None if first_target_base_m is None else np.asarray(first_target_base_m, dtype=float).reshape(3)
        )
        try:
            record: IterationRecord | None = None
            for index in range(cfg.max_iterations):
                record = self._observe(index, previous_target)
                iterations.append(record)
                assert record.target_position_base_m is not None and record.normal_base is not None
                if self._aligned(record):
                    if self.on_iteration:
                        self.on_iteration(record)
                    return self._post_detect("converged", "aligned within tolerance", iterations, record)
                before = self._camera_pose()
                try:
                    if previous_target is None:
                        self._move_over_nearest_reachable(record)
                    else:
                        self._move_over_target(record)
                    record.alignment_fraction = 1.0
                except _Abort as refusal:
                    if not self._refused_in_place(refusal, before):
                        raise
                    if not self._move_as_near_as_reachable(record):
                        if not self._partially_aligned(iterations[:-1]):
                            raise
                        # the arm is as near the aligned pose as it goes: post-detect from here
                        if self.on_iteration:
                            self.on_iteration(record)
                        return self._post_detect(
                            "partially_aligned",
                            f"{record.angle_error_deg:.1f} deg off the normal; nearer poses refused: {refusal.message}",
                            iterations,
                            record,
                        )
                previous_target = record.target_position_base_m
                if self.on_iteration:
                    self.on_iteration(record)
            # not converged: localise from the view the last move reached
            final = self._observe(cfg.max_iterations, previous_target, for_post=True)
            iterations.append(final)
            if self._aligned(final):  # the last move arrived: the view it reached meets the tolerance
                return self._post_detect(
                    "converged", f"aligned within tolerance after {cfg.max_iterations} moves", iterations, final
                )
            if self._partially_aligned(iterations[:-1]):
                return self._post_detect(
                    "partially_aligned",
                    f"the aligned pose is out of reach; {final.angle_error_deg:.1f} deg off the normal after "
                    f"{cfg.max_iterations} iterations",
                    iterations,
                    final,
                )
            return self._post_detect(
                "not_converged",
                f"angle/centre still outside tolerance after {cfg.max_iterations} iterations",
                iterations,
                final,
            )
        except _Abort as abort:
            self._stop_quietly()
            log.warning("active loop aborted: %s (%s)", abort.outcome, abort.message)
            return LoopResult(outcome=abort.outcome, message=abort.message, iterations=iterations, screws=[])

    # --- steps -------------------------------------------------------------------------------
    def _capture(self) -> tuple[RGBDFrame, FloatArray, float]:
        t0 = time.perf_counter()
        last_error: Exception | None = None
        for _ in range(self.config.frame_retries + 1):
            try:
                frame = self.camera.read()
                break
            except FrameError as exc:
                last_error = exc
        else:
            raise _Abort("camera_failed", f"no usable frame after {self.config.frame_retries + 1} reads: {last_error}")
        try:
            T_base_camera = frame.T_base_camera if frame.T_base_camera is not None else self.arm.camera_pose()
        except ArmError as exc:
            raise _Abort("arm_failed", f"cannot read the arm pose: {exc}") from None
        return frame, np.asarray(T_base_camera, dtype=float), 1000 * (time.perf_counter() - t0)

    def _detect(self, frame: RGBDFrame) -> tuple[Detections2D, float]:
        t0 = time.perf_counter()
        detections = detect_frame(self.detector, frame)
        return detections, 1000 * (time.perf_counter() - t0)

    def _observe(self, index: int, previous_target: FloatArray | None, for_post: bool = False) -> IterationRecord:
        cfg = self.config
        frame, T_base_camera, capture_ms = self._capture()
        detections, detect_ms = self._detect(frame)
        backoffs = 0
        move_s = 0.0
        while len(detections) == 0:
            if backoffs >= cfg.no_screw_backoffs:
                raise _Abort(
                    "no_screws", f"no screw detected (after {backoffs} back-off(s) of {cfg.no_screw_backoff_m} m)"
                )
            backoffs += 1
            T_back = T_base_camera @ make_transform(translation=[0.0, 0.0, -cfg.no_screw_backoff_m])
            move_s += self._move_camera(T_back)[0]
            frame, T_base_camera, capture_ms = self._capture()
            detections, detect_ms = self._detect(frame)
        record = IterationRecord(index=index, frame=frame, T_base_camera=T_base_camera, detections=detections)
        record.move_s = move_s
        record.timings_ms.update(capture=capture_ms, detect=detect_ms)

        t0 = time.perf_counter()
        nearest = self._nearest_order(frame, detections)
        target = self._choose_target(frame, T_base_camera, detections, previous_target, nearest)
        candidates = [target, *(i for i in nearest if i != target)]
        last = min(cfg.target_fallbacks, len(candidates) - 1)
        # when b_min is chosen freely, a fit whose raised part is no fastener head (a printed hexagon, a
        # flat false detection, a cable above) is kept only if no next-nearest box does better
        judge_head = previous_target is None
        kept: tuple[int, tuple[ScrewFit, int]] | None = None
        for attempt, candidate in enumerate(candidates[: last + 1]):
            try:
                fit = self._fit_target(frame, detections.boxes_xyxy[candidate], index)
            except _Abort as exc:
                # a box Otsu cannot split is rarely a screw, and one whose background gives no plane
                # (seen edge-on, too few inliers) gives no normal: the next-nearest box is the better target
                if kept is None and (exc.outcome not in ("segmentation_failed", "plane_fit_failed") or attempt >= last):
                    raise
                log.info("box %d not fitted (%s): trying the next-nearest", candidate, exc.message)
                continue
            if not judge_head or self._plausible_head(fit[0]):
                kept = (candidate, fit)
                break
            log.info("box %d: raised part %.1f mm high is no fastener head", candidate, 1000 * fit[0].head_height_m)
            kept = kept or (candidate, fit)
        assert kept is not None
        self._set_target(record, *kept)
        record.timings_ms["perception"] = 1000 * (time.perf_counter() - t0)
        return record

    def _camera_pose(self) -> FloatArray:
        try:
            return np.asarray(self.arm.camera_pose(), dtype=float)
        except ArmError as exc:
            raise _Abort("arm_failed", f"cannot read the arm pose: {exc}") from None

    def _refused_in_place(self, refusal: _Abort, before: FloatArray) -> bool:
        """True when the arm refused a move (safety, reach, collision) and has not moved."""
        refused = refusal.outcome in ("unsafe_motion", "unreachable", "collision")
        return refused and bool(np.allclose(self._camera_pose(), before, atol=1e-6))

    @staticmethod
    def _partially_aligned(iterations: list[IterationRecord]) -> bool:
        """True when the last move of these iterations turned only part of the way."""
        last = iterations[-1].alignment_fraction if iterations else None
        return last is not None and last < 1.0

    def _move_as_near_as_reachable(self, record: IterationRecord) -> bool:
        """After the arm refused the aligned pose in place: the aligned pose with the camera turned
        about its axis (``config.refused_pose_rolls_deg``; the camera sits beside the flange, so a roll
        moves the flange, for example above the camera instead of below it), then the camera turned
        about the target only a fraction of the way from its line of sight to -normal
        (``config.partial_alignment_fractions``) with the current roll and then with those rolls; the
        first pose the arm accepts. False when it accepts none (nothing moved)."""
        assert record.normal_base is not None and record.target_position_base_m is not None
        assert record.plane is not None
        cfg = self.config
        target = record.target_position_base_m
        sight = target - record.T_base_camera[:3, 3]
        sight = sight / np.linalg.norm(sight)
        aligned = -record.normal_base / np.linalg.norm(record.normal_base)
        axis = np.cross(sight, aligned)
        angle = angle_between(sight, aligned)
        if np.linalg.norm(axis) < 1e-9:
            axis, angle = np.zeros(3), 0.0  # already looking along the normal: only rolls are left
        else:
            axis = axis / np.linalg.norm(axis)
        up_hint = -record.T_base_camera[:3, 1]
        rolls = [0.0, *cfg.refused_pose_rolls_deg]
        options = [(1.0, r) for r in rolls[1:]]
        options += [(f, r) for r in rolls for f in cfg.partial_alignment_fractions if angle > 0]
        for fraction, roll_deg in options:
            direction = rotation_from_rotvec(axis * (fraction * angle)) @ sight
            hint = rotation_from_rotvec(direction * np.radians(roll_deg)) @ up_hint
            T_target = look_along(-direction, target, cfg.standoff_m, hint)
            before = self._camera_pose()
            try:
                self._move_record_camera(record, T_target)
            except _Abort as exc:
                if self._refused_in_place(exc, before):
                    continue
                raise
            record.alignment_fraction = fraction
            log.info("aligned pose refused; turned %.0f %% of the way (%.1f deg), rolled %.0f deg",
                     100 * fraction, np.degrees(fraction * angle), roll_deg)
            return True
        return False

    def _plausible_head(self, fit: ScrewFit) -> bool:
        return plausible_head_height(fit.head_height_m, fit.head_height_points, self.config.head_height_range_m)

    def _set_target(self, record: IterationRecord, target: int, fit: tuple[ScrewFit, int]) -> None:
        """Fill the record's target fields from the fit of box ``target``."""
        record.target_index = target
        record.margin_px = fit[1]
        screw_fit = fit[0]
        record.segmentation = screw_fit.segmentation
        record.background_points_camera = screw_fit.background_points
        record.plane = screw_fit.plane
        record.normal_camera = screw_fit.plane.normal
        record.normal_base = rotate_vectors(record.T_base_camera, screw_fit.plane.normal)
        record.target_position_base_m = transform_points(record.T_base_camera, screw_fit.top_centre_m)
        record.angle_error_deg = float(np.degrees(angle_between([0.0, 0.0, 1.0], -screw_fit.plane.normal)))
        x1, y1, x2, y2 = record.detections.boxes_xyxy[target]
        k = record.frame.intrinsics
        record.centre_error_px = float(np.hypot((x1 + x2) / 2 - 0.5 - k.cx, (y1 + y2) / 2 - 0.5 - k.cy))

    def _move_over_nearest_reachable(self, record: IterationRecord) -> None:
        """The first move: when the arm refuses the pose over b_min before moving at all (outside the
        safety envelope, unreachable, in collision), align with the next-nearest box instead, at most
        ``target_fallbacks`` times. Nothing is sent for a refused pose."""
        cfg = self.config
        first = record.target_index
        assert first is not None
        tried = {first}
        order: list[int] | None = None
        for attempt in range(cfg.target_fallbacks + 1):
            before = self._camera_pose()
            try:
                self._move_over_target(record)
                return
            except _Abort as exc:
                if not self._refused_in_place(exc, before):
                    raise
                refusal = exc
            if attempt >= cfg.target_fallbacks:
                break
            if order is None:  # only a refusal needs it
                order = self._nearest_order(record.frame, record.detections)
            for candidate in (i for i in order if i not in tried):
                tried.add(candidate)
                try:
                    fit = self._fit_target(record.frame, record.detections.boxes_xyxy[candidate], record.index)
                except _Abort:
                    continue
                if not self._plausible_head(fit[0]):
                    continue
                log.info("pose over box %d refused (%s); aligning with box %d", record.target_index,
                         refusal.message, candidate)
                self._set_target(record, candidate, fit)
                break
            else:
                break
        if record.target_index != first:
            # every box refused: b_min stays the target (of a partial alignment, or of the abort)
            self._set_target(record, first, self._fit_target(record.frame, record.detections.boxes_xyxy[first],
                                                             record.index))
        raise refusal

    def _choose_target(
        self,
        frame: RGBDFrame,
        T_base_camera: FloatArray,
        detections: Detections2D,
        previous_target: FloatArray | None,
        nearest: list[int],
    ) -> int:
        """b_min: ``nearest[0]``, the box whose screw is nearest the camera (``_nearest_order``).

        After the first iteration the box where the previous target estimate projects is kept, so a
        move that brings another screw closer does not switch targets.
        """
        k = frame.intrinsics
        centres = np.array(
            [[(b[0] + b[2]) / 2 - 0.5 - k.cx, (b[1] + b[3]) / 2 - 0.5 - k.cy] for b in detections.boxes_xyxy]
        )
        if previous_target is not None:
            # track in the image: the box nearest to where the previous estimate projects
            p = transform_points(invert(T_base_camera), previous_target)
            if p[2] > 0:
                uv = np.array([k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy])
                boxes = detections.boxes_xyxy
                size = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
                dist = np.hypot(centres[:, 0] + k.cx - uv[0], centres[:, 1] + k.cy - uv[1])
                best = int(np.argmin(dist))
                if dist[best] < max(float(size[best]), _TRACK_RADIUS_PX):
                    return best
        return nearest[0]

    def _nearest_order(self, frame: RGBDFrame, detections: Detections2D) -> list[int]:
        """Box indices nearest-screw first (camera-frame depth in 1 cm buckets, then distance to the centre)."""
        k = frame.intrinsics
        boxes = detections.boxes_xyxy
        depths = np.array([box_depth_m(frame.depth_m, b, self.config.min_depth_m) for b in boxes])
        du = (boxes[:, 0] + boxes[:, 2]) / 2 - 0.5 - k.cx
        dv = (boxes[:, 1] + boxes[:, 3]) / 2 - 0.5 - k.cy
        centre_dist = np.hypot(du, dv)
        tie_bucket = np.floor(np.where(np.isfinite(depths), depths, 1e9) / _DEPTH_TIE_M)
        return [int(i) for i in np.lexsort((centre_dist, tie_bucket))]

    def _fit_target(self, frame: RGBDFrame, box: NDArray[np.float32], index: int) -> tuple[ScrewFit, int]:
        cfg = self.config
        margins = (cfg.margin_px, *cfg.widen_margins_px)
        last: Exception | None = None
        for margin in margins:
            try:
                fit = fit_screw(
                    frame.rgb,
                    frame.depth_m,
                    box,
                    frame.intrinsics,
                    margin_px=margin,
                    **cfg.screw_fit_options(),
                    seed=cfg.seed + index,
                )
                return fit, margin
            except TooFewPoints as exc:
                last = exc
            except SegmentationError as exc:
                raise _Abort("segmentation_failed", str(exc)) from None
            except PlaneFitError as exc:
                raise _Abort("plane_fit_failed", str(exc)) from None
        raise _Abort("too_few_background_points", f"{last} (margins tried: {list(margins)} px)")

    def _aligned(self, record: IterationRecord) -> bool:
        assert record.angle_error_deg is not None and record.centre_error_px is not None
        return (
            record.angle_error_deg < self.config.angle_tolerance_deg
            and record.centre_error_px < self.config.centre_tolerance_px
        )

    def _move_over_target(self, record: IterationRecord) -> None:
        assert record.normal_base is not None and record.target_position_base_m is not None
        assert record.plane is not None
        up_hint = -record.T_base_camera[:3, 1]  # keep the current roll: image up stays where it is
        T_target = look_along(record.normal_base, record.target_position_base_m, self.config.standoff_m, up_hint)
        self._move_record_camera(record, T_target)

    def _move_record_camera(self, record: IterationRecord, T_target: FloatArray) -> None:
        """Check ``T_target`` (T_base_camera) against the minimum standoff from the record's plane, move
        there and note the move in the record."""
        assert record.plane is not None and record.normal_base is not None
        record.T_base_camera_target = T_target
        plane_point_base = transform_points(record.T_base_camera, record.plane.point)
        try:
            check_standoff(T_target, plane_point_base, record.normal_base, self.limits)
        except UnsafeMotion as exc:
            raise _Abort("unsafe_motion", f"target camera pose refused: {exc}") from None
        t0 = time.perf_counter()
        move_s, steps = self._move_camera(T_target)
        record.move_s += move_s
        record.move_steps = steps
        record.timings_ms["move"] = 1000 * (time.perf_counter() - t0)

    def _move_camera(self, T_base_camera_target: FloatArray) -> tuple[float, int]:
        """Move the camera through the arm's safety-capped steps until it arrives; returns (s, steps)."""
        T_base_tcp = T_base_camera_target @ invert(self.arm.T_tcp_camera)
        total, steps_taken = 0.0, 0
        try:
            T_start_tcp = self.arm.tcp_pose()
            for step in range(1, self.config.max_steps_per_move + 1):
                result = self.arm.move_to(T_base_tcp)
                total += result.duration_s
                steps_taken = step
                if not result.clamped:
                    return total, step
        except (UnsafeMotion, CollisionError, UnreachablePose) as exc:
            outcome = (
                "unsafe_motion" if isinstance(exc, UnsafeMotion)
                else "collision" if isinstance(exc, CollisionError) else "unreachable"
            )
            message = f"move refused by the safety envelope: {exc}" if outcome == "unsafe_motion" else str(exc)
            if steps_taken and self.config.retrace_refused_moves:
                message += self._retrace(T_start_tcp)
            raise _Abort(outcome, message) from None
        except ArmError as exc:
            raise _Abort("arm_failed", str(exc)) from None
        raise _Abort("unreachable", f"the arm did not arrive within {self.config.max_steps_per_move} capped steps")

    def _retrace(self, T_start_tcp: FloatArray) -> str:
        """Back along the path just taken to where a refused move began (that path was checked step by
        step on the way); what happened, for the refusal's message. Exceptions stay inside."""
        try:
            for _ in range(self.config.max_steps_per_move):
                if not self.arm.move_to(T_start_tcp).clamped:
                    return " (moved back to where the move began)"
        except (ArmError, UnsafeMotion) as exc:
            return f" (moving back to where the move began failed: {exc})"
        return " (moving back to where the move began did not arrive)"

    def _post_detect(
        self, outcome: str, message: str, iterations: list[IterationRecord], record: IterationRecord
    ) -> LoopResult:
        """Localise every screw detected in the final view (its detections are the post-detection)."""
        cfg = self.config
        frame, T_base_camera = record.frame, record.T_base_camera
        t0 = time.perf_counter()
        screws: list[LocalizedScrew] = []
        assert record.plane is not None
        detections = record.detections
        if cfg.refine_boxes:
            detections = refined_detections(frame, detections, cfg.box_refinement, cfg.seed, self.box_refiner)
        record.timings_ms["refine"] = 1000 * (time.perf_counter() - t0)
        for i, box in enumerate(detections.boxes_xyxy):
            try:
                fit = fit_screw(
                    frame.rgb,
                    frame.depth_m,
                    box,
                    frame.intrinsics,
                    margin_px=cfg.margin_px,
                    **cfg.screw_fit_options(),
                    seed=cfg.seed + 1000 + i,
                )
            except (SegmentationError, TooFewPoints, PlaneFitError) as exc:
                log.info("post-detection: box %s not localised: %s", np.round(box, 1).tolist(), exc)
                continue
            axis_camera = fit.plane.normal
            screws.append(
                LocalizedScrew(
                    class_name=detections.class_names[i],
                    score=float(detections.scores[i]),
                    box_xyxy=np.asarray(box, dtype=float),
                    position_camera_m=fit.top_centre_m,
                    axis_camera=axis_camera,
                    position_base_m=transform_points(T_base_camera, fit.top_centre_m),
                    axis_base=rotate_vectors(T_base_camera, axis_camera),
                    plane_inliers=int(fit.plane.inliers.sum()),
                    head_height_m=fit.head_height_m,
                    head_height_points=fit.head_height_points,
                    verified=None if detections.verified is None else detections.verified[i],
                )
            )
        record.timings_ms["post"] = 1000 * (time.perf_counter() - t0)
        return LoopResult(
            outcome=outcome,
            message=message,
            iterations=iterations,
            screws=screws,
            post_frame=frame,
            post_detections=detections,
            post_detections_as_detected=record.detections,
            post_T_base_camera=T_base_camera,
        )

    def _stop_quietly(self) -> None:
        try:
            self.arm.stop()
        except Exception as exc:  # the arm may be the thing that failed
            log.warning("arm.stop() after abort failed: %s", exc)
