"""The whole-pack run in the simulated cell, and its score against the simulator's truth."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from activescrew.active.loop import BoxRefiner, ScrewDetector
from activescrew.geometry.transforms import angle_between, invert, look_along
from activescrew.hardware.interfaces import ArmError, CollisionError, UnreachablePose
from activescrew.hardware.safety import UnsafeMotion
from activescrew.mapping.extent import PackExtent, pack_box_from_view
from activescrew.mapping.fusion import FusedScrew
from activescrew.mapping.plan import (
    Reachable,
    ScanPlan,
    SurfacePatch,
    ik_reachability,
    patches_from_pack,
    plan_scan,
    straight_path_reachability,
)
from activescrew.mapping.scan import MapConfig, MapResult, PackMapper

# A map screw matches a truth screw of the same class within this distance (issue 7), m.
MATCH_RADIUS_M = 0.005


def sim_reachability(cell: Any) -> Reachable:
    """IK and safety limits, plus: the IK branch nearest the arm's present joints does not touch the scene.

    The simulated arm follows the branch it is on, so a pose only another branch could hold
    would be refused on the way there.
    """
    from activescrew.sim import ur10e

    basic = ik_reachability(cell.config.T_flange_camera, cell.config.limits)
    T_camera_tcp = invert(cell.config.T_flange_camera)
    q_hint = cell.arm.joint_positions()

    def reachable(T_base_camera: Any) -> bool:
        if not basic(T_base_camera):
            return False
        sols = ur10e.inverse(T_base_camera @ T_camera_tcp, q_hint)
        return bool(sols) and not cell.collisions(sols[0])

    return reachable


def plan_for_cell(
    cell: Any, config: MapConfig | None = None, patches: list[SurfacePatch] | None = None
) -> ScanPlan:
    """A scan plan from the arm's current pose over ``patches`` (default: the simulated pack's
    screw-bearing surfaces; ``patches_from_box`` gives what the real cell plans over)."""
    cfg = config or MapConfig()
    return plan_scan(
        patches_from_pack(cell.pack) if patches is None else patches,
        cell.intrinsics,
        sim_reachability(cell),
        cfg.scan,
        start_position_m=cell.T_base_camera[:3, 3],
        from_start=straight_path_reachability(
            cell.arm.tcp_pose(), cell.config.T_flange_camera, cell.arm.joint_positions(), cell.config.limits
        ),
    )


def screws_in_sight(
    cell: Any,
    min_visible_fraction: float = 0.3,
    standoff_m: float = 0.3,
    tilts_deg: tuple[float, ...] = (30.0, 50.0, 66.0),
    azimuths: int = 8,
    screw_ids: list[int] | None = None,
) -> set[int]:
    """Truth screws some reachable, collision-free camera pose sees at least ``min_visible_fraction`` of.

    Probes look at each screw along its axis and tilted by ``tilts_deg`` at ``azimuths`` turns, from
    ``standoff_m`` (66 deg: the steepest views the map uses, ``FusionConfig.steep_only_max_view_angle_deg``);
    a screw no probe sees (under a busbar, a cover or a cable) cannot be mapped before the part above it
    is removed. ``screw_ids`` limits the probes to those screws. The camera is moved, so call it after
    the run.
    """
    seen: set[int] = set()
    for j in range(len(cell.screws)) if screw_ids is None else screw_ids:
        screw = cell.screws[j]
        n = screw.axis_base / np.linalg.norm(screw.axis_base)
        e1 = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        directions = [n] + [
            math.cos(math.radians(t)) * n
            + math.sin(math.radians(t)) * (math.cos(a) * e1 + math.sin(a) * e2)
            for t in tilts_deg
            for a in np.arange(azimuths) * 2 * math.pi / azimuths
        ]
        for d in directions:
            try:
                cell.teleport_camera(look_along(d, screw.position_base_m, standoff_m))
            except (UnreachablePose, CollisionError):
                continue
            cell.capture(noiseless=True)
            if any(t.screw_id == j and t.visible_fraction >= min_visible_fraction for t in cell.ground_truth()):
                seen.add(j)
                break
    return seen


def covered_screws(cell: Any, reach_m: float = 0.025) -> set[int]:
    """Truth screws with a part (busbar, cable, bracket, cover) within ``reach_m`` (m) straight over the head.

    ``SimCell.parts_over_screw``: rays cast up the axis. Nearly every screw the map misses is one of these
    (docs/mapping.md); ``score_map(covered=...)`` reports recall over them and over the open ones apart.
    """
    return {j for j in range(len(cell.screws)) if cell.parts_over_screw(j, reach_m)}


def score_map(
    cell: Any,
    screws: list[FusedScrew],
    radius_m: float = MATCH_RADIUS_M,
    in_sight: set[int] | None = None,
    covered: set[int] | None = None,
) -> dict[str, Any]:
    """Recall, precision, median position error (mm) and axis error (deg) against all truth screws.

    Matching is one-to-one, closest pairs first, same class within ``radius_m``. With ``in_sight``
    (truth indices, ``screws_in_sight``) the recall over those screws is added as ``recall_in_sight``;
    with ``covered`` (truth indices, ``covered_screws``) the recall over them and over the rest as
    ``recall_covered`` and ``recall_open``.
    """
    truth = cell.screws
    pairs = []
    for i, s in enumerate(screws):
        for j, t in enumerate(truth):
            if t.class_name == s.class_name:
                d = float(np.linalg.norm(t.position_base_m - s.position_base_m))
                if d <= radius_m:
                    pairs.append((d, i, j))
    pairs.sort()
    used_s: set[int] = set()
    used_t: set[int] = set()
    pos, ax = [], []
    for d, i, j in pairs:
        if i in used_s or j in used_t:
            continue
        used_s.add(i)
        used_t.add(j)
        pos.append(1000 * d)
        ax.append(float(np.degrees(angle_between(screws[i].axis_base, truth[j].axis_base))))
    missed = [t for j, t in enumerate(truth) if j not in used_t]
    extra: dict[str, Any] = {}
    if in_sight is not None:
        extra = {
            "in_sight_screws": len(in_sight),
            "recall_in_sight": round(len(used_t & in_sight) / len(in_sight), 4) if in_sight else None,
            "missed_out_of_sight": sorted(t.surface_name for j, t in enumerate(truth) if j not in in_sight),
        }
    if covered is not None:
        open_screws = set(range(len(truth))) - covered
        extra |= {
            "covered_screws": len(covered),
            "recall_covered": round(len(used_t & covered) / len(covered), 4) if covered else None,
            "recall_open": round(len(used_t & open_screws) / len(open_screws), 4) if open_screws else None,
        }
    return {
        "recall": round(len(used_t) / len(truth), 4) if truth else None,
        "precision": round(len(used_s) / len(screws), 4) if screws else None,
        "median_position_error_mm": round(float(np.median(pos)), 4) if pos else None,
        "median_axis_error_deg": round(float(np.median(ax)), 4) if ax else None,
        "truth_screws": len(truth),
        "map_screws": len(screws),
        "matched": len(used_t),
        "missed_surfaces": sorted({t.surface_name for t in missed}),
        **extra,
    }


def sim_overview_extent(cell: Any, height_m: float = 1.0) -> PackExtent:
    """Move the camera ``height_m`` above the pack's centre on the table, looking down (the arm's
    safety-capped motion, as on the real cell), and measure the pack's box from that depth frame.

    Raises ValueError for a height outside 0.3-1.6 m or an overview pose the arm cannot reach, and
    PackExtentError when the frame does not show the whole pack (``pack_box_from_view``).
    """
    if not 0.3 <= height_m <= 1.6:
        raise ValueError(f"overview height must be within 0.3-1.6 m, got {height_m}")
    cx, cy = cell.config.pack_centre_m
    T_overview = look_along(np.array([0.0, 0.0, 1.0]), np.array([cx, cy, 0.0]), height_m, np.array([1.0, 0.0, 0.0]))
    try:
        moved = cell.move_camera_to(T_overview)
    except (ArmError, UnsafeMotion) as e:
        raise ValueError(f"the arm cannot move to the overview pose {height_m} m above the pack: {e}") from e
    if moved.clamped:
        raise ValueError(f"the arm could not reach the overview pose {height_m} m above the pack")
    frame = cell.camera.read()
    return pack_box_from_view(frame.depth_m, frame.intrinsics, cell.arm.camera_pose())


def map_simulated_pack(
    cell: Any,
    detector: ScrewDetector,
    config: MapConfig | None = None,
    progress: Any = None,
    box_refiner: BoxRefiner | None = None,
    patches: list[SurfacePatch] | None = None,
    known: list[FusedScrew] | None = None,
) -> tuple[MapResult, dict[str, Any]]:
    """Plan (over ``patches``, default the pack's true surfaces), scan and fuse the cell's pack;
    returns the map and its ``truth`` block. ``known``: screws earlier stages mapped (``PackMapper``)."""
    cfg = config or MapConfig()
    import time

    t0 = time.perf_counter()
    plan = plan_for_cell(cell, cfg, patches)
    planning_ms = 1000 * (time.perf_counter() - t0)
    mapper = PackMapper(
        detector,
        cell.camera,
        cell.arm,
        plan,
        cfg,
        cell.config.limits,
        reachable=sim_reachability(cell),
        progress=progress,
        box_refiner=box_refiner,
        known=known or (),
    )
    mapper.perception_ms["planning"] += planning_ms
    result = mapper.run()
    return result, score_map(cell, result.screws)


def entries_for_fasteners(
    cell: Any, screw_ids: list[int], screws: list[FusedScrew], radius_m: float = MATCH_RADIUS_M
) -> list[FusedScrew] | None:
    """For each truth fastener in ``screw_ids``, the nearest map entry of its class within ``radius_m`` (m):
    where the map would put the tool to take it out; None when one of them has no such entry."""
    truth = cell.screws
    out = []
    for j in screw_ids:
        t = truth[j]
        near = [(float(np.linalg.norm(s.position_base_m - t.position_base_m)), k) for k, s in enumerate(screws)
                if s.class_name == t.class_name]
        d, k = min(near, default=(math.inf, -1))
        if d > radius_m:
            return None
        out.append(screws[k])
    return out


def map_simulated_pack_in_stages(
    cell: Any,
    detector: ScrewDetector,
    config: MapConfig | None = None,
    progress: Any = None,
    box_refiner: BoxRefiner | None = None,
    patches: list[SurfacePatch] | None = None,
    max_stages: int = 3,
) -> tuple[MapResult, dict[str, Any]]:
    """Map the cell's pack, take off every removable part (``SimCell.removable_parts``) whose fasteners
    the map holds within 5 mm (``entries_for_fasteners``: unscrewing works only where the map is right),
    map what those parts covered (``stages.patches_under``), and repeat until no part comes off or
    ``max_stages`` maps are made; returns the combined map (``stages.combine_stages``) and its ``truth``
    block against every screw of the pack. The cell is left with the parts removed
    (``cell.removed_parts``).
    """
    from activescrew.mapping.stages import combine_stages, empty_stage, patches_under

    if max_stages < 1:
        raise ValueError(f"max_stages must be at least 1, got {max_stages}")
    cfg = config or MapConfig()
    say = progress or (lambda message: None)
    surfaces = patches_from_pack(cell.pack) if patches is None else list(patches)
    covered = covered_screws(cell)
    result, _ = map_simulated_pack(cell, detector, cfg, progress, box_refiner, surfaces)
    results: list[MapResult] = [result]
    removed: list[list[str]] = []
    unscrewed: list[list[FusedScrew]] = []
    while len(results) < max_stages and results[-1].stopped is None:
        so_far = combine_stages(
            results, removed, cfg.fusion.associate_radius_m, cfg.turn_cost_m_per_rad, unscrewed
        )
        taken: dict[str, list[FusedScrew]] = {}
        for name, held in cell.removable_parts().items():
            entries = entries_for_fasteners(cell, held, so_far.screws) if held else None
            if entries is not None:
                taken[name] = entries
        off = list(taken)
        if not off:
            break
        corners = {name: cell.part_corners_base(name) for name in off}
        for name in off:
            cell.remove_part(name)
        surfaces = [p for p in surfaces if p.name not in cell.removed_parts]
        uncovered = [q for name in off for q in patches_under(corners[name], surfaces, name)]
        removed.append(off)
        unscrewed.append([s for name in off for s in taken[name]])
        say(f"stage {len(results) + 1}: took off {', '.join(off)}; mapping {len(uncovered)} uncovered patches")
        if not uncovered:
            results.append(empty_stage(results[-1].plan))
            continue
        result, _ = map_simulated_pack(cell, detector, cfg, progress, box_refiner, uncovered, so_far.screws)
        results.append(result)
    combined = combine_stages(results, removed, cfg.fusion.associate_radius_m, cfg.turn_cost_m_per_rad, unscrewed)
    return combined, score_map(cell, combined.screws, covered=covered)
