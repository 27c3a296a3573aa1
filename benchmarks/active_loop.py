"""Active loop in simulation: iterations to converge, final errors and per-iteration timings.

    .venv/bin/python benchmarks/active_loop.py [--scenes 20] [--seed 10000] [--weights W | --truth-detector]
        [--no-flip-tta]

Prints a Markdown table: median/p90 of iterations, true final angle error (deg), target position error
(mm), perception time per iteration (ms, everything but the network forward) and the network forward
(ms), against the targets of the active-loop issue.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=20, help="held-out packs, one episode each (20)")
    parser.add_argument("--seed", type=int, default=10_000, help="first held-out pack seed (10000)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--weights", help="detector checkpoint; default: the shipped model")
    which.add_argument("--truth-detector", action="store_true", help="detector double reading the sim's truth")
    parser.add_argument("--box-refiner", help="box-refiner checkpoint or 'depth'; default: the shipped refiner")
    parser.add_argument("--no-flip-tta", action="store_true", help="network once per frame, not also mirrored")
    parser.add_argument("--json", help="write per-scene rows here")
    args = parser.parse_args()
    if args.scenes < 1:
        parser.error(f"--scenes must be >= 1, got {args.scenes}")
    if args.truth_detector and args.no_flip_tta:
        parser.error("--no-flip-tta is for the network; the truth double (--truth-detector) runs no network")
    args.no_box_refinement = False

    from tqdm import tqdm

    from activescrew.active.commands import load_box_refiner, load_detector
    from activescrew.active.simulation import run_episode
    from activescrew.active.truth import SimTruthDetector
    from activescrew.sim import SimCell

    rows = []
    label = ""
    # one network for all scenes: a fresh one pays its first-call set-up inside the timed iterations
    network = None if args.truth_detector else load_detector(args.weights, 0.25, not args.no_flip_tta)
    refiner, refiner_label = load_box_refiner(args)
    for i in tqdm(range(args.scenes), unit="scene", file=sys.stderr):
        seed = args.seed + i
        with SimCell(seed) as cell:
            if network is None:
                detector, label = SimTruthDetector(cell), "detector double reading the simulator's truth"
            else:
                detector, label = network
            ep = run_episode(cell, detector, seed, box_refiner=refiner)
        its = ep.result.iterations
        rows.append(
            {
                "seed": seed,
                "outcome": ep.result.outcome,
                "iterations": len(its),
                "final_angle_error_deg": ep.truth.get("final_angle_error_deg"),
                "target_position_error_mm": ep.truth.get("target_position_error_mm"),
                "perception_ms": [it.timings_ms.get("perception") for it in its if "perception" in it.timings_ms],
                "detect_ms": [it.timings_ms.get("detect") for it in its],
                "refine_ms": [it.timings_ms["refine"] for it in its if "refine" in it.timings_ms],
            }
        )

    def stat(values: list[float]) -> str:
        v = [x for x in values if x is not None]
        return f"{np.median(v):.3f} / {np.percentile(v, 90):.3f}" if v else "n/a"

    converged = sum(r["outcome"] == "converged" for r in rows)
    perception = [x for r in rows for x in r["perception_ms"]]
    detect = [x for r in rows for x in r["detect_ms"]]
    print(f"## Active loop, {args.scenes} held-out packs (seeds {args.seed}..{args.seed + args.scenes - 1})")
    print(f"detector: {label}; post-detection boxes: {refiner_label}\n")
    print("| quantity | median / p90 | target |")
    print("|---|---|---|")
    print(f"| converged | {converged}/{len(rows)} | |")
    partial = sum(r["outcome"] == "partially_aligned" for r in rows)
    print(f"| partially aligned (aligned pose out of reach) | {partial}/{len(rows)} | |")
    print(f"| iterations (incl. the final check) | {stat([r['iterations'] for r in rows])} | <= 3 (median) |")
    print(f"| final angle error, truth (deg) | {stat([r['final_angle_error_deg'] for r in rows])} | < 1 |")
    position = stat([r["target_position_error_mm"] for r in rows])
    print(f"| target position error, truth (mm) | {position} | <= 1.5 (median) |")
    print(f"| perception per iteration, no network (ms) | {stat(perception)} | <= 30 |")
    if network is None:  # the double's detect call reads the simulator's truth: no network runs
        print(f"| truth double's detect call per iteration, no network (ms) | {stat(detect)} | reported |")
    else:
        print(f"| network forward per iteration (ms) | {stat(detect)} | reported |")
    refine = [x for r in rows for x in r["refine_ms"]]
    print(f"| post-detection box refinement, once per run (ms) | {stat(refine)} | reported |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
