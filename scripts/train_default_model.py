"""Train the shipped default detector (YOLOX-nano on simulated views); see src/activescrew/models/MODEL_CARD.md.

Stage 1, 480 px from random weights on top views (the paper's top-view bias):

    .venv/bin/activescrew sim dataset --out data/sim-top --images 800 --seed 100 --views top
    .venv/bin/activescrew sim dataset --out data/sim-val-top --images 80 --seed 9000 --views top
    .venv/bin/python scripts/train_default_model.py                         # 24 epochs
    .venv/bin/python scripts/train_default_model.py --resume --epochs 36    # 36 epochs

Stage 2, fine-tuned at 640 px from stage 1, on top views or on mixed views (the paper's view-bias
comparison: only the training views differ):

    .venv/bin/activescrew sim dataset --out data/sim-mixed --images 800 --seed 100 --views mixed
    .venv/bin/python scripts/train_default_model.py --stage ft640 --views top      # runs/ft640-top
    .venv/bin/python scripts/train_default_model.py --stage ft640 --views mixed    # runs/ft640-mixed

Stage 3 (tried, not shipped), stage 2 on mixed views continued for 10 epochs: 4 more with
augmentation under a 48-epoch schedule, then 6 without augmentation at the final learning rate:

    cp -r runs/ft640-mixed runs/ft640-mixed-48
    .venv/bin/python scripts/train_default_model.py --stage ft640 --views mixed --out runs/ft640-mixed-48 \
        --resume --epochs 48 --stop-after-epoch 28
    .venv/bin/python scripts/train_default_model.py --stage ft640 --views mixed --out runs/ft640-mixed-48 \
        --resume --epochs 34

Stage 4 (shipped until stage 7, kept as src/activescrew/models/yolox_nano_sim_stage4), stage 2's best
fine-tuned for 6 more epochs (3 with augmentation, 3 without) on 2 000 new mixed views:

    .venv/bin/activescrew sim dataset --out data/sim-mixed-2k --images 2000 --seed 300 --views mixed
    .venv/bin/python scripts/train_default_model.py --stage ft640 --views mixed --data data/sim-mixed-2k \
        --init runs/ft640-mixed/best --out runs/ft640-mixed2k --epochs 6 --no-aug-epochs 3 --threads 2

Stage 5 (tried, not shipped), stage 4 fine-tuned the same way on 2 400 new views with steeper side
views (30 % top, the rest 30-68 deg off the normal):

    .venv/bin/activescrew sim dataset --out data/sim-steep-2400 --images 2400 --seed 500 --views mixed \
        --top-fraction 0.3 --oblique-deg 30 68
    .venv/bin/python scripts/train_default_model.py --stage ft640 --views mixed --data data/sim-steep-2400 \
        --init runs/ft640-mixed2k/best --out runs/ft640-steep --epochs 6 --no-aug-epochs 3 --threads 2

Stage 6 (tried, not shipped), stage 4 fine-tuned the same way on the recordings of 30 simulated
maps, the views the mapper itself takes (`map --sim --record` labels them; recording commands in the
model card), validated on the recording of another pack:

    .venv/bin/python scripts/train_default_model.py --stage ft640 --views mixed \
        --data data/maprec/truth_200?? data/maprec/net_201?? --val-data data/maprec/net_21100 \
        --init src/activescrew/models/yolox_nano_sim_stage4 --out runs/ft640-maprec --epochs 6 --no-aug-epochs 3 \
        --threads 2

Stage 7 (shipped before stage 8, kept as src/activescrew/models/yolox_nano_sim_stage7), stage 6 with
1 000 new mixed views beside the recordings:

    .venv/bin/activescrew sim dataset --out data/sim-mixed-1k --images 1000 --seed 600 --views mixed
    .venv/bin/python scripts/train_default_model.py --stage ft640 --views mixed \
        --data data/sim-mixed-1k data/maprec/truth_200?? data/maprec/net_201?? --val-data data/maprec/net_21100 \
        --init src/activescrew/models/yolox_nano_sim_stage4 --out runs/ft640-maprec-mixed --epochs 6 --no-aug-epochs 3 \
        --threads 2

Stage 8 (the shipped checkpoint: see the model card), stage 7 fine-tuned the same way on data neither had
seen: 30 more map recordings (15 with the truth double, 15 with stage 7; recording commands in the model
card) and 1 000 new mixed views, validated on stage 7's recording of pack 21100:

    .venv/bin/activescrew sim dataset --out data/sim-mixed-1k-800 --images 1000 --seed 800 --views mixed
    .venv/bin/python scripts/train_default_model.py --stage ft640 --views mixed \
        --data data/sim-mixed-1k-800 data/maprec/truth_203?? data/maprec/s7_202?? --val-data data/maprec/s7_21100 \
        --init src/activescrew/models/yolox_nano_sim_stage7 --out runs/ft640-stage8 --epochs 6 --no-aug-epochs 3 \
        --threads 2

The recipe is the paper's (§3.2.2) through `activescrew train`, with the official YOLOX-nano
augmentation (Mosaic scale 0.5-1.5, no MixUp) instead of the large models' (scale 0.1-2.0, MixUp):
the screws in 640x480 views are 8-30 px, and a mosaic tile at scale 0.1 shrinks them below one
stride. Stage 1's 480 px keeps them at 0.75x their native size; stage 2's 640 px is the camera's
width, so they keep their size, which matters for mAP75 (a 1-2 px edge error already drops IoU
below 0.75).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from activescrew.detection.data.common import AnnotationError
from activescrew.detection.engine.config import AugmentConfig, TrainConfig
from activescrew.detection.engine.trainer import train

DATA = {"top": "data/sim-top", "mixed": "data/sim-mixed"}
VAL_DATA = "data/sim-val-top"
STAGE1_BEST = "runs/nano-sim-top/best"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--stage", choices=["base", "ft640"], default="base",
                        help="base: 480 px from random weights; ft640: fine-tune at 640 px from --init")
    parser.add_argument("--views", choices=sorted(DATA), default="top", help="training views (stage ft640)")
    parser.add_argument("--init", help=f"checkpoint stage ft640 starts from (default: stage 1's best, epoch 36: "
                                       f"{STAGE1_BEST})")
    parser.add_argument("--data", nargs="+", help="training folder(s) (default: data/sim-top or data/sim-mixed, by "
                                                  "--views)")
    parser.add_argument("--val-data", nargs="+", default=[VAL_DATA],
                        help="validation folder(s), joined, for the best checkpoint (data/sim-val-top)")
    parser.add_argument("--epochs", type=int, default=24, help="total epochs of the run (24; with --resume: the new "
                                                               "total)")
    parser.add_argument("--no-aug-epochs", type=int, help="final epochs without augmentation (default 4 base, 6 ft640)")
    parser.add_argument("--out", help="run folder (default runs/nano-sim-top or runs/ft640-VIEWS)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--stop-after-epoch", type=int, help="end this session after that epoch (resumable)")
    args = parser.parse_args()
    base = args.stage == "base"
    if base and args.views != "top":
        parser.error("stage base trains on top views; use --stage ft640 for --views mixed")
    if base and args.init:
        parser.error("--init is for --stage ft640; stage base starts from random weights")
    if args.epochs < 1:
        parser.error(f"--epochs must be >= 1, got {args.epochs}")
    if args.no_aug_epochs is not None and not 0 <= args.no_aug_epochs <= args.epochs:
        parser.error(f"--no-aug-epochs must be in 0..--epochs ({args.epochs}), got {args.no_aug_epochs}")
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if args.stop_after_epoch is not None and not 1 <= args.stop_after_epoch <= args.epochs:
        parser.error(f"--stop-after-epoch must be in 1..--epochs ({args.epochs}), got {args.stop_after_epoch}")
    out = args.out or ("runs/nano-sim-top" if base else f"runs/ft640-{args.views}")
    data = tuple(args.data) if args.data else (DATA[args.views],)
    val_data = tuple(args.val_data)
    hint = " (make it with the `activescrew sim dataset` command in this file's docstring)"
    checks = (("training", data, not args.data), ("validation", val_data, val_data == (VAL_DATA,)))
    for what, folders, defaulted in checks:
        for folder in folders:
            if not Path(folder).is_dir():
                parser.error(f"{what} folder {folder} not found{hint if defaulted else ''}")
    init = None if base else (args.init or STAGE1_BEST)
    if args.resume and not (Path(out) / "config.json").is_file():
        parser.error(f"--resume: {out} is not a run folder (no config.json); --out names the run")
    cfg = TrainConfig(
        data=data,  # TrainConfig keeps one folder as a string
        val_data=val_data,
        model="yolox-nano",
        weights=init,
        out=out,
        epochs=args.epochs,
        batch_size=16,
        img_size=480 if base else 640,
        multiscale_range=5 if base else 3,
        warmup_epochs=1,
        no_aug_epochs=args.no_aug_epochs if args.no_aug_epochs is not None else (4 if base else 6),
        eval_interval=4 if base else 3,
        threads=args.threads,
        augment=AugmentConfig(mosaic_scale=(0.5, 1.5), enable_mixup=False, mixup_prob=0.0),
    )
    try:
        train(cfg, resume=out if args.resume else None, stop_after_epoch=args.stop_after_epoch)
    except (AnnotationError, FileNotFoundError) as exc:  # a missing checkpoint, a bad annotation: no traceback
        print(f"train_default_model.py: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
