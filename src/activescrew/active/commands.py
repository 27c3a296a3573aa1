"""`activescrew run`, `demo` and `experiment`: the active loop in simulation or on the real cell."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from activescrew.atomic import write_text_atomically

log = logging.getLogger(__name__)


def add_detector_options(parser: argparse.ArgumentParser, flip_tta: bool = True) -> None:
    """--weights, --truth-detector, --conf and --[no-]flip-tta (default ``flip_tta``), shared by the
    commands that run a detector in the cell."""
    parser.add_argument("--weights", help="detector checkpoint (.safetensors or .onnx); default: the shipped model")
    parser.add_argument(
        "--truth-detector",
        action="store_true",
        help="simulation only: use a detector double that returns the simulator's true boxes",
    )
    parser.add_argument("--conf", type=float, default=0.25, help="detector confidence threshold (0.25)")
    parser.add_argument(
        "--flip-tta", action=argparse.BooleanOptionalAction, default=flip_tta,
        help="also detect in the mirrored frame, the boxes of both passes through one NMS (twice the network "
             f"time); default: {'on' if flip_tta else 'off'}",
    )


def add_cell_options(parser: argparse.ArgumentParser, verb: str) -> None:
    """--sim or --robot ur with --host, --camera, --hand-eye and --limits (``verb`` names the action)."""
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--sim", action="store_true", help=f"{verb} in the MuJoCo cell")
    where.add_argument("--robot", choices=["ur"], help=f"{verb} on a real UR arm (needs --host and --camera)")
    parser.add_argument("--host", help="UR controller address (no default: set it yourself)")
    parser.add_argument("--camera", choices=["realsense"], help="camera on the real cell")
    parser.add_argument("--serial", help="RealSense serial number (default: the first camera; `activescrew devices`)")
    parser.add_argument("--hand-eye", help="hand-eye calibration JSON from `activescrew calibrate hand-eye`")
    parser.add_argument("--limits", help="safety limits file (TOML or JSON); default: the conservative defaults")
    parser.add_argument("--record", metavar="DIR",
                        help="write every captured RGB-D frame with its camera pose into DIR (new or empty): "
                             "images/ (RGB PNG, opens in LabelImg), depth/ (16-bit PNG, 0.1 mm), poses/ (JSON); "
                             "in simulation also Annotations/ (the true boxes, LabelImg VOC: a training set)")
    parser.add_argument("--tcp-offset-m", type=float, nargs=3, metavar=("X", "Y", "Z"),
                        help="tool tip in the flange frame, m, sent with setTcp; the safety limits then bound "
                             "the tip (default 0 0 0: TCP = flange)")  # fmt: skip


def _add_loop_options(parser: argparse.ArgumentParser) -> None:
    add_detector_options(parser)
    parser.add_argument("--standoff-m", type=float, default=0.30, help="camera-to-screw distance when aligned (0.30)")
    parser.add_argument("--angle-tol-deg", type=float, default=1.0, help="alignment tolerance, deg (1.0)")
    parser.add_argument("--max-iterations", type=int, default=5, help="alignment iterations before giving up (5)")
    parser.add_argument(
        "--no-partial-alignment", action="store_true",
        help="when the arm refuses the aligned pose, abort instead of trying it rolled over and then "
             "part of the way (outcome partially_aligned)",
    )
    add_box_refiner_options(parser)


def add_box_refiner_options(parser: argparse.ArgumentParser) -> None:
    """--box-refiner and --no-box-refinement: what tightens the aligned views' boxes."""
    parser.add_argument(
        "--box-refiner", metavar="PATH|depth",
        help="what tightens the post-detection boxes: a box-refiner checkpoint (`activescrew train-refiner`), "
             "or 'depth' for the raised-depth-region rule; default: the shipped refiner",
    )
    parser.add_argument(
        "--no-box-refinement", action="store_true",
        help="keep the detector's post-detection boxes as they are",
    )


def configure_run(parser: argparse.ArgumentParser) -> None:
    add_cell_options(parser, "run")
    parser.add_argument("--bag", help="RealSense .bag recording to play instead of a live camera")
    parser.add_argument("--seed", type=int, default=0, help="simulated pack and start view (0)")
    parser.add_argument("--start", choices=["oblique", "top"], default="oblique", help="simulated start view")
    parser.add_argument("--json", dest="json_out", help="write the result JSON here")
    parser.add_argument("--report", help="write an HTML report into this folder")
    _add_loop_options(parser)


def configure_demo(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=3, help="simulated pack and start view (3)")
    parser.add_argument("--out", default="runs/demo", help="report folder (runs/demo)")
    _add_loop_options(parser)


def configure_experiment(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=["active-vs-static"], help="which experiment")
    parser.add_argument("--scenes", type=int, default=20, help="held-out packs (20)")
    parser.add_argument("--seed", type=int, default=10_000, help="first pack seed (10000, outside training seeds)")
    parser.add_argument("--json", dest="json_out", help="write the JSON here")
    parser.add_argument(
        "--threads", type=int, metavar="N",
        help="torch CPU threads (default: torch's); recorded in the JSON, since loop runs can differ in detail "
             "between thread counts",
    )
    parser.add_argument(
        "--eval-conf", type=float, default=0.001,
        help="score threshold of the detection pass that mAP is computed from (0.001, as `activescrew eval`); "
             "the loop itself runs at --conf",
    )
    _add_loop_options(parser)


def json_text(payload: Any) -> str:
    """``payload`` as JSON text; NaN and infinities, which JSON has no words for, become null."""

    def finite(value: Any) -> Any:
        if isinstance(value, float):
            return value if math.isfinite(value) else None
        if isinstance(value, dict):
            return {k: finite(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [finite(v) for v in value]
        return value

    return json.dumps(finite(payload), indent=1, allow_nan=False)


def check_output_paths(**paths: str | None) -> None:
    """SystemExit naming the option when an output cannot be written where it asks, before any work:
    ``json_out`` (a file; its folder is made) and ``report`` / ``out`` (folders)."""
    for key, value in paths.items():
        if not value:
            continue
        option = {"json_out": "--json"}.get(key, f"--{key}")
        path = Path(value)
        is_folder = key != "json_out"
        if path.exists() and path.is_dir() != is_folder:
            kind = "a folder" if path.is_dir() else "a file"
            raise SystemExit(f"{option} {value}: {kind} is in the way")
        parent = path.parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            raise SystemExit(f"{option} {value}: {parent} is a file, not a folder")


def check_cell_options(args: argparse.Namespace) -> None:
    """SystemExit for real-cell options given with --sim (the simulated cell would silently ignore them)."""
    if not getattr(args, "sim", False):
        return
    for option in ("host", "camera", "serial", "hand_eye", "limits", "bag", "tcp_offset_m"):
        if getattr(args, option, None):
            raise SystemExit(
                f"--{option.replace('_', '-')} applies to the real cell (--robot ur) only, not with --sim"
            )


def check_detector_options(args: argparse.Namespace) -> None:
    """SystemExit naming a detector option out of range."""
    for option in ("conf", "eval_conf"):
        value = getattr(args, option, None)
        if value is not None and not 0.0 <= value <= 1.0:
            raise SystemExit(f"--{option.replace('_', '-')} must be a score within 0..1, got {value}")


def check_loop_options(args: argparse.Namespace) -> None:
    """SystemExit naming a loop option (or --seed) out of range, before the cell is built."""
    check_detector_options(args)
    for option, unit in (("standoff_m", "m"), ("angle_tol_deg", "deg")):
        value = getattr(args, option)
        if not (math.isfinite(value) and value > 0):
            raise SystemExit(f"--{option.replace('_', '-')} must be a positive number of {unit}, got {value}")
    if args.max_iterations < 1:
        raise SystemExit(f"--max-iterations must be at least 1, got {args.max_iterations}")
    check_seed(args)


def check_seed(args: argparse.Namespace) -> None:
    seed = getattr(args, "seed", None)
    if seed is not None and seed < 0:
        raise SystemExit(f"--seed must be >= 0, got {seed}")


def _loop_config(args: argparse.Namespace) -> Any:
    from activescrew.active.config import ActiveLoopConfig

    config = ActiveLoopConfig(
        standoff_m=args.standoff_m,
        angle_tolerance_deg=args.angle_tol_deg,
        max_iterations=args.max_iterations,
        refine_boxes=not args.no_box_refinement,
    )
    if args.no_partial_alignment:
        config = replace(config, partial_alignment_fractions=(), refused_pose_rolls_deg=())
    return config


def load_box_refiner(args: argparse.Namespace) -> tuple[Any, str]:
    """The box refiner the options ask for (None: the depth rule or no refinement) and a label."""
    if getattr(args, "no_box_refinement", False):
        return None, "none (detector boxes)"
    choice = getattr(args, "box_refiner", None)
    if choice == "depth":
        return None, "depth rule (perception/refine.py)"
    from activescrew.models import DEFAULT_BOX_REFINER

    path = Path(choice) if choice else DEFAULT_BOX_REFINER
    if not path.exists() and not path.with_name(path.name + ".safetensors").exists():
        if choice:
            raise SystemExit(f"--box-refiner {choice}: not found (train one with `activescrew train-refiner`)")
        return None, "depth rule (perception/refine.py; no shipped refiner)"
    from activescrew.detection.refiner import BoxRefiner

    try:
        return BoxRefiner.from_checkpoint(path), f"box refiner {path}"
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"--box-refiner: {exc}") from None


def load_detector(weights: str | None, conf: float, flip_tta: bool = True) -> tuple[Any, str]:
    """The detector and a label saying which one it is (``flip_tta``: also detect in the mirrored frame)."""
    from activescrew.models import DEFAULT_WEIGHTS

    path = Path(weights) if weights else DEFAULT_WEIGHTS
    if not path.exists() and not path.with_name(path.name + ".safetensors").exists():
        raise SystemExit(
            f"detector weights {path} not found. Train one with `activescrew train` and pass --weights, "
            "or, in simulation, use --truth-detector."
        )
    from activescrew.detection.detector import Detector

    try:
        detector = Detector.from_checkpoint(path, conf_threshold=conf, flip_tta=flip_tta)
    except (FileNotFoundError, ValueError) as exc:  # a folder, a file of another kind, a corrupt one
        raise SystemExit(f"--weights {path}: {exc}") from None
    return detector, f"YOLOX checkpoint {path}" + (" with flip test-time augmentation" if flip_tta else "")


def _sim_detector(args: argparse.Namespace, cell: Any) -> tuple[Any, str]:
    if args.truth_detector:
        from activescrew.active.truth import SimTruthDetector

        return SimTruthDetector(cell), "detector double reading the simulator's truth (not a network)"
    return load_detector(args.weights, args.conf, args.flip_tta)


def summarise(
    result: Any, truth: dict[str, Any] | None, detector_label: str, boxes_label: str | None = None
) -> dict[str, Any]:
    """The JSON block and the tables for the terminal and the report (``boxes_label``: what
    tightened the post-detection boxes)."""
    payload = result.to_json()
    if truth is not None:
        payload["truth"] = truth
    payload["detector"] = detector_label
    if boxes_label is not None:
        payload["post_detection_boxes"] = boxes_label
    its = [it for it in result.iterations if it.angle_error_deg is not None]
    perception = [it.timings_ms.get("perception", 0.0) for it in result.iterations]
    table = {
        "outcome": result.outcome,
        "detector": detector_label,
        **({"post-detection boxes": boxes_label} if boxes_label is not None else {}),
        "iterations": len(result.iterations),
        "angle error per iteration (loop estimate, deg)": ", ".join(f"{it.angle_error_deg:.2f}" for it in its),
        "perception per iteration (median ms, without the network)": fixed(
            float(np.median(perception)) if perception else None, 1
        ),
        "network forward per iteration (median ms)": fixed(
            float(np.median([it.timings_ms.get("detect", 0) for it in its])) if its else None, 1
        ),
        "simulated arm motion (s)": f"{sum(it.move_s for it in result.iterations):.2f}",
        "screws localised": len(result.screws),
    }
    if truth is not None:
        table["final angle error (truth, deg)"] = truth.get("final_angle_error_deg")
        table["target position error (truth, mm)"] = truth.get("target_position_error_mm")
        table["screws matched within 10 mm / median error (mm)"] = (
            f"{truth.get('matched')} / {truth.get('median_position_error_mm')}"
        )
    truth_rows = (truth or {}).get("screws", [])
    screw_rows = []
    for i, s in enumerate(result.screws):
        t = truth_rows[i] if i < len(truth_rows) else {}
        x, y, z = s.position_base_m * 1000
        screw_rows.append(
            [
                i,
                s.class_name,
                f"{s.score:.2f}",
                f"{x:.1f}, {y:.1f}, {z:.1f}",
                ", ".join(f"{v:.3f}" for v in s.axis_base),
                t.get("position_error_mm", ""),
                t.get("axis_error_deg", ""),
            ]
        )
    header = ["#", "class", "score", "position base (mm)", "axis base", "pos. error (mm)", "axis error (deg)"]
    return {"json": payload, "table": table, "screw_rows": screw_rows, "screw_header": header, "truth": truth}


def print_table(table: dict[str, Any]) -> None:
    width = max(len(k) for k in table)
    print(f"| {'':<{width}} | value |")
    print(f"|{'-' * (width + 2)}|-------|")
    for key, value in table.items():
        print(f"| {key:<{width}} | {value} |")


def _write_outputs(summary: dict[str, Any], result: Any, json_out: str | None, report: str | None, title: str) -> None:
    if json_out:
        write_text_atomically(json_out, json_text(summary["json"]))
        print(f"JSON: {json_out}")
    if report:
        from activescrew.active.report import write_report

        path = write_report(result, report, summary, title)
        print(f"report: {path}")


def _run_sim(args: argparse.Namespace, report: str | None, json_out: str | None, title: str) -> int:
    from activescrew.active.simulation import run_episode
    from activescrew.sim import SimCell

    with SimCell(args.seed) as cell:
        cell.camera = recorded(cell.camera, getattr(args, "record", None), cell.arm, cell)
        detector, label = _sim_detector(args, cell)
        refiner, boxes_label = load_box_refiner(args)
        episode = run_episode(
            cell, detector, args.seed, _loop_config(args), start=getattr(args, "start", "oblique"), box_refiner=refiner
        )
    summary = summarise(episode.result, episode.truth, label, boxes_label)
    print(f"simulated pack seed {args.seed}: {episode.result.message}")
    print_table(summary["table"])
    _write_outputs(summary, episode.result, json_out, report, title)
    return 0 if episode.result.post_detected else 1


def run_run(args: argparse.Namespace) -> int:
    check_cell_options(args)
    check_loop_options(args)
    check_output_paths(json_out=args.json_out, report=args.report)
    if args.sim:
        return _run_sim(args, args.report, args.json_out, f"Active screw detection, simulated pack {args.seed}")
    return _run_real(args)


def _run_real(args: argparse.Namespace) -> int:
    if not args.host or not args.camera:
        raise SystemExit("--robot ur needs --host ADDRESS and --camera realsense (there is no default robot address)")
    if args.truth_detector:
        raise SystemExit("--truth-detector exists only in simulation")
    from activescrew.active.loop import ActiveScrewDetector
    from activescrew.hardware.realsense import RealSenseCamera, RealSenseConfig

    limits = load_limits(args.limits)
    print(limits.describe())
    if not args.hand_eye:
        raise SystemExit("--hand-eye FILE is required on the real cell (run `activescrew calibrate hand-eye` first)")
    if args.bag and not Path(args.bag).is_file():
        raise SystemExit(f"--bag {args.bag}: no such file")
    if args.bag and args.serial:
        raise SystemExit("--serial: the --bag recording replaces the live camera, so there is no camera to pick")
    config = _loop_config(args)
    detector, label = load_detector(args.weights, args.conf, args.flip_tta)
    refiner, boxes_label = load_box_refiner(args)  # before connecting: a bad path fails with the arm untouched
    arm = make_arm(args.host, args.hand_eye, limits, args.tcp_offset_m)
    realsense = RealSenseCamera(RealSenseConfig(serial=args.serial, bag_path=Path(args.bag) if args.bag else None))
    camera = recorded(realsense, args.record, arm)
    with arm, camera:
        result = ActiveScrewDetector(detector, camera, arm, config, limits, box_refiner=refiner).run()
    summary = summarise(result, None, label, boxes_label)
    print(f"real cell: {result.message}")
    print_table(summary["table"])
    _write_outputs(summary, result, args.json_out, args.report, "Active screw detection, real cell")
    return 0 if result.post_detected else 1


def recorded(camera: Any, folder: str | None, arm: Any = None, cell: Any = None) -> Any:
    """``camera``, or with ``--record DIR`` the same camera writing every frame it returns into DIR
    (``hardware.recording.RecordingCamera``; the pose from ``arm`` where a frame carries none; with a
    simulated ``cell`` also its true boxes as LabelImg VOC); SystemExit naming a folder that is not new
    or empty."""
    if not folder:
        return camera
    from activescrew.hardware.recording import RecordingCamera, RecordingError

    labeller = None
    if cell is not None:
        from activescrew.sim.dataset import truth_labeller

        labeller = truth_labeller(cell)
    try:
        return RecordingCamera(camera, folder, arm, labeller)
    except RecordingError as exc:
        raise SystemExit(f"--record: {exc}") from None


def load_limits(path: str | None) -> Any:
    """The safety limits of --limits (the conservative defaults without it); SystemExit naming a bad file."""
    from activescrew.hardware.safety import SafetyLimits

    if not path:
        return SafetyLimits()
    try:
        return SafetyLimits.from_file(path)
    except ValueError as exc:
        raise SystemExit(f"--limits: {exc}") from None


def tcp_offset(tcp_offset_m: Sequence[float] | None) -> Any:
    """T_flange_tcp (4x4) of --tcp-offset-m X Y Z (m; None: the flange); SystemExit naming the option."""
    from activescrew.geometry.transforms import make_transform
    from activescrew.hardware.ur import check_tcp_offset

    offset = (0.0, 0.0, 0.0) if tcp_offset_m is None else tuple(float(v) for v in tcp_offset_m)
    try:
        return check_tcp_offset(make_transform(translation=offset))
    except ValueError as exc:
        raise SystemExit(f"--tcp-offset-m {' '.join(map(str, offset))}: {exc}") from None


def make_arm(host: str, hand_eye: str, limits: Any, tcp_offset_m: Sequence[float] | None = None) -> Any:
    """The UR adapter (not yet connected), its TCP at ``tcp_offset_m`` (m, flange frame; None: the
    flange); SystemExit naming a bad --host, --hand-eye file or --tcp-offset-m."""
    from activescrew.hardware.ur import URArm, URConfig

    T_flange_tcp = tcp_offset(tcp_offset_m)
    try:
        config = URConfig(host=host, hand_eye_file=Path(hand_eye), limits=limits, T_flange_tcp=T_flange_tcp)
    except ValueError as exc:
        raise SystemExit(f"--host: {exc}") from None
    try:
        return URArm(config)  # reads the hand-eye file
    except ValueError as exc:
        raise SystemExit(f"--hand-eye: {exc}") from None


def run_demo(args: argparse.Namespace) -> int:
    from activescrew.models import DEFAULT_WEIGHTS

    check_loop_options(args)
    check_output_paths(out=args.out)
    if not args.truth_detector and not args.weights and not DEFAULT_WEIGHTS.exists():
        print(f"note: no shipped model at {DEFAULT_WEIGHTS}; the demo uses the simulator-truth detector double")
        args.truth_detector = True
    args.start = "oblique"
    out = Path(args.out)
    return _run_sim(args, str(out), str(out / "result.json"), f"activescrew demo: simulated pack {args.seed}")


def _torch_threads() -> int | None:
    """torch's CPU thread count, if torch is already loaded (None: the run never used it)."""
    torch = sys.modules.get("torch")
    return int(torch.get_num_threads()) if torch is not None else None


def fixed(value: float | None, digits: int) -> str:
    """``value`` with ``digits`` decimals for the terminal, "n/a" for None."""
    return "n/a" if value is None else f"{value:.{digits}f}"


def run_experiment(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from activescrew.active.loop import as_detections, refined_detections
    from activescrew.active.simulation import coco_categories, coco_frame, coco_predictions, run_episode
    from activescrew.detection.evaluate import coco_map
    from activescrew.sim import SimCell

    if args.scenes < 1:
        raise SystemExit(f"--scenes must be at least 1, got {args.scenes}")
    check_loop_options(args)
    check_output_paths(json_out=args.json_out)
    if args.threads is not None:
        if args.threads < 1:
            raise SystemExit(f"--threads must be at least 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    config = _loop_config(args)
    refinement = config.refine_boxes
    refiner, refiner_label = load_box_refiner(args)
    scenes: list[dict[str, Any]] = []
    gt: dict[str, dict[str, Any]] = {
        k: {"images": [], "annotations": [], "categories": coco_categories()} for k in ("static", "active")
    }
    # mAP needs the low-score tail of the PR curve: a second pass over the same frames at --eval-conf
    # (COCO practice), scored with the detector's boxes and with the refined ones; the loop's
    # own detections, cut at --conf, are scored too, for comparison
    variants = ("as_detected", "refined") if refinement else ("as_detected",)
    preds: dict[tuple[str, str], list[dict[str, Any]]] = {(n, v): [] for n in ("static", "active") for v in variants}
    preds_loop: dict[str, list[dict[str, Any]]] = {"static": [], "active": []}
    scorer = None if args.truth_detector else load_detector(args.weights, args.eval_conf, args.flip_tta)[0]
    # the network is loaded once; the truth double belongs to each scene's cell
    network = None if args.truth_detector else load_detector(args.weights, args.conf, args.flip_tta)
    label = ""
    for i in tqdm(range(args.scenes), desc="active-vs-static", unit="scene", file=sys.stderr):
        seed = args.seed + i
        with SimCell(seed) as cell:
            detector, label = network or _sim_detector(args, cell)
            ep = run_episode(cell, detector, seed, config, start="oblique", box_refiner=refiner)
            k = cell.intrinsics
        scenes.append(
            {
                "seed": seed,
                "outcome": ep.result.outcome,
                "iterations": len(ep.result.iterations),
                **{key: ep.truth.get(key) for key in ("final_angle_error_deg", "target_position_error_mm", "matched")},
            }
        )
        start_frame = ep.result.iterations[0].frame if ep.result.iterations else None
        post, post_raw = ep.result.post_frame, ep.result.post_detections_as_detected
        # (the loop's own detections, the detector's boxes before any refinement, the frame)
        for name, truth, dets, raw, frame in (
            ("static", ep.start_truth, ep.start_detections, ep.start_detections, start_frame),
            ("active", ep.final_truth, ep.final_detections, post_raw, post),
        ):
            if not truth:
                continue
            image, annotations = coco_frame(i + 1, truth, k.width, k.height)
            gt[name]["images"].append(image)
            gt[name]["annotations"].extend(annotations)
            preds_loop[name].extend(coco_predictions(i + 1, dets))
            if frame is None:
                continue
            if scorer is not None:
                raw = as_detections(scorer.detect(frame.rgb))
            preds[name, "as_detected"].extend(coco_predictions(i + 1, raw))
            if refinement and raw is not None:
                refined = refined_detections(frame, raw, config.box_refinement, config.seed, refiner)
                preds[name, "refined"].extend(coco_predictions(i + 1, refined))
    out: dict[str, Any] = {
        "detector": label,
        "box_refinement": refinement,
        "box_refiner": refiner_label if refinement else None,
        "torch_threads": _torch_threads(),
        "scenes": scenes,
    }
    for name in ("static", "active"):
        for j, a in enumerate(gt[name]["annotations"]):
            a["id"] = j + 1
        scored = {v: coco_map(gt[name], preds[name, v]) for v in variants}
        at_loop = coco_map(gt[name], preds_loop[name])
        # the pipeline's own output: the plain detector at the start pose, refined boxes after the loop
        main = scored["refined" if name == "active" and refinement else "as_detected"]
        out[name] = {
            "mAP50": main["mAP50"], "mAP75": main["mAP75"], "mAP": main["mAP"],
            **{v: {"mAP50": m["mAP50"], "mAP75": m["mAP75"], "mAP": m["mAP"]} for v, m in scored.items()},
            "at_loop_conf": {"conf": args.conf, "mAP50": at_loop["mAP50"], "mAP75": at_loop["mAP75"]},
        }
    angles = [s["final_angle_error_deg"] for s in scenes if s["final_angle_error_deg"] is not None]
    positions = [s["target_position_error_mm"] for s in scenes if s["target_position_error_mm"] is not None]
    out["median_final_angle_error_deg"] = float(np.median(angles)) if angles else None
    out["median_target_position_error_mm"] = float(np.median(positions)) if positions else None
    out["median_iterations"] = float(np.median([s["iterations"] for s in scenes]))
    print(
        f"active vs static on {args.scenes} held-out packs (seeds {args.seed}..{args.seed + args.scenes - 1}), {label}"
    )
    if scorer is not None:
        print(f"mAP from detections at score >= {args.eval_conf}; the loop's own detections are cut at {args.conf}")
    if refinement:
        print(f"refined boxes: {refiner_label}")
    print("| method | boxes | mAP50 (%) | mAP75 (%) | loop's detections: mAP50 / mAP75 (%) |")
    print("|---|---|---|---|---|")
    for name, title in (("static", "Normal (start pose)"), ("active", "With self-calibration")):
        loop_row = out[name]["at_loop_conf"]
        for v in variants:
            row = out[name][v]
            print(
                f"| {title} | {v.replace('_', ' ')} | {100 * row['mAP50']:.2f} | {100 * row['mAP75']:.2f} "
                f"| {100 * loop_row['mAP50']:.2f} / {100 * loop_row['mAP75']:.2f} |"
            )
    print(
        f"median iterations {fixed(out['median_iterations'], 1)}, "
        f"median final angle error {fixed(out['median_final_angle_error_deg'], 3)} deg, "
        f"median target position error {fixed(out['median_target_position_error_mm'], 3)} mm"
    )
    if args.json_out:
        write_text_atomically(args.json_out, json_text(out))
        print(f"JSON: {args.json_out}")
    return 0
