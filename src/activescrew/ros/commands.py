"""``activescrew ros``: start the ``activescrew`` ROS 2 node (needs the ``ros`` extra)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def configure_ros(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--weights",
        default=None,
        help="detector checkpoint (.safetensors/.json stem or .onnx); default: the model shipped with the package",
    )
    parser.add_argument(
        "--params",
        default=None,
        metavar="FILE",
        help="ROS 2 parameters YAML (activescrew: ros__parameters: {...}); see docs/ros.md for the names",
    )
    parser.add_argument(
        "--conf-threshold", type=float, default=0.25, help="minimum detection score (default 0.25)"
    )
    parser.add_argument(
        "--flip-tta", action=argparse.BooleanOptionalAction, default=False,
        help="also detect in the mirrored image, one NMS over both (about twice the network time; "
             "off by default, as for `activescrew map`)",
    )
    parser.add_argument(
        "--box-refiner", nargs="?", const="shipped", default=None, metavar="PATH",
        help="tighten each box on its RGB-D crop before localising (off by default); without PATH the "
             "shipped refiner, which was trained on simulated views (check it on your frames)",
    )


def run_ros(args: argparse.Namespace) -> int:
    from activescrew.models import DEFAULT_WEIGHTS

    weights = Path(args.weights) if args.weights else DEFAULT_WEIGHTS
    if args.weights is None and not DEFAULT_WEIGHTS.exists():
        print(f"error: no --weights given and the shipped model {DEFAULT_WEIGHTS} is missing", file=sys.stderr)
        return 2
    ros_args: list[str] = []
    if args.params is not None:
        params = Path(args.params)
        if not params.is_file():
            print(f"error: --params {params}: no such file", file=sys.stderr)
            return 2
        ros_args = ["--ros-args", "--params-file", str(params)]
    from activescrew.ros.node import ros_environment_defaults

    ros_environment_defaults()
    try:
        import rclpy  # noqa: F401
    except ImportError as exc:
        print(
            f"error: rclpy is not importable ({exc}); install the ROS 2 wheels: pip install 'activescrew[ros]'",
            file=sys.stderr,
        )
        return 2
    from activescrew.detection.detector import Detector
    from activescrew.ros.node import spin

    try:
        detector = Detector.from_checkpoint(weights, conf_threshold=args.conf_threshold, flip_tta=args.flip_tta)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: --weights {weights}: {exc}", file=sys.stderr)
        return 2
    refiner = None
    if args.box_refiner is not None:
        from activescrew.detection.refiner import BoxRefiner
        from activescrew.models import DEFAULT_BOX_REFINER

        path = DEFAULT_BOX_REFINER if args.box_refiner == "shipped" else Path(args.box_refiner)
        try:
            refiner = BoxRefiner.from_checkpoint(path)
        except (FileNotFoundError, ValueError) as exc:
            print(f"error: --box-refiner {path}: {exc}", file=sys.stderr)
            return 2
    return spin(detector, ros_args, refiner)
