"""Mapping in stages: parts whose fasteners a map holds come off, and what they covered is mapped again.

A fastener under a busbar or a bracket cannot be unscrewed before that part is off, and most of them
cannot be seen before either (docs/mapping.md, "Nearly every miss is a covered fastener"). A
disassembly cell therefore maps, takes the fasteners out of the parts lying over other surfaces,
lifts those parts, and maps the uncovered surfaces again. ``patches_under`` gives the surfaces to scan
after a part is gone; ``combine_stages`` joins the stages' maps into one, stage by stage in the
unscrewing order.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.mapping.fusion import FusedScrew
from activescrew.mapping.order import plan_order, tour_length_and_cost
from activescrew.mapping.plan import ScanPlan, SurfacePatch
from activescrew.mapping.scan import MapResult

FloatArray = NDArray[np.float64]


def patches_under(
    part_corners_m: ArrayLike,
    patches: Sequence[SurfacePatch],
    part_name: str = "part",
    margin_m: float = 0.02,
    max_gap_m: float = 0.05,
    min_half_extent_m: float = 0.005,
) -> list[SurfacePatch]:
    """The pieces of ``patches`` that a part covered: each patch in front of which the part lay (its
    lowest corner at most ``max_gap_m`` off the patch plane, some of it in front), cut to the part's
    footprint along the patch normal grown by ``margin_m`` on each side. Corners and patches in one
    frame (base frame, m); pieces narrower than ``2 * min_half_extent_m`` are left out.
    """
    corners = np.asarray(part_corners_m, dtype=float).reshape(-1, 3)
    if len(corners) == 0 or not np.all(np.isfinite(corners)):
        raise ValueError(f"part {part_name!r}: corners must be a non-empty [N, 3] array of finite numbers (m)")
    out = []
    for patch in patches:
        u, v, height = patch.local_coordinates(corners).T  # [N] each, m
        if height.max() <= 0.0 or height.min() > max_gap_m:
            continue
        hx, hy = patch.half_extent_m
        lo_u, hi_u = max(-hx, float(u.min()) - margin_m), min(hx, float(u.max()) + margin_m)
        lo_v, hi_v = max(-hy, float(v.min()) - margin_m), min(hy, float(v.max()) + margin_m)
        if hi_u - lo_u < 2 * min_half_extent_m or hi_v - lo_v < 2 * min_half_extent_m:
            continue
        y_axis = np.cross(patch.normal, patch.x_axis)
        centre = patch.centre_m + patch.x_axis * (lo_u + hi_u) / 2 + y_axis * (lo_v + hi_v) / 2
        out.append(
            SurfacePatch(
                f"{patch.name} under {part_name}",
                centre,
                patch.normal,
                patch.x_axis,
                ((hi_u - lo_u) / 2, (hi_v - lo_v) / 2),
            )
        )
    return out


def on_a_seat(position_m: ArrayLike, seats: Sequence[FusedScrew], radius_m: float) -> bool:
    """True when ``position_m`` (m) lies within ``radius_m`` (m) of the axis of a fastener taken out
    (``seats``, the map entries unscrewed), from 5 cm below its top to ``radius_m`` above it: where the
    fastener sat, the standoff or the hole it leaves, not a screw that was hidden."""
    p = np.asarray(position_m, dtype=float).reshape(3)
    for seat in seats:
        rel = p - seat.position_base_m
        along = float(rel @ seat.axis_base)
        lateral = float(np.linalg.norm(rel - along * seat.axis_base))
        if lateral <= radius_m and -0.05 <= along <= radius_m:
            return True
    return False


def new_entries(
    earlier: Sequence[FusedScrew],
    later: Sequence[FusedScrew],
    radius_m: float,
    seats: Sequence[FusedScrew] = (),
    seat_radius_m: float = 0.015,
) -> list[int]:
    """Indices of ``later``'s screws that a later stage adds: no screw of ``earlier`` within ``radius_m``
    (m, any class; those it saw again), and not on the seat of a fastener taken out (``on_a_seat``)."""
    known = np.array([s.position_base_m for s in earlier]).reshape(-1, 3)  # [E, 3]
    out = []
    for i, s in enumerate(later):
        if len(known) and float(np.min(np.linalg.norm(known - s.position_base_m, axis=1))) <= radius_m:
            continue
        if on_a_seat(s.position_base_m, seats, seat_radius_m):
            continue
        out.append(i)
    return out


def empty_stage(plan: ScanPlan) -> MapResult:
    """The map of a stage with nothing to scan (the parts taken off before it covered no surface)."""
    return MapResult(
        screws=[], order=[], plan=plan, observations=[], views=[], loops=[], motion_s={}, full_speed_motion_s={},
        perception_ms={}, skipped_viewpoints=[], flagged_for_revisit=0, look_past_views=0, confirmation_views=0,
        unresolved=[], tool_path_m=0.0, tool_path_cost=0.0,
    )


def combine_stages(
    results: Sequence[MapResult],
    removed_parts: Sequence[Sequence[str]],
    radius_m: float,
    turn_cost_m_per_rad: float,
    unscrewed: Sequence[Sequence[FusedScrew]] = (),
    seat_radius_m: float = 0.015,
) -> MapResult:
    """One map from the maps of successive stages (``removed_parts[k]``: the parts taken off before stage
    ``k + 2``; ``unscrewed[k]``: the map entries of their fasteners, taken out then). A later stage adds
    only screws no earlier entry lies within ``radius_m`` of (m) and none on the seat of a fastener
    taken out before it (``new_entries``); the unscrewing order is stage by stage, each stage's screws
    from where the previous ones end. Motion and perception times are summed per phase; views and active
    loops carry their ``stage`` (1, 2, ...), and view ids count on across stages.
    """
    if not results:
        raise ValueError("combine_stages: no stage results")
    if len(removed_parts) != len(results) - 1:
        raise ValueError(
            f"combine_stages: {len(results)} stages need {len(results) - 1} lists of removed parts, "
            f"got {len(removed_parts)}"
        )
    if unscrewed and len(unscrewed) != len(removed_parts):
        raise ValueError(
            f"combine_stages: {len(removed_parts)} lists of removed parts need as many lists of unscrewed "
            f"fasteners, got {len(unscrewed)}"
        )
    first = results[0]
    screws = list(first.screws)
    stage_of = [1] * len(screws)
    order = list(first.order)
    observations = list(first.observations)
    views = [dict(v, stage=1) for v in first.views]
    loops = [dict(r, stage=1) for r in first.loops]
    motion = dict(first.motion_s)
    full_speed = dict(first.full_speed_motion_s)
    perception = dict(first.perception_ms)
    skipped = list(first.skipped_viewpoints)
    unresolved = list(first.unresolved)
    flagged, look_past, confirm, gap = (
        first.flagged_for_revisit, first.look_past_views, first.confirmation_views, first.gap_views
    )
    stopped = first.stopped
    for stage, result in enumerate(results[1:], start=2):
        offset = len(views)
        observations += [dataclasses.replace(o, view_id=o.view_id + offset) for o in result.observations]
        views += [dict(v, id=v["id"] + offset, stage=stage) for v in result.views]
        loops += [dict(r, stage=stage) for r in result.loops]
        for mine, theirs in ((motion, result.motion_s), (full_speed, result.full_speed_motion_s),
                             (perception, result.perception_ms)):
            for key, value in theirs.items():
                mine[key] = mine.get(key, 0.0) + value
        skipped += [f"stage {stage}: {s}" for s in result.skipped_viewpoints]
        flagged += result.flagged_for_revisit
        look_past += result.look_past_views
        confirm += result.confirmation_views
        gap += result.gap_views
        seats = [s for taken in unscrewed[: stage - 1] for s in taken]
        added = new_entries(screws, result.screws, radius_m, seats, seat_radius_m)
        start = len(screws)
        for i in added:
            s = result.screws[i]
            moved = [dataclasses.replace(o, view_id=o.view_id + offset) for o in s.observations]
            screws.append(dataclasses.replace(s, observations=moved))
            stage_of.append(stage)
            if i in result.unresolved:
                unresolved.append(len(screws) - 1)
        if added:
            positions = np.array([s.position_base_m for s in screws[start:]])
            axes = np.array([s.axis_base for s in screws[start:]])
            here = screws[order[-1]].position_base_m if order else None
            order += [start + k for k in plan_order(positions, axes, here, turn_cost_m_per_rad)]
        if result.stopped is not None and stopped is None:
            stopped = f"stage {stage}: {result.stopped}"
    length, tour_cost = tour_length_and_cost(
        [s.position_base_m for s in screws], [s.axis_base for s in screws], order, turn_cost_m_per_rad
    )
    return MapResult(
        screws=screws,
        order=order,
        plan=first.plan,
        observations=observations,
        views=views,
        loops=loops,
        motion_s=motion,
        full_speed_motion_s=full_speed,
        perception_ms=perception,
        skipped_viewpoints=skipped,
        flagged_for_revisit=flagged,
        look_past_views=look_past,
        confirmation_views=confirm,
        unresolved=unresolved,
        tool_path_m=length,
        tool_path_cost=tour_cost,
        stopped=stopped,
        gap_views=gap,
        stage_of_screw=stage_of,
        removed_parts=[list(p) for p in removed_parts],
        stage_cycle_s=[r.cycle_time_s for r in results],
    )
