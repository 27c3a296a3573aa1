"""The whole-pack run: scan views, the active loop per new screw cluster, revisits, fusion, order.

For each scan viewpoint the camera moves there and pre-detects; every box is localised from that
(usually oblique) view. Screws not yet seen from an aligned view are grouped into clusters on one
surface, and the active loop aligns the camera with one screw of each cluster: its post-detection
localises the neighbours from the same aligned view. After the scan, screws seen only obliquely
are revisited. Every detection is kept with its camera pose and fused at the end.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activescrew.active.config import ActiveLoopConfig
from activescrew.active.localize import (
    FASTENER_HEAD_HEIGHT_RANGE_M,
    ScrewFit,
    TooFewPoints,
    box_centre_ray,
    box_depth_m,
    fit_screw,
    occluded_edges,
    occluded_top_centre,
    plausible_head_height,
    refit_plane_behind,
)
from activescrew.active.loop import ActiveScrewDetector, BoxRefiner, ScrewDetector, detect_frame
from activescrew.active.records import LoopResult
from activescrew.geometry.plane import PlaneFitError
from activescrew.geometry.transforms import (
    angle_between,
    invert,
    look_along,
    rotate_vectors,
    transform_points,
)
from activescrew.hardware.interfaces import (
    Arm,
    ArmError,
    Camera,
    CameraDisconnected,
    CollisionError,
    DeviceError,
    FrameError,
    MoveResult,
    RGBDFrame,
    UnreachablePose,
)
from activescrew.hardware.safety import SafetyLimits, UnsafeMotion, check_standoff
from activescrew.mapping.confirm import ConfirmConfig, confirmation_candidates, confirmation_pose
from activescrew.mapping.coverage import (
    CoverageConfig,
    SurfaceSamples,
    mark_detected,
    next_look_past_view,
    occluder_cloud,
    sample_surfaces,
    update_coverage,
)
from activescrew.mapping.fusion import FusedScrew, FusionConfig, Observation, ViewRecord, fuse
from activescrew.mapping.order import plan_order, tour_length_and_cost
from activescrew.mapping.pattern import (
    PatternConfig,
    gap_view,
    looks_hidden,
    one_surface,
    pattern_gaps,
    supported,
)
from activescrew.mapping.plan import Reachable, ScanConfig, ScanPlan, ik_reachability, lowest_z_m, reachable_roll
from activescrew.perception.segment import SegmentationError
from activescrew.sim import ur10e

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

PHASES = ("scan", "align", "revisit", "look_past", "gap", "confirm")


# the view kinds whose detection may be tiled: every kind but the active loop's own views
TILED_PHASES = tuple(phase for phase in PHASES if phase not in ("align", "revisit"))


@dataclass(frozen=True)
class MapConfig:
    """The whole-pack run."""

    scan: ScanConfig = field(default_factory=ScanConfig)  # scan viewpoints
    fusion: FusionConfig = field(default_factory=FusionConfig)  # association and weighting
    loop: ActiveLoopConfig = field(default_factory=ActiveLoopConfig)  # the active loop for each cluster
    cluster_radius_m: float = 0.12  # unaligned screws this close to a cluster's first share its alignment, m
    cluster_angle_deg: float = 10.0  # ...when their axes agree within this, deg
    attempted_radius_m: float = 0.015  # a screw this close to an earlier alignment target is not retried, m
    revisit: bool = True  # revisit screws seen only obliquely after the scan
    # take a scan or look-past view rolled by 180 deg when that turns the camera less from where it is: the
    # image covers the same ground, and the wrist need not spin (half a turn takes 6.3 s at 0.5 rad/s)
    least_turn_roll: bool = True
    look_past_views: int = 10  # at most this many views past occluders at surface parts still hidden (0: off)
    coverage: CoverageConfig = field(default_factory=CoverageConfig)  # what counts as hidden; look-past views
    pattern: PatternConfig = field(default_factory=PatternConfig)  # views at gaps in the screw patterns
    confirm: ConfirmConfig = field(default_factory=ConfirmConfig)  # closer second looks at weak sightings
    max_alignments: int = 300  # active-loop runs at most (scan and revisits together)
    border_px: float = 2.0  # boxes this close to the image border are truncated (weighted down), px
    box_centre_height: float = 0.5  # the box centre images the axis at this fraction of the head, -
    # a box cut short by a part in front of the head (or the image border) places the head by its other
    # edges: a cylinder fitted to them (active.localize.occluded_top_centre), not by the box centre
    occluded_box_fit: bool = True
    occluded_head_height_m: float = 0.004  # ...for a head without depth on it, this tall, m
    # a head whose depth lies under the fitted plane (a busbar or cable above it took the fit) is placed
    # on a second plane fitted to the background behind the first (active.localize.refit_plane_behind)
    # when that estimate agrees with the depth in the box (``depth_check_m``) and the first did not
    plane_behind: bool = True
    max_box_aspect: float = 1.6  # boxes longer than this / cos(view angle) are partly hidden, -
    depth_check_m: float = 0.010  # estimates this far from the depth inside their box are unreliable, m
    # a box whose raised part (head height above the local plane) is lower than this is a print, a
    # hole or a flat part, not a fastener: it is not used, m
    min_head_height_m: float = FASTENER_HEAD_HEIGHT_RANGE_M[0]
    # ...and one whose raised part is higher looks at something above the screw (a cable), m
    max_head_height_m: float = FASTENER_HEAD_HEIGHT_RANGE_M[1]
    retreat_m: float = 0.2  # a refused move first rises this far (at most to the start height), m
    # when even the move to the start pose is refused, step back this many of the steps taken since the
    # arm left it, then try again (until the arm is back where it left the start pose), steps
    retrace_chunk_steps: int = 10
    depth_stride: int = 4  # keep every n-th depth pixel of each view for negative evidence
    turn_cost_m_per_rad: float = 0.2  # unscrewing order: cost of an approach-direction change, m/rad
    # views of these phases are also detected in overlapping tiles zoomed by ``tile_zoom`` (a network
    # detector's ``tiled``): heads seen steeply are 5-16 px boxes that the network finds more often in
    # the tiles; of "scan", "look_past", "gap", "confirm"; empty, or a zoom of 1: off. The scan and gap
    # views by default: in the look-past and confirmation views the tiles' false boxes cost more than
    # their finds (docs/mapping.md, "This version's figures")
    tiled_phases: tuple[str, ...] = ("scan", "gap")
    tile_zoom: float = 1.75  # each tile spans 1/zoom of the frame's width and height, -
    tile_max_box_px: float = 40.0  # boxes from the tiles are kept only up to this longer side, px

    def __post_init__(self) -> None:
        unknown = sorted(set(self.tiled_phases) - set(TILED_PHASES))
        if unknown:
            raise ValueError(f"MapConfig.tiled_phases: {unknown} not among {TILED_PHASES}")
        if self.tile_zoom < 1 or self.tile_max_box_px <= 0:
            raise ValueError(
                f"MapConfig: need tile_zoom >= 1 and tile_max_box_px > 0, got {self.tile_zoom}, {self.tile_max_box_px}"
            )
        if not 0 <= self.min_head_height_m < self.max_head_height_m:
            raise ValueError(
                f"MapConfig: need 0 <= min_head_height_m < max_head_height_m, got "
                f"{self.min_head_height_m} and {self.max_head_height_m}"
            )
        if (
            self.cluster_radius_m < 0 or self.max_alignments < 0 or self.look_past_views < 0
            or self.depth_stride < 1 or self.retrace_chunk_steps < 1
        ):
            raise ValueError(
                "MapConfig: cluster_radius_m, max_alignments, look_past_views must be >= 0 and depth_stride, "
                "retrace_chunk_steps >= 1"
            )
        if self.occluded_head_height_m <= 0:
            raise ValueError(f"MapConfig: occluded_head_height_m must be > 0, got {self.occluded_head_height_m}")
        if not 0.0 <= self.cluster_angle_deg <= 90.0:
            raise ValueError(f"MapConfig.cluster_angle_deg must be in [0, 90] deg, got {self.cluster_angle_deg}")
        if not 0.0 <= self.box_centre_height <= 1.0:
            raise ValueError(f"MapConfig.box_centre_height must be in [0, 1], got {self.box_centre_height}")
        if (
            not self.attempted_radius_m >= 0 or not self.border_px >= 0 or not self.retreat_m >= 0
            or not self.turn_cost_m_per_rad >= 0 or not self.depth_check_m > 0 or not self.max_box_aspect > 0
        ):
            raise ValueError(
                "MapConfig: attempted_radius_m (m), border_px (px), retreat_m (m) and turn_cost_m_per_rad (m/rad) "
                "must be >= 0 and depth_check_m (m), max_box_aspect > 0, got "
                f"{self.attempted_radius_m}, {self.border_px}, {self.retreat_m}, {self.turn_cost_m_per_rad}, "
                f"{self.depth_check_m} and {self.max_box_aspect}"
            )


def oblique_top_centre(fit: Any, box: Any, intrinsics: Any, centre_height: float) -> FloatArray:
    """Top centre (camera frame, m), taking the box centre as the image of an axis point inside the head.

    A head seen obliquely projects about symmetrically around its mid-height axis point, so the ray
    through the box centre meets the axis there, not at the top face; the top is then
    ``(1 - centre_height) * head height`` further along the plane normal. With 1.0 this is
    ``fit_screw``'s own estimate; seen straight on both agree.
    """
    ray = box_centre_ray(box, intrinsics)
    n = fit.plane.normal
    along = float(n @ ray)
    if abs(along) < 1e-6:
        return np.asarray(fit.top_centre_m, dtype=float)
    h = fit.head_height_m
    mid = ray * (fit.plane.offset_m + centre_height * h) / along
    return np.asarray(mid + n * (1.0 - centre_height) * h, dtype=float)


def _roll(angle_deg: float) -> FloatArray:
    a = np.radians(angle_deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


class _MotionMeter(Arm):
    """Wraps an arm: sums the reported motion time and the UR10e full-speed time of every move per phase."""

    def __init__(self, arm: Arm, max_trail: int = 20000) -> None:
        self.inner = arm
        self.phase = "scan"
        self.motion_s = dict.fromkeys(PHASES, 0.0)
        self.full_speed_s = dict.fromkeys(PHASES, 0.0)
        # TCP pose before each step taken since the arm last stood at the start pose: every step was
        # checked on the way, so stepping back through them is a way out when all new moves are refused
        self.trail: list[NDArray[np.float64]] = []
        self.recording = True
        self.max_trail = max_trail

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    def tcp_pose(self) -> NDArray[np.float64]:
        return self.inner.tcp_pose()

    def joint_positions(self) -> NDArray[np.float64]:
        return self.inner.joint_positions()

    def move_to(self, T_base_tcp: NDArray[np.float64]) -> MoveResult:
        q0 = self.inner.joint_positions()
        T0 = self.inner.tcp_pose()
        result = self.inner.move_to(T_base_tcp)
        if self.recording:
            self.trail.append(np.array(T0, dtype=float))
            if len(self.trail) > self.max_trail:
                del self.trail[0]
        self.motion_s[self.phase] += result.duration_s
        self.full_speed_s[self.phase] += ur10e.joint_move_duration(q0, self.inner.joint_positions())
        return result

    def stop(self) -> None:
        self.inner.stop()

    @property
    def T_tcp_camera(self) -> NDArray[np.float64]:
        return self.inner.T_tcp_camera


@dataclass
class MapResult:
    """Everything the whole-pack run produced (positions in the reference frame = base position 0)."""

    screws: list[FusedScrew]
    order: list[int]  # visiting order: indices into screws
    plan: ScanPlan
    observations: list[Observation]
    views: list[dict[str, Any]]  # one row per capture: id, phase, detections, pose
    loops: list[dict[str, Any]]  # one row per active-loop run: phase, outcome, iterations, target
    motion_s: dict[str, float]  # simulated or measured arm motion per phase, s
    full_speed_motion_s: dict[str, float]  # the same joint moves at the UR10e's top joint speeds, s
    perception_ms: dict[str, float]  # capture, detect, localise (fits), fusion, planning, ms in total
    skipped_viewpoints: list[str]  # viewpoints not visited and why
    flagged_for_revisit: int  # screws that were seen only obliquely after the scan
    look_past_views: int  # views taken past occluders after the scan and revisits
    confirmation_views: int  # closer second looks at weak sightings, after the look-past views
    unresolved: list[int]  # map ids still without an aligned view
    tool_path_m: float  # length of the unscrewing path, m
    tool_path_cost: float  # its cost including approach changes, m-equivalent
    # why the run stopped before its end (an arm or camera fault, Ctrl-C); None when it ran to the end.
    # A stopped run's map holds what was seen until then
    stopped: str | None = None
    gap_views: int = 0  # views at gaps in the screw patterns, after the look-past views
    # a map made in stages (mapping.stages): each screw's stage (1, 2, ...), and the parts taken off
    # before each later stage; both empty for a map of one stage
    stage_of_screw: list[int] = field(default_factory=list)
    removed_parts: list[list[str]] = field(default_factory=list)
    stage_cycle_s: list[float] = field(default_factory=list)  # each stage's own cycle time, s

    @property
    def cycle_time_s(self) -> float:
        """Arm motion plus measured perception (capture, detector, fits, fusion, planning), s."""
        return float(sum(self.motion_s.values()) + sum(self.perception_ms.values()) / 1000)

    def cycle(self) -> dict[str, Any]:
        n = max(len(self.screws), 1)
        total = self.cycle_time_s
        return {
            "total_s": round(total, 3),
            "per_screw_s": round(total / n, 3),
            "motion_s": {k: round(v, 3) for k, v in self.motion_s.items()},
            "motion_at_ur10e_top_speed_s": {k: round(v, 3) for k, v in self.full_speed_motion_s.items()},
            "perception_s": {k: round(v / 1000, 3) for k, v in self.perception_ms.items()},
            "views": len(self.views),
            "views_by_phase": dict(Counter(v["phase"] for v in self.views)),
            "scan_views": sum(v["phase"] == "scan" for v in self.views),
            "active_loops": len(self.loops),
            "converged_loops": sum(r["outcome"] == "converged" for r in self.loops),
            "flagged_for_revisit": self.flagged_for_revisit,
            "look_past_views": self.look_past_views,
            "gap_views": self.gap_views,
            "confirmation_views": self.confirmation_views,
            "unresolved": len(self.unresolved),
            "tool_path_m": round(self.tool_path_m, 4),
        }

    def to_json(self) -> dict[str, Any]:
        """The map.json block: screws (by id, each with its place in the visiting `order`) and the cycle figures."""
        rank = {screw_index: k for k, screw_index in enumerate(self.order)}
        screws = []
        for i, s in enumerate(self.screws):
            screws.append(
                {
                    "id": i,
                    "class": s.class_name,
                    "position_base_m": [round(float(v), 6) for v in s.position_base_m],
                    "axis_base": [round(float(v), 6) for v in s.axis_base],
                    "confidence": round(float(s.confidence), 4),
                    "views": int(s.views),
                    "order": int(rank[i]),
                    "aligned": bool(s.aligned),
                }
            )
            if self.stage_of_screw:
                screws[-1]["stage"] = int(self.stage_of_screw[i])
        out: dict[str, Any] = {"screws": screws, "cycle": self.cycle()}
        if self.stage_of_screw:
            out["stages"] = [
                {
                    "stage": k + 1,
                    "removed_before": [] if k == 0 else list(self.removed_parts[k - 1]),
                    "screws": sum(st == k + 1 for st in self.stage_of_screw),
                    "views": sum(v.get("stage") == k + 1 for v in self.views),
                    "views_by_phase": dict(Counter(v["phase"] for v in self.views if v.get("stage") == k + 1)),
                    "cycle_s": round(self.stage_cycle_s[k], 3) if k < len(self.stage_cycle_s) else None,
                }
                for k in range(len(self.removed_parts) + 1)
            ]
        if self.stopped is not None:
            out["stopped"] = self.stopped
        return out


@dataclass
class _RunProgress:
    """What a run has done so far, kept when a fault stops it."""

    skipped: list[str] = field(default_factory=list)  # viewpoints not visited and why
    flagged: int = 0  # screws seen only obliquely after the scan
    look_past: int = 0  # look-past views taken
    gap: int = 0  # views taken at pattern gaps
    confirm: int = 0  # confirmation views taken


class PackMapper:
    """Runs a ScanPlan with the active loop and fuses every detection into a screw map.

    ``change_base(index, T_ref_base)`` is called before the viewpoints of base position ``index > 0``
    and returns True once the robot stands there; without it those viewpoints are skipped. ``known``:
    screws an earlier stage mapped (``mapping.stages``); they get no active loop or confirmation view
    here, and the pattern gaps are looked for with them in the patterns. The map holds only what this
    run sees.
    """

    def __init__(
        self,
        detector: ScrewDetector,
        camera: Camera,
        arm: Arm,
        plan: ScanPlan,
        config: MapConfig | None = None,
        limits: SafetyLimits | None = None,
        change_base: Callable[[int, FloatArray], bool] | None = None,
        reachable: Reachable | None = None,
        progress: Callable[[str], None] | None = None,
        box_refiner: BoxRefiner | None = None,
        known: Sequence[FusedScrew] = (),
    ) -> None:
        self.detector = detector
        self.config = config or MapConfig()
        # the same detector on zoomed tiles as well, for the phases in config.tiled_phases (None: a
        # detector without ``tiled``, such as the simulator-truth double, or the tiles are off)
        make_tiled = getattr(detector, "tiled", None)
        use_tiles = bool(self.config.tiled_phases) and self.config.tile_zoom > 1
        self.tiled_detector: ScrewDetector | None = (
            make_tiled(self.config.tile_zoom, self.config.tile_max_box_px) if use_tiles and make_tiled else None
        )
        self.box_refiner = box_refiner
        self.camera = camera
        self.meter = _MotionMeter(arm)
        self.plan = plan
        self.limits = limits or SafetyLimits()
        self.change_base = change_base
        self.progress = progress or (lambda message: log.info("%s", message))
        self.observations: list[Observation] = []
        # detections of pattern-gap views away from every gap: kept out of the map (the map has those screws
        # from other views), they still count as detections there for the misses (view id, position)
        self.set_aside: list[tuple[int, FloatArray]] = []
        self.view_records: list[ViewRecord] = []
        self.views: list[dict[str, Any]] = []
        self.loops: list[dict[str, Any]] = []
        self.known = list(known)
        self.attempted: list[FloatArray] = [s.position_base_m.copy() for s in self.known]
        self.perception_ms = {"capture": 0.0, "detect": 0.0, "localise": 0.0, "fusion": 0.0, "planning": 0.0}
        self.T_ref_base = np.eye(4)
        self._base_index = 0
        self.T_home = arm.camera_pose()
        self.reachable = reachable or ik_reachability(arm.T_tcp_camera, self.limits)

    # --- public ------------------------------------------------------------------------------
    def run(self) -> MapResult:
        """Scan, align, revisit, look past, confirm and fuse. An arm or camera fault or Ctrl-C stops the
        run where it is: the arm is told to stop and the map is fused from what was seen until then
        (``MapResult.stopped`` says why)."""
        progress = _RunProgress()
        stopped = None
        try:
            self._run_phases(progress)
        except (DeviceError, KeyboardInterrupt) as exc:
            stopped = "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else f"{type(exc).__name__}: {exc}"
            with contextlib.suppress(Exception):
                self.meter.inner.stop()
            self.progress(f"stopped: {stopped}; the map holds what was seen until then")
        return self._finish(progress, stopped)

    def _run_phases(self, progress: _RunProgress) -> None:
        cfg = self.config
        skipped = progress.skipped
        for index, vp in enumerate(self.plan.viewpoints):
            if vp.base_index != self._base_index and not self._go_to_base(vp.base_index):
                skipped.append(f"viewpoint {index} (base {vp.base_index}): base position not taken")
                continue
            self.meter.phase = "scan"
            T_target = invert(self.T_ref_base) @ vp.T_ref_camera
            if vp.kind == "tilted" or index > 0 and self.plan.viewpoints[index - 1].kind == "tilted":
                # low side views: leave and reach them from the start pose, where the plan checked them
                self._go_home()
            if vp.kind != "tilted":  # the plan checked the side views' straight way from the start pose as planned
                T_target = self._least_turn(T_target)
            error = self._move_camera(T_target)
            for roll in (90.0, -90.0, 180.0):
                if not error:
                    break
                # another roll about the optical axis sees the same and may put the arm elsewhere
                error = self._move_camera(T_target @ _roll(roll)) and error
            if error:
                skipped.append(f"viewpoint {index} ({vp.kind}, {', '.join(vp.tiles[:3])}): {error}")
                self.progress(f"scan view {index + 1}/{len(self.plan.viewpoints)} skipped: {error}")
                continue
            view_id = self._capture_view("scan")
            if view_id is None:
                skipped.append(f"viewpoint {index}: no frame")
                continue
            self.progress(
                f"scan view {index + 1}/{len(self.plan.viewpoints)}: "
                f"{self.views[-1]['detections']} detections"
            )
            self._align_pending(view_id)
        screws = self._fuse(negative_evidence=False)
        flagged = [s for s in screws if s.needs_revisit]
        progress.flagged = len(flagged)
        if cfg.revisit:
            self.meter.phase = "revisit"
            for s in self._nearest_first(flagged):
                if len(self.loops) >= cfg.max_alignments:
                    break
                if self._was_attempted(s.position_base_m):
                    continue
                self._align(s, "revisit")
        if cfg.look_past_views > 0:
            self._look_past(progress)
        if cfg.pattern.views > 0:
            self._pattern_gaps(progress)
        if cfg.confirm.views > 0:
            self._confirm(progress)

    def _finish(self, progress: _RunProgress, stopped: str | None) -> MapResult:
        """Fuse every observation and order the screws (no arm motion)."""
        cfg = self.config
        skipped, look_past, confirm = progress.skipped, progress.look_past, progress.confirm
        flagged_count = progress.flagged
        screws = self._fuse()
        t0 = time.perf_counter()
        try:
            tcp = self.meter.tcp_pose()
        except DeviceError:  # the connection is gone: order from the start pose instead
            tcp = self.T_home @ invert(self.meter.T_tcp_camera)
        here = transform_points(self.T_ref_base, tcp[:3, 3])
        positions = np.array([s.position_base_m for s in screws]).reshape(-1, 3)
        axes = np.array([s.axis_base for s in screws]).reshape(-1, 3)
        order = plan_order(positions, axes, here, cfg.turn_cost_m_per_rad)
        length, tour_cost = tour_length_and_cost(positions, axes, order, cfg.turn_cost_m_per_rad)
        self.perception_ms["planning"] += 1000 * (time.perf_counter() - t0)
        return MapResult(
            screws=screws,
            order=order,
            plan=self.plan,
            observations=self.observations,
            views=self.views,
            loops=self.loops,
            motion_s=dict(self.meter.motion_s),
            full_speed_motion_s=dict(self.meter.full_speed_s),
            perception_ms=dict(self.perception_ms),
            skipped_viewpoints=skipped,
            flagged_for_revisit=flagged_count,
            look_past_views=look_past,
            confirmation_views=confirm,
            unresolved=[i for i, s in enumerate(screws) if s.needs_revisit],
            tool_path_m=length,
            tool_path_cost=tour_cost,
            stopped=stopped,
            gap_views=progress.gap,
        )

    # --- steps -------------------------------------------------------------------------------
    def _look_past(self, progress: _RunProgress | None = None) -> int:
        """Views past occluders at the surface parts no capture has seen yet; returns how many were taken
        (also counted in ``progress.look_past`` as they are, so a run stopped midway keeps the count).

        Each view is chosen from the depth captured so far (``coverage.next_look_past_view``); its new
        screws get the active loop like those of a scan view.
        """
        cfg = self.config
        progress = progress or _RunProgress()
        if not self.view_records:
            return 0
        t0 = time.perf_counter()
        samples = sample_surfaces(self.plan.tiles, cfg.coverage.spacing_m)
        update_coverage(samples, self.view_records, cfg.coverage)
        marked = self._mark_detected(samples, 0)
        done = len(self.view_records)
        floor_z = self._floor_z()
        intrinsics = self.view_records[0].intrinsics
        tried: list[FloatArray] = []
        self.perception_ms["planning"] += 1000 * (time.perf_counter() - t0)
        while progress.look_past < cfg.look_past_views:
            t0 = time.perf_counter()
            choice = next_look_past_view(
                samples, self.plan.tiles, self.view_records, intrinsics, self.reachable, cfg.coverage,
                cfg.scan, self.T_ref_base, floor_z, exclude=tried, min_standoff_m=self.limits.min_standoff_m,
            )
            self.perception_ms["planning"] += 1000 * (time.perf_counter() - t0)
            if choice is None:
                break
            T_ref_camera, gain = choice
            tried.append(T_ref_camera)
            view_id = self._take_view(T_ref_camera, "look_past", "look-past view")
            if view_id is None:
                continue
            progress.look_past += 1
            self.progress(
                f"look-past view {progress.look_past}: {self.views[-1]['detections']} detections "
                f"(predicted {gain * cfg.coverage.spacing_m ** 2 * 1e4:.0f} cm^2 of hidden surface)"
            )
            self._align_pending(view_id)
            t0 = time.perf_counter()
            update_coverage(samples, self.view_records[done:], cfg.coverage)
            marked = self._mark_detected(samples, marked)
            done = len(self.view_records)
            self.perception_ms["planning"] += 1000 * (time.perf_counter() - t0)
        return progress.look_past

    def _pattern_gaps(self, progress: _RunProgress | None = None) -> int:
        """One view at each gap in the map's screw patterns (``pattern.pattern_gaps``) that the captured
        depth supports, nearest first; returns how many were taken (also counted in ``progress.gap``).
        New screws in those views get the active loop like those of a scan view."""
        cfg = self.config
        progress = progress or _RunProgress()
        if not self.view_records:
            return 0
        t0 = time.perf_counter()
        screws = self._fuse() + self.known
        positions = np.array([s.position_base_m for s in screws]).reshape(-1, 3)
        axes = np.array([s.axis_base for s in screws]).reshape(-1, 3)
        cloud = occluder_cloud(self.view_records, cfg.coverage.cloud_voxel_m)
        gaps = [g for g in pattern_gaps(positions, axes, [s.class_name for s in screws], cfg.pattern)
                if supported(g, cloud, cfg.pattern) and looks_hidden(g, cloud, cfg.pattern)
                and one_surface(g, positions, cloud, cfg.pattern)]
        if self.known:  # a later stage looks only at the surfaces it was planned over
            gaps = [g for g in gaps if any(tile.contains(g.position_m, 0.01) for tile in self.plan.tiles)]
        here = transform_points(self.T_ref_base, self.meter.camera_pose()[:3, 3])
        gaps.sort(key=lambda g: float(np.linalg.norm(g.position_m - here)))
        floor_z = self._floor_z()
        intrinsics = self.view_records[0].intrinsics
        first_new = len(self.observations)
        self.perception_ms["planning"] += 1000 * (time.perf_counter() - t0)
        for gap in gaps:
            if progress.gap >= cfg.pattern.views:
                break
            t0 = time.perf_counter()
            if any(np.linalg.norm(o.position_base_m - gap.position_m) <= cfg.pattern.gap_radius_m
                   for o in self.observations[first_new:]):
                continue  # a gap view since has seen something there
            choice = gap_view(
                gap, cloud, intrinsics, self.reachable, cfg.pattern, cfg.scan, self.T_ref_base, floor_z,
                self.limits.min_standoff_m, cfg.coverage,
            )
            self.perception_ms["planning"] += 1000 * (time.perf_counter() - t0)
            if choice is None:
                log.info("pattern gap at %s: no open view in reach", np.round(gap.position_m, 3))
                continue
            view_id = self._take_view(choice[0], "gap", "pattern-gap view")
            if view_id is None:
                continue
            self._set_aside_away_from(view_id, [g.position_m for g in gaps])
            progress.gap += 1
            self.progress(
                f"pattern-gap view {progress.gap}: {self.views[-1]['detections']} detections "
                f"(predicted {100 * choice[1]:.0f} % of the gap in sight)"
            )
            self._align_pending(view_id)
            t0 = time.perf_counter()
            cloud = occluder_cloud(self.view_records, cfg.coverage.cloud_voxel_m)
            self.perception_ms["planning"] += 1000 * (time.perf_counter() - t0)
        return progress.gap

    def _set_aside_away_from(self, view_id: int, gaps_m: list[FloatArray]) -> None:
        """Keep view ``view_id``'s observations within ``pattern.keep_radius_m`` of a gap (m, reference
        frame); set the others aside. A gap view looks past a bar at a gap, and from there it often sees
        other heads under that bar from above, placed on the bar's top."""
        radius = self.config.pattern.keep_radius_m
        kept: list[Observation] = []
        for o in self.observations:
            if o.view_id == view_id and all(np.linalg.norm(o.position_base_m - g) > radius for g in gaps_m):
                self.set_aside.append((view_id, np.asarray(o.position_base_m, dtype=float)))
            else:
                kept.append(o)
        self.observations = kept

    def _confirm(self, progress: _RunProgress | None = None) -> int:
        """Closer views of the sightings the final map would drop (``confirm.confirmation_candidates``),
        nearest first; returns how many were taken (also counted in ``progress.confirm``)."""
        cfg = self.config
        progress = progress or _RunProgress()
        t0 = time.perf_counter()
        unfiltered = fuse(
            self.observations,
            replace(cfg.fusion, min_confidence=0.0, min_views_all_unreliable=1, weak_mean_score=0.0,
                    use_verifier=cfg.fusion.use_verifier and not cfg.confirm.unverified_candidates),
            self.view_records,
            self.set_aside,
        )
        candidates = self._nearest_first(
            [c for c in confirmation_candidates(unfiltered, self._fuse(), cfg.confirm)
             if not any(float(np.linalg.norm(c.position_base_m - k.position_base_m)) < cfg.attempted_radius_m
                        for k in self.known)]
        )
        floor_z = self._floor_z()
        self.perception_ms["planning"] += 1000 * (time.perf_counter() - t0)
        for screw in candidates:
            if progress.confirm >= cfg.confirm.views:
                break
            T0 = confirmation_pose(
                screw, cfg.confirm.standoff_m, cfg.confirm.fused_view_angle_deg,
                self.limits.min_standoff_m + cfg.confirm.standoff_margin_m,
            )
            try:
                check_standoff(T0, screw.position_base_m, screw.axis_base, self.limits)  # all in the reference frame
            except UnsafeMotion as exc:
                log.info("confirmation view of %s: %s", np.round(screw.position_base_m, 3), exc)
                continue
            T_ref_camera = None
            if T0[2, 3] >= floor_z:
                T_ref_camera = reachable_roll(T0, self.T_ref_base, cfg.scan, self.reachable)
            if T_ref_camera is None:
                log.info("confirmation view of %s: out of reach", np.round(screw.position_base_m, 3))
                continue
            if self._take_view(T_ref_camera, "confirm", "confirmation view") is None:
                continue
            progress.confirm += 1
            self.progress(f"confirmation view {progress.confirm}: {self.views[-1]['detections']} detections")
        return progress.confirm

    def _floor_z(self) -> float:
        """Lowest camera height for look-past and confirmation views (reference frame, m)."""
        return lowest_z_m(self.plan.tiles) + self.config.scan.min_camera_height_m

    def _take_view(self, T_ref_camera: FloatArray, phase: str, label: str) -> int | None:
        """Move to a view (reference frame; the roll that turns the wrist least) and capture it; its view id,
        or None when the move or the frame failed."""
        self.meter.phase = phase
        error = self._move_camera(self._least_turn(invert(self.T_ref_base) @ T_ref_camera))
        if error:
            self.progress(f"{label} skipped: {error}")
            return None
        return self._capture_view(phase)

    def _least_turn(self, T_base_camera: FloatArray) -> FloatArray:
        """``T_base_camera`` or the same view rolled by 180 deg, whichever the arm reaches with the smaller
        largest joint move from its present joints (UR10e IK; a wrist wound up near its limit counts what
        unwinding costs), if reachable: a rectangular image rolled by 180 deg covers the same ground."""
        if not self.config.least_turn_roll:
            return T_base_camera
        flipped = T_base_camera @ _roll(180.0)
        q = self.meter.joint_positions()
        T_camera_tcp = invert(self.meter.T_tcp_camera)

        def largest_joint_move(T: FloatArray) -> float:
            solution = ur10e.ik_closest(T @ T_camera_tcp, q)
            return math.inf if solution is None else float(np.max(np.abs(np.asarray(solution) - q)))

        if largest_joint_move(flipped) < largest_joint_move(T_base_camera) and self.reachable(flipped):
            return flipped
        return T_base_camera

    def _mark_detected(self, samples: SurfaceSamples, first: int) -> int:
        """Mark the surroundings of observations ``first`` onwards observed; returns how many there are."""
        positions = np.array([o.position_base_m for o in self.observations[first:]]).reshape(-1, 3)
        mark_detected(samples, positions, self.config.coverage.detected_radius_m)
        return len(self.observations)

    def _go_to_base(self, index: int) -> bool:
        if self.change_base is None or not self.change_base(index, self.plan.base_positions[index]):
            return False
        self._base_index = index
        self.T_ref_base = np.asarray(self.plan.base_positions[index], dtype=float)
        self.meter.trail.clear()  # steps taken at the last base position lead nowhere from this one
        return True

    def _move_direct(self, T_base_camera: FloatArray) -> str | None:
        T_tcp = T_base_camera @ invert(self.meter.T_tcp_camera)
        try:
            for _ in range(self.config.loop.max_steps_per_move):
                if not self.meter.move_to(T_tcp).clamped:
                    return None
        except (UnsafeMotion, UnreachablePose, CollisionError) as exc:
            # a refused move: another way may do; any other ArmError is a fault and stops the run
            return f"{type(exc).__name__}: {exc}"
        return f"did not arrive within {self.config.loop.max_steps_per_move} capped steps"

    def _move_camera(self, T_base_camera: FloatArray) -> str | None:
        """Move in safety-capped steps until the camera arrives; the reason when it cannot.

        When the straight move is refused, go back to where it started (that path was just checked;
        a move refused midway can leave the arm close to the pack), rise (at most to the start
        height), go back to the start pose, then try again: the arm follows the IK branch it is on,
        and the plan was checked from the start pose.
        """
        before = self.meter.camera_pose()
        error = self._move_direct(T_base_camera)
        if error is None:
            return None
        if not np.allclose(self.meter.camera_pose(), before, atol=1e-6):
            self._move_direct(before)  # the next moves say whether it failed
        up = self.meter.camera_pose()
        up[2, 3] = min(up[2, 3] + self.config.retreat_m, self.T_home[2, 3])
        if up[2, 3] > self.meter.camera_pose()[2, 3]:
            self._move_direct(up)  # straight up first, away from the pack; the next move says if it failed
        home = self._go_home()
        if home is not None:
            return f"{error}; back to the start pose: {home}"
        detour = self._move_direct(T_base_camera)
        return None if detour is None else f"{error}; from the start pose: {detour}"

    def _go_home(self) -> str | None:
        """To the start pose; when that move is refused, step back along the steps taken since the arm
        left it, ``retrace_chunk_steps`` at a time, trying again after each chunk. The reason when it
        cannot."""
        trail = self.meter.trail
        before = len(trail)
        error = self._move_direct(self.T_home)
        while error is not None and before > 0:
            # undo what the refused attempt moved, then go further back
            if not self._retrace_to(before) or not self._retrace_to(max(before - self.config.retrace_chunk_steps, 0)):
                break
            before = len(trail)
            error = self._move_direct(self.T_home)
        if error is None:
            trail.clear()
        return error

    def _retrace_to(self, length: int) -> bool:
        """Step back along the trail until ``length`` steps remain; False when a step back is refused."""
        trail = self.meter.trail
        T_tcp_camera = self.meter.T_tcp_camera
        self.meter.recording = False
        try:
            while len(trail) > length:
                if self._move_direct(trail[-1] @ T_tcp_camera) is not None:
                    return False
                trail.pop()
        finally:
            self.meter.recording = True
        return True

    def _read(self) -> RGBDFrame | None:
        for _ in range(self.config.loop.frame_retries + 1):
            try:
                return self.camera.read()
            except CameraDisconnected:
                raise  # the camera is gone: stop the run (a timeout or a stale frame is retried)
            except FrameError as exc:
                log.warning("frame failed: %s", exc)
        return None

    def _new_view(self, phase: str, frame: RGBDFrame, T_base_camera: FloatArray, detections: int) -> int:
        view_id = len(self.views)
        T_ref = self.T_ref_base @ T_base_camera
        s = self.config.depth_stride
        self.view_records.append(
            ViewRecord(view_id, T_ref, frame.intrinsics, frame.depth_m[::s, ::s].copy(), s)
        )
        self.views.append(
            {
                "id": view_id,
                "phase": phase,
                "detections": detections,
                "T_ref_camera": np.round(T_ref, 6).tolist(),
            }
        )
        return view_id

    def _truncated(
        self,
        box: FloatArray,
        frame: RGBDFrame,
        T_base_camera: FloatArray,
        axis_base: FloatArray,
        top_camera_m: FloatArray,
    ) -> bool:
        """Unreliable box: cut by the image border, much longer than a hex head seen from this angle
        (partly hidden), or its estimate far from the depth measured inside the box (wrong plane)."""
        b = self.config.border_px
        k = frame.intrinsics
        if box[0] <= b or box[1] <= b or box[2] >= k.width - b or box[3] >= k.height - b:
            return True
        measured = box_depth_m(frame.depth_m, box, self.config.loop.min_depth_m)
        if np.isfinite(measured) and abs(float(top_camera_m[2]) - measured) > self.config.depth_check_m:
            return True
        w, h = float(box[2] - box[0]), float(box[3] - box[1])
        cos_view = abs(float(np.dot(T_base_camera[:3, 2], axis_base)))
        return max(w, h) / max(min(w, h), 1.0) > self.config.max_box_aspect / max(cos_view, 0.3)

    def _occluded_top(self, frame: RGBDFrame, box: Any, fit: ScrewFit, top: FloatArray) -> FloatArray | None:
        """The fit to the edges a part in front of the head leaves uncut (camera frame, m), or None."""
        height = fit.head_height_m if fit.head_height_points else self.config.occluded_head_height_m
        cut = occluded_edges(
            frame.depth_m, box, frame.intrinsics, fit.plane, height,
            border_px=self.config.border_px, min_depth_m=self.config.loop.min_depth_m,
        )
        return occluded_top_centre(box, cut, fit.plane, height, top, frame.intrinsics)

    def _plane_behind(self, frame: RGBDFrame, box: Any, fit: ScrewFit, seed: int) -> ScrewFit:
        """``fit``, or its refit on the plane behind when only the refit agrees with the box's depth."""
        measured = box_depth_m(frame.depth_m, box, self.config.loop.min_depth_m)
        if not np.isfinite(measured):
            return fit
        first = oblique_top_centre(fit, box, frame.intrinsics, self.config.box_centre_height)
        if float(first[2]) - measured >= -self.config.depth_check_m:  # the first plane is not in front
            return fit
        opts = self.config.loop.screw_fit_options()
        opts.pop("min_background_points")
        refit = refit_plane_behind(
            fit, frame.depth_m, box, frame.intrinsics,
            height_range_m=(self.config.min_head_height_m, self.config.max_head_height_m), seed=seed, **opts,
        )
        if refit is None:
            return fit
        second = oblique_top_centre(refit, box, frame.intrinsics, self.config.box_centre_height)
        return refit if abs(float(second[2]) - measured) <= self.config.depth_check_m else fit

    def _implausible_height(self, head_height_m: float, points: int) -> bool:
        """A raised part too flat or too tall for a fastener (only judged where depth covers the head)."""
        limits = (self.config.min_head_height_m, self.config.max_head_height_m)
        return not plausible_head_height(head_height_m, points, limits)

    def _capture_view(self, phase: str) -> int | None:
        """Capture, detect and localise every box of one view; returns its view id."""
        cfg = self.config.loop
        t0 = time.perf_counter()
        frame = self._read()
        if frame is None:
            return None
        T = np.asarray(
            frame.T_base_camera if frame.T_base_camera is not None else self.meter.camera_pose(), float
        )
        t1 = time.perf_counter()
        detector = self.detector
        if self.tiled_detector is not None and phase in self.config.tiled_phases:
            detector = self.tiled_detector
        detections = detect_frame(detector, frame)
        t2 = time.perf_counter()
        view_id = self._new_view(phase, frame, T, len(detections))
        for i, box in enumerate(detections.boxes_xyxy):
            fit = None
            for margin in (cfg.margin_px, *cfg.widen_margins_px):
                try:
                    fit = fit_screw(
                        frame.rgb,
                        frame.depth_m,
                        box,
                        frame.intrinsics,
                        margin_px=margin,
                        **cfg.screw_fit_options(),
                        seed=cfg.seed + 7919 * view_id + i,
                    )
                    break
                except TooFewPoints:
                    continue
                except (SegmentationError, PlaneFitError) as exc:
                    log.info("view %d: box %d not localised: %s", view_id, i, exc)
                    break
            if fit is not None and fit.head_height_points == 0 and self.config.plane_behind:
                fit = self._plane_behind(frame, box, fit, cfg.seed + 7919 * view_id + i)
            if fit is None or self._implausible_height(fit.head_height_m, fit.head_height_points):
                continue
            top = oblique_top_centre(fit, box, frame.intrinsics, self.config.box_centre_height)
            placed = self._occluded_top(frame, box, fit, top) if self.config.occluded_box_fit else None
            if placed is not None:
                top = placed
            self.observations.append(
                Observation(
                    position_base_m=transform_points(self.T_ref_base @ T, top),
                    axis_base=rotate_vectors(self.T_ref_base @ T, fit.plane.normal),
                    class_name=detections.class_names[i],
                    score=float(detections.scores[i]),
                    view_id=view_id,
                    T_base_camera=self.T_ref_base @ T,
                    plane_inliers=int(fit.plane.inliers.sum()),
                    truncated=fit.head_height_points == 0
                    or self._truncated(np.asarray(box, float), frame, T, rotate_vectors(T, fit.plane.normal), top),
                    source=phase,
                    box_xyxy=np.asarray(box, dtype=float),
                    intrinsics=frame.intrinsics,
                    head_height_m=fit.head_height_m if fit.head_height_points else None,
                    verified=None if detections.verified is None else detections.verified[i],
                )
            )
        t3 = time.perf_counter()
        self.perception_ms["capture"] += 1000 * (t1 - t0)
        self.perception_ms["detect"] += 1000 * (t2 - t1)
        self.perception_ms["localise"] += 1000 * (t3 - t2)
        return view_id

    def _fuse(self, negative_evidence: bool = True) -> list[FusedScrew]:
        t0 = time.perf_counter()
        if negative_evidence:
            screws = fuse(self.observations, self.config.fusion, self.view_records, self.set_aside)
        else:
            # while scanning, keep single unreliable and weak sightings: they are what alignments and revisits are
            # for; steep-only sightings are not (their aligned views see nothing: the part beside them is in the way).
            # The head-height class vote is for the final map only: in the scan it moved alignments (pack 10000);
            # so are the lower position weight of boxes too tall for a screw or too low for a nut and the drop of screws
            # seen only so tall.
            cfg = replace(
                self.config.fusion,
                steep_only_max_view_angle_deg=self.config.fusion.max_view_angle_deg,
                min_views_all_unreliable=1,
                min_confidence=self.config.fusion.scan_min_confidence,
                weak_mean_score=0.0,
                final_duplicate_radius_m=0.0,
                head_class_factor=1.0,
                too_tall_screw_factor=1.0,
                too_low_nut_factor=1.0,
                screw_entry_max_head_height_m=math.inf,
                use_verifier=False,
            )
            screws = fuse(self.observations, cfg)
        self.perception_ms["fusion"] += 1000 * (time.perf_counter() - t0)
        return screws

    def _was_attempted(self, position: FloatArray) -> bool:
        r = self.config.attempted_radius_m
        return any(float(np.linalg.norm(position - p)) < r for p in self.attempted)

    def _nearest_first(self, screws: list[FusedScrew]) -> list[FusedScrew]:
        here = transform_points(self.T_ref_base, self.meter.camera_pose()[:3, 3])
        out, left = [], list(screws)
        while left:
            k = int(np.argmin([np.linalg.norm(s.position_base_m - here) for s in left]))
            out.append(left.pop(k))
            here = out[-1].position_base_m
        return out

    def _align_pending(self, view_id: int) -> None:
        """Align with one screw per cluster of this view's screws that no aligned view has seen yet."""
        cfg = self.config
        while len(self.loops) < cfg.max_alignments:
            screws = self._fuse(negative_evidence=False)
            pending = [
                s
                for s in screws
                if s.needs_revisit
                and any(o.view_id == view_id for o in s.observations)
                and not self._was_attempted(s.position_base_m)
            ]
            if not pending:
                return
            first = self._nearest_first(pending)[0]
            cluster = [
                s
                for s in pending
                if np.linalg.norm(s.position_base_m - first.position_base_m) < cfg.cluster_radius_m
                and np.degrees(angle_between(s.axis_base, first.axis_base)) < cfg.cluster_angle_deg
            ]
            centre = np.mean([s.position_base_m for s in cluster], axis=0)
            target = min(cluster, key=lambda s: float(np.linalg.norm(s.position_base_m - centre)))
            previous, self.meter.phase = self.meter.phase, "align"
            self._align(target, "align")
            self.meter.phase = previous

    def _align(self, screw: FusedScrew, phase: str) -> LoopResult | None:
        """Pre-aligned move over the screw, then the active loop targeted at it; adds its post-detection."""
        cfg = self.config
        self.attempted.append(screw.position_base_m.copy())
        T_base_ref = invert(self.T_ref_base)
        position = transform_points(T_base_ref, screw.position_base_m)
        axis = rotate_vectors(T_base_ref, screw.axis_base)
        row: dict[str, Any] = {"phase": phase, "target_m": np.round(screw.position_base_m, 5).tolist()}
        # keep the current roll if the arm can hold it, else the first roll that it can
        hints = [
            -self.meter.camera_pose()[:3, 1],
            np.array([0.0, 0.0, 1.0]),
            np.array([0.0, 0.0, -1.0]),
            np.array([1.0, 0.0, 0.0]),
            np.array([-1.0, 0.0, 0.0]),
        ]
        poses = [look_along(axis, position, cfg.loop.standoff_m, h) for h in hints]
        T_pre = next((T for T in poses if self.reachable(T)), poses[0])
        try:
            check_standoff(T_pre, position, axis, self.limits)
        except UnsafeMotion as exc:
            row.update(outcome="unsafe_motion", message=str(exc), iterations=0)
            self.loops.append(row)
            return None
        error = self._move_camera(T_pre)
        if error:
            row.update(outcome="unreachable", message=error, iterations=0)
            self.loops.append(row)
            return None
        loop = ActiveScrewDetector(
            self.detector, self.camera, self.meter, cfg.loop, self.limits, box_refiner=self.box_refiner
        )
        result = loop.run(first_target_base_m=position)
        row.update(outcome=result.outcome, message=result.message, iterations=len(result.iterations))
        self.loops.append(row)
        for it in result.iterations:
            self.perception_ms["capture"] += it.timings_ms.get("capture", 0.0)
            self.perception_ms["detect"] += it.timings_ms.get("detect", 0.0)
            self.perception_ms["localise"] += it.timings_ms.get("perception", 0.0) + it.timings_ms.get(
                "post", 0.0
            )
        if result.outcome == "arm_failed":  # a fault, not a refusal: stop the run (the map keeps what was seen)
            raise ArmError(f"active loop: {result.message}")
        if result.post_frame is None or result.post_T_base_camera is None or result.post_detections is None:
            return result
        T = self.T_ref_base @ result.post_T_base_camera
        view_id = self._new_view(
            phase, result.post_frame, result.post_T_base_camera, len(result.post_detections)
        )
        for s in result.screws:
            if self._implausible_height(s.head_height_m, s.head_height_points):
                continue
            self.observations.append(
                Observation(
                    position_base_m=transform_points(self.T_ref_base, s.position_base_m),
                    axis_base=rotate_vectors(self.T_ref_base, s.axis_base),
                    class_name=s.class_name,
                    score=s.score,
                    view_id=view_id,
                    T_base_camera=T,
                    plane_inliers=s.plane_inliers,
                    truncated=s.head_height_points == 0
                    or self._truncated(
                        s.box_xyxy,
                        result.post_frame,
                        result.post_T_base_camera,
                        s.axis_base,
                        s.position_camera_m,
                    ),
                    source=phase,
                    box_xyxy=np.asarray(s.box_xyxy, dtype=float),
                    intrinsics=result.post_frame.intrinsics,
                    head_height_m=s.head_height_m if s.head_height_points else None,
                    verified=s.verified,
                )
            )
        return result
