"""`activescrew map`: scan the whole pack, run the active loop per screw cluster, write map.json."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Any


def configure_map(parser: argparse.ArgumentParser) -> None:
    from activescrew.active.commands import add_box_refiner_options, add_cell_options, add_detector_options

    add_cell_options(parser, "map the pack")
    # off: in the map's many oblique scan views the mirrored pass's extra boxes cost precision
    add_detector_options(parser, flip_tta=False)
    add_box_refiner_options(parser)
    add_verifier_options(parser)
    parser.add_argument(
        "--pack-box",
        help="pack bounding box in the base frame, 'xmin,ymin,zmin,xmax,ymax,zmax' in m, or 'view': measure "
             "it from one depth frame (real cell: at the arm's current pose, which must show the whole pack "
             "with table around it; simulation: from --overview-height above the pack). Required on the real "
             "cell; in simulation the default plans over the pack's true surfaces",
    )
    parser.add_argument("--overview-height", type=float, default=1.0, metavar="M",
                        help="simulation with --pack-box view: camera height above the table for that frame (1.0 m)")
    parser.add_argument(
        "--base-positions",
        choices=["one", "auto"],
        default="one",
        help="one base position (default) or plan mobile-base positions for large packs",
    )
    parser.add_argument("--seed", type=int, default=0, help="simulated pack (0)")
    parser.add_argument("--stages", type=int, default=1, metavar="N",
                        help="simulation: map in up to N stages; after each map the busbars, brackets and covers "
                             "whose fasteners it holds within 5 mm come off, and what they covered is mapped "
                             "again (default 1: one map of the pack as it stands). On the real cell take the "
                             "parts off and run `map --previous` for each later stage")
    parser.add_argument(
        "--previous", metavar="MAP_JSON",
        help="map the next stage after the map in this file (an earlier `map --json`, or a report's map.json, "
             "made in the same base frame), once parts have come off: its screws get no active loop again, this "
             "run adds only screws that no earlier entry lies within 10 mm of and that sit on no earlier "
             "entry's seat (15 mm of its axis), and the map written holds both, the earlier screws first in the "
             "order and each screw with its stage",
    )
    parser.add_argument(
        "--taken-off", metavar="PARTS",
        help="with --previous: the parts taken off since that map, a comma list. Real cell: names for the "
             "record (map.json's stages[].removed_before). Simulation: the removable parts the cell takes off "
             "before mapping (e.g. busbar_0; a wrong name lists them), and without --pack-box the plan covers "
             "only the surfaces they covered",
    )
    parser.add_argument("--no-revisit", action="store_true", help="do not revisit screws seen only obliquely")
    add_strategy_options(parser)
    parser.add_argument("--plan-only", action="store_true",
                        help="plan the scan, print its viewpoints, write plan.json and plan.png (--report) or "
                             "the plan (--json), and stop: the arm does not move and no detector is loaded (the "
                             "real cell connects to read the arm's pose, and with --pack-box view one frame)")
    parser.add_argument("--json", dest="json_out", help="write map.json here (the plan with --plan-only)")
    parser.add_argument("--report", help="write map.json, map.png and plan.json into this folder (plan.json and "
                                         "plan.png with --plan-only)")


def add_strategy_options(parser: argparse.ArgumentParser) -> None:
    """The options that choose the map's views and how heads are placed, shared by `map` and
    benchmarks/mapping.py: --look-past-views, --gap-views, --tiled-phases, --confirm-views,
    --no-occluded-box-fit, --no-plane-behind (defaults: MapConfig's)."""
    from activescrew.mapping.scan import MapConfig

    look_past_default = MapConfig().look_past_views
    parser.add_argument("--look-past-views", type=int, default=look_past_default, metavar="N",
                        help="after the scan, at most N views past cables and busbars at surface parts no view "
                             f"has seen (default {look_past_default}; 0 = off, a shorter cycle; "
                             "docs/mapping.md has what they gain and cost)")
    gap_default = MapConfig().pattern.views
    parser.add_argument("--gap-views", type=int, default=gap_default, metavar="N",
                        help="after the look-past views, at most N views at gaps in the screw patterns (three "
                             "screws on one plane at a right angle predict a fourth that the map lacks), each "
                             f"from the side the captured depth leaves most open (default {gap_default}; 0 = off)")
    tiled_default = ",".join(MapConfig().tiled_phases) or "none"
    parser.add_argument("--tiled-phases", default=tiled_default, metavar="PHASES",
                        help="views whose network detection also runs on four overlapping tiles zoomed 1.75x "
                             "(small, steeply seen heads): a comma list of scan, look_past, gap, confirm, or none "
                             f"(default {tiled_default}; no effect with --truth-detector)")
    parser.add_argument("--no-occluded-box-fit", action="store_true",
                        help="place every head by its box centre, also where a part in front cuts the box short "
                             "(default: such heads are placed by the box edges left uncut)")
    parser.add_argument("--no-plane-behind", action="store_true",
                        help="keep the first background plane also where the head's depth lies under it "
                             "(default: such heads are placed on a plane fitted to the background behind it)")
    confirm_default = MapConfig().confirm.views
    parser.add_argument("--confirm-views", type=int, default=confirm_default, metavar="N",
                        help="at the end, at most N closer views of sightings too weak for the map, each from the "
                             f"direction of its best detection (default {confirm_default}; 0 = off)")


def strategy_config(args: argparse.Namespace, base: Any = None) -> Any:
    """``base`` (a MapConfig; default MapConfig()) with the options of `add_strategy_options` applied,
    or SystemExit naming a bad value."""
    from dataclasses import replace

    from activescrew.mapping.scan import MapConfig

    base = MapConfig() if base is None else base
    for option, value in (("--look-past-views", args.look_past_views), ("--gap-views", args.gap_views),
                          ("--confirm-views", args.confirm_views)):
        if value < 0:
            raise SystemExit(f"{option} must be >= 0, got {value}")
    return replace(
        base,
        look_past_views=args.look_past_views,
        occluded_box_fit=not args.no_occluded_box_fit,
        plane_behind=not args.no_plane_behind,
        confirm=replace(base.confirm, views=args.confirm_views),
        pattern=replace(base.pattern, views=args.gap_views),
        tiled_phases=parse_tiled_phases(args.tiled_phases),
    )


def parse_tiled_phases(text: str) -> tuple[str, ...]:
    """``--tiled-phases``: 'none' or a comma list of the phases in ``mapping.scan.TILED_PHASES``."""
    from activescrew.mapping.scan import TILED_PHASES

    if text.strip().lower() == "none":
        return ()
    phases = tuple(p.strip() for p in text.split(",") if p.strip())
    unknown = [p for p in phases if p not in TILED_PHASES]
    if unknown or not phases:
        raise SystemExit(
            f"--tiled-phases {text!r}: {', '.join(unknown) or 'empty'} is not a phase; give 'none' or a comma "
            f"list of {', '.join(TILED_PHASES)}"
        )
    return phases


def _tiles_label(config: Any) -> str:
    """What the detector label adds for the zoomed tiles of ``config`` (MapConfig)."""
    if not config.tiled_phases or config.tile_zoom <= 1:
        return ""
    return f", zoomed tiles ({config.tile_zoom:g}x) in the {', '.join(config.tiled_phases)} views"


def add_verifier_options(parser: argparse.ArgumentParser) -> None:
    """--verifier and --no-verifier: what rescores the network's boxes in the map's views."""
    parser.add_argument(
        "--verifier", metavar="PATH",
        help="detection verifier checkpoint (`activescrew train-verifier`) that rescores every network box "
             "from its RGB-D crop; default: the shipped one (not used with --truth-detector)",
    )
    parser.add_argument("--no-verifier", action="store_true",
                        help="map with the network's own boxes and scores")


def load_verifier_option(args: argparse.Namespace) -> tuple[Any, str]:
    """The detection verifier the options ask for (None: --no-verifier, or none shipped) and its path,
    or SystemExit naming a bad path."""
    if getattr(args, "no_verifier", False):
        return None, "none"
    from activescrew.models import DEFAULT_VERIFIER

    choice = getattr(args, "verifier", None)
    path = Path(choice) if choice else DEFAULT_VERIFIER
    if not path.exists() and not path.with_name(path.name + ".safetensors").exists():
        if choice:
            raise SystemExit(f"--verifier {choice}: not found (train one with `activescrew train-verifier`)")
        return None, "none"
    from activescrew.detection.verifier import DetectionVerifier

    try:
        return DetectionVerifier.from_checkpoint(path), str(path)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"--verifier: {exc}") from None


def with_verifier(args: argparse.Namespace, detector: Any, label: str) -> tuple[Any, str]:
    """``detector`` wrapped in the verifier the options ask for, and its label (SystemExit naming a bad path)."""
    verifier, path = load_verifier_option(args)
    if verifier is None:
        return detector, label
    from activescrew.detection.verifier import VerifiedDetector

    names = getattr(detector, "class_names", None)
    if names is not None and list(names) != list(verifier.config.class_names):
        raise SystemExit(
            f"--verifier {path}: trained for the classes {list(verifier.config.class_names)}, the detector has "
            f"{list(names)}"
        )
    return VerifiedDetector(detector, verifier), f"{label}, boxes rescored by the detection verifier {path}"


def _outputs(
    args: argparse.Namespace,
    payload: dict[str, Any],
    result: Any,
    patches: Any,
    title: str,
    truth_positions: Any = None,
) -> None:
    from activescrew.active.commands import json_text
    from activescrew.atomic import write_text_atomically
    from activescrew.mapping.picture import draw_map

    if args.json_out:
        write_text_atomically(args.json_out, json_text(payload))
        print(f"JSON: {args.json_out}")
    if args.report:
        folder = Path(args.report)
        texts = {"map.json": json_text(payload), "plan.json": json_text(result.plan.to_json())}
        _write_report(folder, "map.png", lambda png: draw_map(png, result, patches, title, truth_positions), texts)
        print(f"report: {folder / 'map.json'}, {folder / 'map.png'}")


def _write_report(folder: Path, picture: str, draw: Any, texts: dict[str, str]) -> None:
    """Write ``texts`` (file name -> content) and the picture ``draw(path)`` makes into ``folder``. The
    picture is drawn first under a temporary name, so when drawing fails an earlier report stays whole."""
    from activescrew.atomic import write_text_atomically

    folder.mkdir(parents=True, exist_ok=True)
    tmp_png = folder / f".{Path(picture).stem}.{os.getpid()}.tmp.png"
    try:
        draw(tmp_png)
        for name, text in texts.items():
            write_text_atomically(folder / name, text)
        os.replace(tmp_png, folder / picture)
    finally:
        tmp_png.unlink(missing_ok=True)


def _plan_outputs(args: argparse.Namespace, plan: Any, patches: Any, title: str) -> int:
    """--plan-only: print the plan's viewpoints and write it (--json, --report); 0, or 1 when it leaves
    tiles unseen."""
    from activescrew.active.commands import json_text
    from activescrew.atomic import write_text_atomically
    from activescrew.geometry.transforms import angle_between
    from activescrew.mapping.picture import draw_plan

    print(f"plan: {plan.message}")
    print("| view | base | kind | camera position (m) | tilt from straight down (deg) | tiles |")
    print("|---:|---:|---|---|---:|---:|")
    for i, view in enumerate(plan.viewpoints):
        T = plan.T_base_camera(view)
        tilt = math.degrees(angle_between(T[:3, 2], (0.0, 0.0, -1.0)))  # optical axis against straight down
        position = ", ".join(f"{v:.3f}" for v in T[:3, 3])
        print(f"| {i} | {view.base_index} | {view.kind} | {position} | {tilt:.0f} | {len(view.tiles)} |")
    if len(plan.base_positions) > 1:
        from activescrew.mapping.plan import base_heading_deg

        for i, T in enumerate(plan.base_positions):
            x, y, z = (round(float(v), 3) for v in T[:3, 3])
            print(f"base position {i}: ({x}, {y}, {z}) m, turned {base_heading_deg(T):.0f} deg, in the frame of "
                  "base position 0")
    if plan.uncovered:
        print(f"warning: no viewpoint sees {len(plan.uncovered)} tiles: {', '.join(plan.uncovered)}")
    text = json_text(plan.to_json())
    if args.json_out:
        write_text_atomically(args.json_out, text)
        print(f"JSON: {args.json_out}")
    if args.report:
        folder = Path(args.report)
        _write_report(folder, "plan.png", lambda png: draw_plan(png, plan, patches, title), {"plan.json": text})
        print(f"report: {folder / 'plan.json'}, {folder / 'plan.png'}")
    print("--plan-only: nothing moved")
    return 1 if plan.uncovered else 0


def _summary(result: Any, truth: dict[str, Any] | None, label: str) -> None:
    cycle = result.cycle()
    print(f"detector: {label}")
    print(f"plan: {result.plan.message}")
    if result.stopped is not None:
        print(f"stopped early: {result.stopped}")
    for line in result.skipped_viewpoints:
        print(f"  skipped {line}")
    rows: list[tuple[str, Any]] = [
        ("screws mapped", len(result.screws)),
        (
            "views (scan / look-past / pattern-gap / confirmation)",
            f"{cycle['views']} ({cycle['scan_views']} / {cycle['look_past_views']} / {cycle['gap_views']} / "
            f"{cycle['confirmation_views']})",
        ),
        ("active loops (converged)", f"{cycle['active_loops']} ({cycle['converged_loops']})"),
        ("flagged for revisit / still unaligned", f"{cycle['flagged_for_revisit']} / {cycle['unresolved']}"),
        ("cycle time total / per screw (s)", f"{cycle['total_s']} / {cycle['per_screw_s']}"),
        ("arm motion (s)", ", ".join(f"{k} {v}" for k, v in cycle["motion_s"].items())),
        ("perception (s)", ", ".join(f"{k} {v}" for k, v in cycle["perception_s"].items())),
        ("unscrewing path (m)", cycle["tool_path_m"]),
    ]
    for later, removed in enumerate(result.removed_parts, start=2):
        added = sum(stage == later for stage in result.stage_of_screw)
        rows.append((f"stage {later}: screws added (after taking off)",
                     f"{added} ({', '.join(removed) or 'parts not named'})"))
    if truth is not None:
        rows += [
            ("recall / precision (same class within 5 mm)", f"{truth['recall']} / {truth['precision']}"),
            ("median position error (mm)", truth["median_position_error_mm"]),
            ("median axis error (deg)", truth["median_axis_error_deg"]),
        ]
    width = max(len(k) for k, _ in rows)
    print(f"| {'':<{width}} | value |")
    print(f"|{'-' * (width + 2)}|-------|")
    for k, v in rows:
        print(f"| {k:<{width}} | {v} |")


def run_map(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from activescrew.active.commands import check_cell_options, check_detector_options, check_output_paths, check_seed
    from activescrew.mapping.scan import MapConfig

    check_cell_options(args)
    check_detector_options(args)
    check_seed(args)
    check_output_paths(json_out=args.json_out, report=args.report)
    if args.plan_only and args.record:
        raise SystemExit("--record: --plan-only captures no views to record")
    if args.stages < 1:
        raise SystemExit(f"--stages must be at least 1, got {args.stages}")
    if args.stages > 1 and args.plan_only:
        raise SystemExit("--stages: --plan-only plans the first stage only; the later ones depend on its map")
    if args.stages > 1 and args.sim and args.pack_box is not None:
        raise SystemExit("--stages plans the later stages over the surfaces the removed parts covered: it needs "
                         "the pack's true surfaces, not --pack-box")
    if args.stages > 1 and not args.sim:
        raise SystemExit("--stages exists only in simulation: on the real cell take the parts off and run "
                         "`map --previous MAP_JSON` for the next stage")
    previous = _read_previous(args)
    config = strategy_config(args, MapConfig(revisit=not args.no_revisit))
    config = replace(config, loop=replace(config.loop, refine_boxes=not args.no_box_refinement))
    if args.sim:
        return _run_sim(args, config, previous)
    return _run_real(args, config, previous)


def _taken_off(args: argparse.Namespace) -> list[str]:
    return [name.strip() for name in (args.taken_off or "").split(",") if name.strip()]


def _read_previous(args: argparse.Namespace) -> dict[str, Any] | None:
    """The --previous map, checked (SystemExit naming what is wrong), before anything connects or moves."""
    from activescrew.mapping.stages import read_map_json

    if args.taken_off is not None and not args.previous:
        raise SystemExit("--taken-off names the parts taken off since the --previous map: give --previous too")
    if args.taken_off is not None and not _taken_off(args):
        raise SystemExit(f"--taken-off {args.taken_off!r}: no part named")
    if not args.previous:
        return None
    if args.stages > 1:
        raise SystemExit("--previous maps the one stage after that map: leave out --stages")
    try:
        previous = read_map_json(args.previous)
    except ValueError as exc:
        raise SystemExit(f"--previous: {exc}") from None
    if previous.get("stopped"):
        print(f"warning: the --previous map stopped early ({previous['stopped']}): screws it did not reach "
              "are mapped now only where this run's plan looks")
    return previous


def _join_previous(result: Any, previous: dict[str, Any] | None, taken_off: list[str], config: Any) -> Any:
    from activescrew.mapping.stages import join_to_previous

    if previous is None:
        return result
    return join_to_previous(previous, result, taken_off, config.fusion.associate_radius_m, config.turn_cost_m_per_rad)


def _take_off_in_sim(cell: Any, names: list[str], earlier: list[Any], seed: int) -> list[Any]:
    """--taken-off in simulation: take the parts off the cell; returns the surface pieces they covered.
    ``earlier``: the --previous map's entries. SystemExit naming a part the pack does not have (or has no more)."""
    from activescrew.mapping.plan import patches_from_pack
    from activescrew.mapping.simulation import entries_for_fasteners
    from activescrew.mapping.stages import patches_under

    held = cell.removable_parts()
    wrong = [name for name in names if name not in held]
    if wrong:
        raise SystemExit(f"--taken-off: {', '.join(wrong)}: not a removable part of simulated pack {seed} "
                         f"(its removable parts: {', '.join(sorted(held))})")
    corners = {name: cell.part_corners_base(name) for name in names}
    for name in names:
        if held[name] and entries_for_fasteners(cell, held[name], earlier) is None:
            print(f"warning: the --previous map lacks a fastener of {name} (same class within 5 mm); "
                  "the simulated cell takes the part off all the same")
        cell.remove_part(name)
    surfaces = [p for p in patches_from_pack(cell.pack) if p.name not in cell.removed_parts]
    return [q for name in names for q in patches_under(corners[name], surfaces, name)]


def _run_sim(args: argparse.Namespace, config: Any, previous: dict[str, Any] | None = None) -> int:
    import numpy as np

    from activescrew.active.commands import load_box_refiner
    from activescrew.mapping.plan import patches_from_box, patches_from_pack
    from activescrew.mapping.simulation import (
        covered_screws,
        map_simulated_pack,
        map_simulated_pack_in_stages,
        score_map,
    )
    from activescrew.mapping.stages import screws_from_json
    from activescrew.sim import SimCell

    if args.base_positions != "one":
        raise SystemExit(
            "--base-positions auto: the simulated cell has one fixed base (its packs fit the reach)"
        )
    box = None if args.pack_box in (None, "view") else _parse_box(args.pack_box)
    from activescrew.active.commands import recorded

    with SimCell(args.seed) as cell:
        cell.camera = recorded(cell.camera, args.record, cell.arm, cell)
        known = [] if previous is None else screws_from_json(previous)
        # before any part comes off: a later stage's truth block is about the whole pack
        covered = covered_screws(cell) if previous is not None else set()
        uncovered = None
        if previous is not None and args.taken_off:
            uncovered = _take_off_in_sim(cell, _taken_off(args), known, args.seed)
        if args.pack_box == "view":
            box = _box_from_sim_overview(cell, args.overview_height)
        if box is not None:
            patches = patches_from_box(*box)
        elif uncovered is not None:
            if not uncovered:
                raise SystemExit(f"--taken-off: {args.taken_off} covered no surface of the pack: nothing to map")
            patches = uncovered
        else:
            patches = [p for p in patches_from_pack(cell.pack) if p.name not in cell.removed_parts]
        if args.plan_only:
            from activescrew.mapping.simulation import plan_for_cell

            return _plan_outputs(args, plan_for_cell(cell, config, patches), patches,
                                 f"scan plan, simulated pack {args.seed}")
        if args.truth_detector:
            from activescrew.active.truth import SimTruthDetector

            detector: Any = SimTruthDetector(cell)
            label = "detector double reading the simulator's truth (not a network)"
        else:
            from activescrew.active.commands import load_detector

            detector, label = with_verifier(args, *load_detector(args.weights, args.conf, args.flip_tta))
            label += _tiles_label(config)
        refiner, _ = load_box_refiner(args)
        if args.stages > 1:
            result, truth = map_simulated_pack_in_stages(
                cell, detector, config, progress=print, box_refiner=refiner, patches=patches,
                max_stages=args.stages,
            )
        else:
            result, truth = map_simulated_pack(
                cell, detector, config, progress=print, box_refiner=refiner, patches=patches, known=known
            )
            if previous is not None:
                result = _join_previous(result, previous, _taken_off(args), config)
                truth = score_map(cell, result.screws, covered=covered)
        truth_positions = np.array([s.position_base_m for s in cell.screws])
        drawn = patches  # a later stage: the whole pack as it is now
        if previous is not None:
            drawn = [p for p in patches_from_pack(cell.pack) if p.name not in cell.removed_parts]
    payload = result.to_json()
    payload["detector"] = label
    payload["truth"] = truth
    payload["cycle_time_s"] = round(result.cycle_time_s, 3)
    _summary(result, truth, label)
    _outputs(args, payload, result, drawn, f"screw map, simulated pack {args.seed}", truth_positions)
    return _exit_status(result)


def _box_from_sim_overview(cell: Any, height_m: float) -> tuple[Any, Any]:
    from activescrew.mapping.extent import PackExtentError
    from activescrew.mapping.simulation import sim_overview_extent

    try:
        extent = sim_overview_extent(cell, height_m)
    except (PackExtentError, ValueError) as e:
        raise SystemExit(f"--pack-box view: {e}") from None
    return _report_box(extent)


def _measure_box(frame: Any, T_base_camera: Any) -> tuple[Any, Any]:
    from activescrew.mapping.extent import PackExtentError, pack_box_from_view

    try:
        extent = pack_box_from_view(frame.depth_m, frame.intrinsics, T_base_camera)
    except PackExtentError as e:
        raise SystemExit(f"--pack-box view: {e}") from None
    return _report_box(extent)


def _report_box(extent: Any) -> tuple[Any, Any]:
    print(extent.describe())
    print(f"  (to reuse it: --pack-box {extent.as_flag()})")
    return extent.lo_m, extent.hi_m


def _parse_box(text: str | None) -> tuple[list[float], list[float]]:
    if not text:
        raise SystemExit(
            "--pack-box xmin,ymin,zmin,xmax,ymax,zmax (m, base frame) is required on the real cell"
        )
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise SystemExit(f"--pack-box: expected 6 numbers separated by commas, got {text!r}") from None
    if len(values) != 6:
        raise SystemExit(f"--pack-box: expected 6 numbers (m), got {len(values)} in {text!r}")
    if not all(math.isfinite(v) for v in values):
        raise SystemExit(f"--pack-box: the numbers must be finite, got {text!r}")
    lo, hi = values[:3], values[3:]
    if not all(h > low for low, h in zip(lo, hi, strict=True)):
        raise SystemExit(f"--pack-box: xmax,ymax,zmax must exceed xmin,ymin,zmin, got {text!r}")
    return lo, hi


def _ask_operator(index: int, T_ref_base: Any) -> bool:
    """Mobile base: the operator moves the cart; the map assumes it stands where the plan says."""
    from activescrew.mapping.plan import base_heading_deg

    x, y, z = (round(float(v), 3) for v in T_ref_base[:3, 3])
    heading = base_heading_deg(T_ref_base)
    print(f"base position {index}: move the robot base to ({x}, {y}, {z}) m, turned {heading:.0f} deg about the "
          "vertical, in the frame of base position 0")
    try:
        answer = input("type 'yes' when it stands there (anything else skips its views): ")
    except EOFError:  # no operator on stdin (a script, a pipe): nobody can move the cart
        print("no answer (stdin closed): the views of this base position are skipped")
        return False
    return answer.strip().lower() == "yes"


def _run_real(args: argparse.Namespace, config: Any, previous: dict[str, Any] | None = None) -> int:
    if not args.host or not args.camera:
        raise SystemExit(
            "--robot ur needs --host ADDRESS and --camera realsense (there is no default robot address)"
        )
    if args.truth_detector:
        raise SystemExit("--truth-detector exists only in simulation")
    if not args.hand_eye:
        raise SystemExit(
            "--hand-eye FILE is required on the real cell (run `activescrew calibrate hand-eye` first)"
        )
    box = None if args.pack_box == "view" else _parse_box(args.pack_box)
    from activescrew.active.commands import load_box_refiner, load_detector, load_limits, make_arm, recorded
    from activescrew.hardware.interfaces import FrameError
    from activescrew.hardware.realsense import RealSenseCamera, RealSenseConfig
    from activescrew.mapping.plan import ik_reachability, patches_from_box, plan_scan, straight_path_reachability
    from activescrew.mapping.scan import PackMapper
    from activescrew.mapping.stages import screws_from_json

    limits = load_limits(args.limits)
    print(limits.describe())
    if not args.plan_only:  # before connecting: a bad path fails with the arm untouched
        detector, label = with_verifier(args, *load_detector(args.weights, args.conf, args.flip_tta))
        label += _tiles_label(config)
        refiner, _ = load_box_refiner(args)
    arm = make_arm(args.host, args.hand_eye, limits, args.tcp_offset_m)
    camera = recorded(RealSenseCamera(RealSenseConfig(serial=args.serial)), args.record, arm)
    with arm, camera:
        if box is None:  # --pack-box view: the frame at the pose the operator left the arm in
            try:
                frame = camera.read()
            except FrameError as e:
                raise SystemExit(f"--pack-box view: no frame from the camera: {e}") from None
            box = _measure_box(frame, arm.camera_pose())
        patches = patches_from_box(*box)
        plan = plan_scan(
            patches,
            camera.intrinsics,
            ik_reachability(arm.T_tcp_camera, limits),
            config.scan,
            base_positions="auto" if args.base_positions == "auto" else None,
            start_position_m=arm.camera_pose()[:3, 3],
            from_start=straight_path_reachability(arm.tcp_pose(), arm.T_tcp_camera, arm.joint_positions(), limits),
        )
        if args.plan_only:
            return _plan_outputs(args, plan, patches, "scan plan, real cell")
        print(plan.message)
        if plan.uncovered:
            print("warning: the map will miss screws on the unseen tiles")
        result = PackMapper(
            detector,
            camera,
            arm,
            plan,
            config,
            limits,
            change_base=_ask_operator,
            progress=print,
            box_refiner=refiner,
            known=[] if previous is None else screws_from_json(previous),
        ).run()
    result = _join_previous(result, previous, _taken_off(args), config)
    payload = result.to_json()
    payload["detector"] = label
    _summary(result, None, label)
    _outputs(args, payload, result, patches, "screw map, real cell")
    return _exit_status(result)


def _exit_status(result: Any) -> int:
    """0 for a map with screws, 1 for an empty one, 3 (as for a device fault) when the run was stopped."""
    if result.stopped is not None:
        print(f"error: the map run stopped early ({result.stopped}); its outputs hold the "
              f"{len(result.screws)} screws seen until then", file=sys.stderr)
        return 3
    return 0 if result.screws else 1
