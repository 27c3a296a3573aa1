"""Box-loss study: the same short YOLOX-nano schedule with each box loss, several seeds; COCO mAP50/mAP75.

    .venv/bin/activescrew sim dataset --out data/sim-study --images 240 --seed 500 --views top
    .venv/bin/python benchmarks/loss_study.py --data data/sim-study --val-data data/sim-val-top \
        [--losses logpolar-log,logpolar-linear,iou,ciou] [--seeds 0,1] [--epochs 12] [--img-size 320]
    # or one process per seed, side by side, then one table:
    .venv/bin/python benchmarks/loss_study.py ... --seeds 0 --json runs/ls0.json &
    .venv/bin/python benchmarks/loss_study.py ... --seeds 1 --json runs/ls1.json; wait
    .venv/bin/python benchmarks/loss_study.py --table-from runs/ls0.json runs/ls1.json

A loss is ``KIND`` or ``logpolar-RADIAL``. Every run starts from random weights with the same seed
per column (same split, augmentation and initialisation), so the rows differ only in the box loss.
The table gives the final epoch's mAP50/mAP75 on ``--val-data`` per seed and their mean; it decides
the default ``radial`` of the LogPolar IoU loss. Short schedules on a CPU are noisy: compare the
spread across seeds before reading a difference into the means.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any


def parse_loss(text: str) -> tuple[str, str]:
    """``"logpolar-linear"`` -> ("logpolar", "linear"); ``"ciou"`` -> ("ciou", "log")."""
    kind, _, radial = text.partition("-")
    if kind == "logpolar":
        if radial not in ("log", "linear"):
            raise ValueError(f"--losses: {text!r}: logpolar needs -log or -linear")
        return kind, radial
    if radial:
        raise ValueError(f"--losses: {text!r}: only logpolar takes a radial suffix")
    if kind not in ("iou", "giou", "diou", "ciou"):
        raise ValueError(f"--losses: unknown box loss {text!r}")
    return kind, "log"


def run_one(args: argparse.Namespace, loss: str, seed: int) -> dict[str, Any]:
    from activescrew.detection.engine.config import AugmentConfig, TrainConfig
    from activescrew.detection.engine.trainer import train

    kind, radial = parse_loss(loss)
    out = Path(args.out) / f"{loss}-s{seed}"
    cfg = TrainConfig(
        data=args.data, val_data=args.val_data, model="yolox-nano", out=str(out), epochs=args.epochs,
        batch_size=args.batch, img_size=args.img_size, warmup_epochs=1, no_aug_epochs=max(1, args.epochs // 4),
        eval_interval=args.epochs, box_loss=kind, radial=radial, seed=seed, threads=args.threads,
        augment=AugmentConfig(mosaic_scale=(0.5, 1.5), enable_mixup=False, mixup_prob=0.0),
    )
    t0 = time.perf_counter()
    metrics = train(cfg, progress=False)
    return {"loss": loss, "seed": seed, "mAP50": float(metrics["mAP50"]), "mAP75": float(metrics["mAP75"]),
            "mAP": float(metrics["mAP"]), "wall_s": round(time.perf_counter() - t0, 1)}


def table(rows: list[dict[str, Any]], seeds: list[int], losses: list[str]) -> str:
    head = "| box loss | " + " | ".join(f"seed {s} mAP50 / mAP75" for s in seeds) + " | mean mAP50 | mean mAP75 |"
    lines = [head, "|---|" + "---:|" * (len(seeds) + 2)]
    for loss in losses:
        mine = {r["seed"]: r for r in rows if r["loss"] == loss}
        cells = [f"{100 * mine[s]['mAP50']:.2f} / {100 * mine[s]['mAP75']:.2f}" if s in mine else "-" for s in seeds]
        m50 = statistics.mean(r["mAP50"] for r in mine.values()) if mine else float("nan")
        m75 = statistics.mean(r["mAP75"] for r in mine.values()) if mine else float("nan")
        lines.append(f"| {loss} | " + " | ".join(cells) + f" | {100 * m50:.2f} | {100 * m75:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", help="training folder")
    parser.add_argument("--val-data", help="held-out folder the mAP is measured on")
    parser.add_argument("--table-from", nargs="+", metavar="JSON",
                        help="print the table of earlier --json outputs (e.g. one per seed, run in parallel)")
    parser.add_argument("--losses", default="logpolar-log,logpolar-linear", help="comma-separated box losses")
    parser.add_argument("--seeds", default="0,1", help="comma-separated seeds (0,1)")
    parser.add_argument("--epochs", type=int, default=12, help="epochs per run (12)")
    parser.add_argument("--img-size", type=int, default=320, help="network input, px (320)")
    parser.add_argument("--batch", type=int, default=16, help="batch size (16)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads per run (1)")
    parser.add_argument("--out", default="runs/loss-study", help="run folders go here")
    parser.add_argument("--json", dest="json_out", help="write the rows here")
    args = parser.parse_args(argv)
    if args.table_from:
        rows = []
        for f in args.table_from:
            try:
                loaded = json.loads(Path(f).read_text())
            except (OSError, ValueError) as exc:
                parser.error(f"--table-from {f}: {exc}")
            if not isinstance(loaded, list) or not all(
                isinstance(r, dict) and {"loss", "seed", "mAP50", "mAP75"} <= r.keys() for r in loaded
            ):
                parser.error(f"--table-from {f}: not a --json output of this script (a list of rows)")
            rows.extend(loaded)
        seen_losses = list(dict.fromkeys(r["loss"] for r in rows))
        print(table(rows, sorted({r["seed"] for r in rows}), seen_losses))
        return 0
    if not args.data or not args.val_data:
        parser.error("--data and --val-data are required (or --table-from)")
    losses = [s.strip() for s in args.losses.split(",") if s.strip()]
    if not losses:
        parser.error("--losses: no box loss given")
    for loss in losses:
        try:
            parse_loss(loss)
        except ValueError as exc:
            parser.error(str(exc))
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--seeds: comma-separated integers expected, got {args.seeds!r}")
    if not seeds:
        parser.error("--seeds: no seed given")
    for flag, value in (("--epochs", args.epochs), ("--batch", args.batch), ("--threads", args.threads)):
        if value < 1:
            parser.error(f"{flag} must be >= 1, got {value}")
    if args.img_size < 32 or args.img_size % 32:
        parser.error(f"--img-size must be a positive multiple of 32, got {args.img_size}")
    for flag, folder in (("--data", args.data), ("--val-data", args.val_data)):
        if not Path(folder).is_dir():
            parser.error(f"{flag} {folder}: no such folder")
    rows = []
    for seed in seeds:
        for loss in losses:
            row = run_one(args, loss, seed)
            rows.append(row)
            print(f"{loss} seed {seed}: mAP50 {row['mAP50']:.4f} mAP75 {row['mAP75']:.4f} ({row['wall_s']} s)",
                  file=sys.stderr)
            if args.json_out:
                Path(args.json_out).write_text(json.dumps(rows, indent=2) + "\n")
    print(f"{args.epochs} epochs of YOLOX-nano at {args.img_size} px on {args.data}, mAP on {args.val_data}")
    print(table(rows, seeds, losses))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
