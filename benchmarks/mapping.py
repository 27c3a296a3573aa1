"""Whole-pack screw map on held-out simulated packs: recall, precision, errors and cycle time per screw.

    .venv/bin/python benchmarks/mapping.py [--packs 3] [--first-seed 10000] [--weights W] [--json OUT]

Without ``--weights`` the detector is the simulator-truth double (``SimTruthDetector``: the true
boxes of screws at least 30 % visible), which isolates planning, the active loop and fusion from
the network. A match is the same class within 5 mm (one-to-one, closest first). Arm motion is the
simulated UR10e's joint motion under the default safety limits (joint speed cap 0.5 rad/s; the
same joint moves at the UR10e's top joint speeds are shown too); perception is measured wall time
on this machine (rendering counts as "capture"). "In sight" screws are those some reachable,
collision-free probe view (along the axis, and 30, 50 or 66 deg off it) sees at least 30 % of
(``screws_in_sight``); the rest lie under busbars, covers or cables. Recall over them is shown
beside the recall over all screws, which is what the target is about.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

TARGETS = {"recall": 0.99, "precision": 0.99, "median_position_error_mm": 1.5, "median_axis_error_deg": 1.0}


def run_pack(
    seed: int, weights: str | None, conf: float, config: Any, refiner: Any, flip_tta: bool = False,
    box_from_view: bool = False, verifier: Any = None, stages: int = 1,
) -> dict[str, Any]:
    """Map simulated pack ``seed`` with ``config`` (a MapConfig) and score it against the truth; with
    ``stages`` > 1 in stages, the parts whose fasteners the map holds taken off between them."""
    from activescrew.mapping.simulation import (
        covered_screws,
        map_simulated_pack,
        map_simulated_pack_in_stages,
        score_map,
        screws_in_sight,
    )
    from activescrew.sim import SimCell

    t0 = time.perf_counter()
    with SimCell(seed) as cell:
        if weights:
            from activescrew.active.commands import load_detector

            detector, _ = load_detector(weights, conf, flip_tta)
            if verifier is not None:
                from activescrew.detection.verifier import VerifiedDetector

                detector = VerifiedDetector(detector, verifier)
        else:
            from activescrew.active.truth import SimTruthDetector

            detector = SimTruthDetector(cell)
        patches = None
        if box_from_view:  # as the real cell's `--pack-box view`: plan over the measured box's faces
            from activescrew.mapping.plan import patches_from_box
            from activescrew.mapping.simulation import sim_overview_extent

            extent = sim_overview_extent(cell)
            patches = patches_from_box(extent.lo_m, extent.hi_m)
        if stages > 1:
            covered = covered_screws(cell)  # before any part comes off; rays only, the arm stays
            result, truth = map_simulated_pack_in_stages(
                cell, detector, config, box_refiner=refiner, patches=patches, max_stages=stages
            )
            wall_s = time.perf_counter() - t0
            with SimCell(seed) as untouched:  # in sight of the pack as it was, every part on it
                in_sight = screws_in_sight(untouched)
        else:
            result, truth = map_simulated_pack(
                cell, detector, config,
                box_refiner=refiner, patches=patches,
            )
            wall_s = time.perf_counter() - t0
            in_sight, covered = screws_in_sight(cell), covered_screws(cell)
        truth = score_map(cell, result.screws, in_sight=in_sight, covered=covered)
    cycle = result.cycle()
    return {
        "seed": seed,
        "wall_s": round(wall_s, 2),
        **{k: truth[k] for k in ("recall", "precision", "median_position_error_mm", "median_axis_error_deg")},
        "truth_screws": truth["truth_screws"],
        "in_sight_screws": truth["in_sight_screws"],
        "recall_in_sight": truth["recall_in_sight"],
        "out_of_sight_surfaces": truth["missed_out_of_sight"],
        "covered_screws": truth["covered_screws"],
        "open_screws": truth["truth_screws"] - truth["covered_screws"],
        "recall_covered": truth["recall_covered"],
        "recall_open": truth["recall_open"],
        "map_screws": truth["map_screws"],
        "missed_surfaces": truth["missed_surfaces"],
        "cycle": cycle,
        "skipped_viewpoints": len(result.skipped_viewpoints),
        "stages": result.to_json().get("stages", []),
    }


def pooled_share(rows: list[dict[str, Any]], key: str, weight: str) -> float | None:
    """A per-pack share pooled over the packs that have one, weighted by its denominator (None: none has)."""
    have = [r for r in rows if r[key] is not None and r[weight]]
    total = sum(r[weight] for r in rows if r[key] is not None)
    return float(sum(r[key] * r[weight] for r in have) / total) if have and total else None


def median_of(rows: list[dict[str, Any]], key: str) -> float | None:
    values = [r[key] for r in rows if r[key] is not None]
    return float(np.median(values)) if values else None


def package_versions() -> dict[str, str]:
    """Versions of the packages a map depends on in detail (renders, filters, the network's arithmetic)."""
    from contextlib import suppress
    from importlib.metadata import PackageNotFoundError, version

    import cv2

    out = {"cv2 (imported)": str(cv2.__version__)}
    for name in ("torch", "torchvision", "numpy", "mujoco", "opencv-contrib-python-headless", "opencv-python"):
        with suppress(PackageNotFoundError):
            out[name] = version(name)
    return out


def main(argv: list[str] | None = None) -> int:
    from activescrew.active.commands import fixed
    from activescrew.mapping.commands import add_strategy_options, strategy_config

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--packs", type=int, default=3, help="held-out packs (3)")
    parser.add_argument("--first-seed", type=int, default=10_000, help="first pack seed (10000, held out)")
    parser.add_argument("--weights", help="detector checkpoint; default: the simulator-truth detector double")
    parser.add_argument("--conf", type=float, default=0.25, help="detector confidence threshold (0.25)")
    parser.add_argument("--box-refiner", help="box-refiner checkpoint or 'depth' (default: the shipped refiner)")
    parser.add_argument("--no-box-refinement", action="store_true",
                        help="keep the detector's boxes in the aligned views (`map --no-box-refinement`)")
    parser.add_argument("--flip-tta", action="store_true", help="also detect in the mirrored frame (map default: off)")
    parser.add_argument("--pack-box-from-view", action="store_true",
                        help="plan over the faces of the pack box measured from an overview frame 1 m above the "
                             "pack (`map --pack-box view`), not over the pack's true surfaces")
    parser.add_argument("--stages", type=int, default=1, metavar="N",
                        help="map in up to N stages: after each map the busbars, brackets and covers whose "
                             "fasteners it holds come off and what they covered is mapped again (default 1: "
                             "one map of the pack as it stands, the issue's figure)")
    parser.add_argument("--threads", type=int,
                        help="torch CPU threads (default: torch's); maps differ in detail between thread counts")
    add_strategy_options(parser)  # `map`'s, with its defaults
    verifier_group = parser.add_mutually_exclusive_group()
    verifier_group.add_argument("--verifier", help="detection-verifier checkpoint for the network's boxes (default: "
                                                   "the shipped one; the truth double's boxes are not checked)")
    verifier_group.add_argument("--no-verifier", action="store_true",
                                help="map with the network's own classes and scores")
    parser.add_argument("--json", dest="json_out", help="write the rows and the summary here")
    args = parser.parse_args(argv)
    if args.packs < 1:
        parser.error(f"--packs must be >= 1, got {args.packs}")
    if not 0.0 <= args.conf <= 1.0:
        parser.error(f"--conf must be in [0, 1], got {args.conf}")
    if args.stages < 1:
        parser.error(f"--stages must be at least 1, got {args.stages}")
    if args.stages > 1 and args.pack_box_from_view:
        parser.error("--stages needs the pack's true surfaces to plan the later stages, not --pack-box-from-view")
    if args.threads is not None and args.threads < 1:
        parser.error(f"--threads must be at least 1, got {args.threads}")
    if args.no_box_refinement and args.box_refiner:
        parser.error("--no-box-refinement and --box-refiner exclude each other")
    config = strategy_config(args)
    config = replace(config, loop=replace(config.loop, refine_boxes=not args.no_box_refinement))
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from activescrew.active.commands import load_box_refiner

    refiner, refiner_label = load_box_refiner(args)
    verifier, verifier_label = None, "none (truth double)"
    if args.weights:
        from activescrew.mapping.commands import load_verifier_option

        verifier, verifier_label = load_verifier_option(args)
    if args.first_seed < 10_000:
        print("note: seeds below 10000 overlap the training packs", file=sys.stderr)
    label = (
        f"YOLOX checkpoint {args.weights}"
        if args.weights
        else "simulator-truth detector double (not a network)"
    )
    rows = []
    for i in range(args.packs):
        row = run_pack(
            args.first_seed + i, args.weights, args.conf, config, refiner, args.flip_tta, args.pack_box_from_view,
            verifier, args.stages,
        )
        rows.append(row)
        print(
            f"pack {row['seed']}: {row['map_screws']}/{row['truth_screws']} screws, {row['wall_s']} s wall"
            + "".join(f"; stage {st['stage']}: {st['screws']} screws, {st['views']} views" for st in row["stages"]),
            file=sys.stderr,
        )

    packages = package_versions()
    print(
        f"Whole-pack map, {label}, packs {args.first_seed}..{args.first_seed + args.packs - 1}, "
        f"look-past views <= {config.look_past_views}, aligned-view boxes: {refiner_label}, planned over "
        f"{'the box measured from an overview frame' if args.pack_box_from_view else 'the true surfaces'}, "
        f"cut boxes placed {'by their uncut edges' if config.occluded_box_fit else 'by their centre'}, "
        f"heads under their first plane {'placed on the plane behind' if config.plane_behind else 'left there'}, "
        f"confirmation views <= {config.confirm.views}, detection verifier: {verifier_label}, "
        f"zoomed tiles in {', '.join(config.tiled_phases) if config.tiled_phases and args.weights else 'no'} views, "
        f"{torch.get_num_threads()} torch threads, "
        + ("one map of the pack as it stands; " if args.stages == 1
           else f"up to {args.stages} stages, fastened parts taken off between them; ")
        + ", ".join(f"{k} {v}" for k, v in packages.items()) + "\n"
    )
    print(
        "| pack | screws (truth / in sight / map) | recall | recall in sight | precision "
        "| median pos. err. (mm) | median axis err. (deg) | unaligned | cycle per screw (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['seed']} | {r['truth_screws']} / {r['in_sight_screws']} / {r['map_screws']} "
            f"| {fixed(r['recall'], 3)} | {fixed(r['recall_in_sight'], 3)} | {fixed(r['precision'], 3)} "
            f"| {fixed(r['median_position_error_mm'], 2)} | {fixed(r['median_axis_error_deg'], 2)} "
            f"| {r['cycle']['unresolved']} | {r['cycle']['per_screw_s']:.2f} |"
        )
    n_truth = sum(r["truth_screws"] for r in rows)
    n_map = sum(r["map_screws"] for r in rows)
    n_sight = sum(r["in_sight_screws"] for r in rows)
    # None where no pack has the figure (an empty map has no precision, one without matches no errors)
    summary: dict[str, float | None] = {
        "recall": pooled_share(rows, "recall", "truth_screws"),
        "recall_in_sight": pooled_share(rows, "recall_in_sight", "in_sight_screws"),
        "recall_covered": pooled_share(rows, "recall_covered", "covered_screws"),
        "recall_open": pooled_share(rows, "recall_open", "open_screws"),
        "precision": pooled_share(rows, "precision", "map_screws"),
        "median_position_error_mm": median_of(rows, "median_position_error_mm"),
        "median_axis_error_deg": median_of(rows, "median_axis_error_deg"),
    }
    print("\n| figure | measured | target | met |")
    print("|---|---|---|---|")
    for key, target in TARGETS.items():
        value = summary[key]
        if key == "recall":
            print(
                f"| recall over the {n_sight} of {n_truth} screws a reachable view sees >= 30 % of "
                f"(not the target's definition) | {fixed(summary['recall_in_sight'], 3)} | ({target}) | - |"
            )
            n_covered = sum(r["covered_screws"] for r in rows)
            print(
                f"| recall over the {n_truth - n_covered} open screws and the {n_covered} with a part within "
                f"25 mm over the head (busbar, cable, bracket) | {fixed(summary['recall_open'], 3)} / "
                f"{fixed(summary['recall_covered'], 3)} | - | - |"
            )
        if value is None:
            met = "n/a"
        else:
            met = "yes" if (value >= target if key in ("recall", "precision") else value <= target) else "no"
        print(f"| {key} (pooled recall/precision, median of pack medians) | {fixed(value, 3)} | {target} | {met} |")
    screws = max(n_map, 1)
    parts: dict[str, float] = {}
    for r in rows:
        c = r["cycle"]
        for k, v in c["motion_s"].items():
            parts[f"arm motion: {k}"] = parts.get(f"arm motion: {k}", 0.0) + v
        for k, v in c["perception_s"].items():
            parts[f"perception: {k}"] = parts.get(f"perception: {k}", 0.0) + v
    full = sum(sum(r["cycle"]["motion_at_ur10e_top_speed_s"].values()) for r in rows)
    print("\n| cycle time part | s per screw |")
    print("|---|---|")
    for k, v in parts.items():
        print(f"| {k} | {v / screws:.3f} |")
    print(f"| **total** | **{sum(parts.values()) / screws:.3f}** |")
    print(
        f"| (arm motion at the UR10e's top joint speeds instead of the 0.5 rad/s cap) | {full / screws:.3f} |"
    )
    views = sum(r["cycle"]["views"] for r in rows)
    loops = sum(r["cycle"]["active_loops"] for r in rows)
    print(
        f"\n{views / len(rows):.1f} captures ({sum(r['cycle']['look_past_views'] for r in rows) / len(rows):.1f} "
        f"look-past, {sum(r['cycle']['gap_views'] for r in rows) / len(rows):.1f} pattern-gap, "
        f"{sum(r['cycle']['confirmation_views'] for r in rows) / len(rows):.1f} confirmation) and "
        f"{loops / len(rows):.1f} active-loop runs per pack; "
        f"{sum(r['skipped_viewpoints'] for r in rows)} scan viewpoints skipped in all"
    )
    if args.json_out:
        Path(args.json_out).write_text(
            json.dumps({"detector": label, "box_refiner": refiner_label, "torch_threads": torch.get_num_threads(),
                        "packages": packages,
                        "look_past_views": config.look_past_views, "occluded_box_fit": config.occluded_box_fit,
                        "plane_behind": config.plane_behind, "confirm_views": config.confirm.views,
                        "gap_views": config.pattern.views, "tiled_phases": list(config.tiled_phases),
                        "verifier": verifier_label, "stages": args.stages,
                        "rows": rows, "summary": summary}, indent=1)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
