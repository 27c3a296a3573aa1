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
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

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
    ``k + 2``; ``unscrewed[k]``: the map entries of their fasteners, taken out then). The first map may
    itself be made in stages (``read_map``: an earlier map.json); the later ones are numbered on from
    its last stage, and ``removed_parts`` and ``unscrewed`` then list only what came off after it. A later stage adds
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
    first_stages = len(first.removed_parts) + 1  # the first map may itself be one made in stages
    screws = list(first.screws)
    stage_of = list(first.stage_of_screw) or [1] * len(screws)
    order = list(first.order)
    observations = list(first.observations)
    views = [{"stage": 1, **v} for v in first.views]
    loops = [{"stage": 1, **r} for r in first.loops]
    motion = dict(first.motion_s)
    full_speed = dict(first.full_speed_motion_s)
    perception = dict(first.perception_ms)
    skipped = list(first.skipped_viewpoints)
    unresolved = list(first.unresolved)
    flagged, look_past, confirm, gap = (
        first.flagged_for_revisit, first.look_past_views, first.confirmation_views, first.gap_views
    )
    stopped = first.stopped
    for stage, result in enumerate(results[1:], start=first_stages + 1):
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
        seats = [s for taken in unscrewed[: stage - first_stages] for s in taken]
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
        removed_parts=[*first.removed_parts, *(list(p) for p in removed_parts)],
        stage_cycle_s=(list(first.stage_cycle_s) or [first.cycle_time_s]) + [r.cycle_time_s for r in results[1:]],
    )


def _numbers(value: Any, where: str, count: int) -> list[float]:
    if (not isinstance(value, list) or len(value) != count
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise ValueError(f"{where}: expected {count} finite numbers, got {value!r}")
    return [float(v) for v in value]


def _count(value: Any, where: str, least: int = 0) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < least:
        raise ValueError(f"{where}: expected a whole number of at least {least}, got {value!r}")
    return value


def _seconds(block: Any, where: str) -> dict[str, float]:
    """A ``{phase: seconds}`` block of map.json's cycle; {} when absent."""
    if block is None:
        return {}
    if not isinstance(block, dict) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0 for v in block.values()
    ):
        raise ValueError(f"{where}: expected {{phase: seconds}} with finite seconds >= 0, got {block!r}")
    return {str(k): float(v) for k, v in block.items()}


def read_map_json(path: str | Path) -> dict[str, Any]:
    """Read and check a map.json that `activescrew map` wrote (``--json``, or ``--report``'s map.json), to
    map a later stage after it; ValueError naming the file and the field that is wrong. Entries removed by
    hand are fine (ids and order positions may then have gaps); the order positions must stay distinct."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot be read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON (line {exc.lineno}: {exc.msg})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("screws"), list):
        raise ValueError(f"{path}: not a map.json of `activescrew map` (no 'screws' list)")
    orders: set[int] = set()
    for i, screw in enumerate(doc["screws"]):
        where = f"{path}: screws[{i}]"
        if not isinstance(screw, dict):
            raise ValueError(f"{where}: expected an object, got {screw!r}")
        missing = [k for k in ("class", "position_base_m", "axis_base", "order") if k not in screw]
        if missing:
            raise ValueError(f"{where}: missing {', '.join(missing)}")
        if not isinstance(screw["class"], str) or not screw["class"]:
            raise ValueError(f"{where}.class: expected a class name, got {screw['class']!r}")
        _numbers(screw["position_base_m"], f"{where}.position_base_m (m, base frame)", 3)
        axis = _numbers(screw["axis_base"], f"{where}.axis_base", 3)
        if abs(math.hypot(*axis) - 1.0) > 1e-3:
            raise ValueError(f"{where}.axis_base: expected a unit vector, got {axis} (length {math.hypot(*axis):.4f})")
        confidence = screw.get("confidence", 1.0)
        if not isinstance(confidence, (int, float)) or isinstance(confidence, bool) or not 0.0 <= confidence <= 1.0:
            raise ValueError(f"{where}.confidence: expected a number in [0, 1], got {confidence!r}")
        _count(screw.get("views", 0), f"{where}.views")
        _count(screw.get("stage", 1), f"{where}.stage", 1)
        if not isinstance(screw.get("aligned", True), bool):
            raise ValueError(f"{where}.aligned: expected true or false, got {screw['aligned']!r}")
        order = _count(screw["order"], f"{where}.order")
        if order in orders:
            raise ValueError(f"{where}.order: {order} is also another screw's place in the order")
        orders.add(order)
    cycle = doc.get("cycle", {})
    if not isinstance(cycle, dict):
        raise ValueError(f"{path}: cycle: expected an object, got {cycle!r}")
    for key in ("motion_s", "motion_at_ur10e_top_speed_s", "perception_s"):
        _seconds(cycle.get(key), f"{path}: cycle.{key}")
    stages = doc.get("stages", [])
    if not isinstance(stages, list) or not all(isinstance(st, dict) for st in stages):
        raise ValueError(f"{path}: stages: expected a list of stage objects, got {stages!r}")
    last = max((s.get("stage", 1) for s in doc["screws"]), default=1)
    if last > max(len(stages), 1):
        raise ValueError(f"{path}: a screw of stage {last}, but the stages block lists {len(stages)} stages")
    for k, st in enumerate(stages):
        parts = st.get("removed_before", [])
        if not isinstance(parts, list) or not all(isinstance(p, str) for p in parts):
            raise ValueError(f"{path}: stages[{k}].removed_before: expected a list of part names, got {parts!r}")
    return doc


def screws_from_json(doc: dict[str, Any]) -> list[FusedScrew]:
    """The entries of a ``read_map_json`` document in file order (no observations: map.json holds none)."""
    return [
        FusedScrew(
            position_base_m=np.array(s["position_base_m"], dtype=float),
            axis_base=np.array(s["axis_base"], dtype=float) / np.linalg.norm(s["axis_base"]),
            class_name=s["class"],
            confidence=float(s.get("confidence", 1.0)),
            views=int(s.get("views", 0)),
            sigma_m=math.nan,
            best_view_angle_deg=math.nan,
            aligned=bool(s.get("aligned", True)),
        )
        for s in doc["screws"]
    ]


def map_from_json(doc: dict[str, Any], plan: ScanPlan, source: str = "previous map") -> MapResult:
    """The map of a ``read_map_json`` document as a ``MapResult`` to join later stages to
    (``combine_stages``): its screws (no observations: map.json holds none), order, stages and cycle
    figures. Its views and active loops are rows that carry only their phase and stage (from ``source``),
    and ``plan`` stands in for its plan."""
    rows = sorted(enumerate(doc["screws"]), key=lambda item: item[1]["order"])
    screws = screws_from_json(doc)
    stage_of = [int(s.get("stage", 1)) for s in doc["screws"]]
    cycle = doc.get("cycle", {})
    stages = doc.get("stages", [])
    if stages:
        views_by_stage = [(k + 1, st.get("views_by_phase") or {"earlier": st.get("views", 0)})
                          for k, st in enumerate(stages)]
    else:
        views_by_stage = [(1, cycle.get("views_by_phase") or {"earlier": cycle.get("views", 0)})]
    phases = [(stage, str(phase)) for stage, by_phase in views_by_stage for phase, n in by_phase.items()
              for _ in range(int(n))]
    views = [{"id": i, "phase": phase, "stage": stage, "from": source} for i, (stage, phase) in enumerate(phases)]
    converged = int(cycle.get("converged_loops", 0))
    loops = [{"phase": "earlier", "outcome": "converged" if k < converged else "not converged", "from": source}
             for k in range(int(cycle.get("active_loops", 0)))]
    perception = _seconds(cycle.get("perception_s"), "cycle.perception_s")
    return MapResult(
        screws=screws,
        order=[i for i, _ in rows],
        plan=plan,
        observations=[],
        views=views,
        loops=loops,
        motion_s=_seconds(cycle.get("motion_s"), "cycle.motion_s"),
        full_speed_motion_s=_seconds(cycle.get("motion_at_ur10e_top_speed_s"), "cycle.motion_at_ur10e_top_speed_s"),
        perception_ms={k: 1000 * v for k, v in perception.items()},
        skipped_viewpoints=[],
        flagged_for_revisit=int(cycle.get("flagged_for_revisit", 0)),
        look_past_views=int(cycle.get("look_past_views", 0)),
        confirmation_views=int(cycle.get("confirmation_views", 0)),
        unresolved=[i for i, s in enumerate(screws) if not s.aligned],
        tool_path_m=float(cycle.get("tool_path_m", 0.0)),
        tool_path_cost=0.0,
        stopped=doc.get("stopped"),
        gap_views=int(cycle.get("gap_views", 0)),
        stage_of_screw=stage_of if stages else [],
        removed_parts=[list(st.get("removed_before", [])) for st in stages[1:]],
        stage_cycle_s=[float(st.get("cycle_s") or 0.0) for st in stages],
    )


def join_to_previous(
    previous: dict[str, Any],
    result: MapResult,
    taken_off: Sequence[str],
    radius_m: float,
    turn_cost_m_per_rad: float,
    seat_radius_m: float = 0.015,
) -> MapResult:
    """``result``, a map made after the parts ``taken_off`` came off, joined to the earlier map
    ``previous`` (``read_map_json``) as its next stage (``combine_stages``). Every earlier entry counts
    as a fastener that may have been taken out: nothing is added on its seat (``on_a_seat``)."""
    earlier = map_from_json(previous, result.plan)
    return combine_stages(
        [earlier, result], [list(taken_off)], radius_m, turn_cost_m_per_rad, [earlier.screws], seat_radius_m
    )
