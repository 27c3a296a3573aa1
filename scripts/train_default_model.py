"""Train the shipped default detector (YOLOX-nano on simulated top views); see src/activescrew/models/MODEL_CARD.md.

    .venv/bin/activescrew sim dataset --out data/sim-top --images 800 --seed 100 --views top
    .venv/bin/activescrew sim dataset --out data/sim-val-top --images 80 --seed 9000 --views top
    .venv/bin/python scripts/train_default_model.py                         # 24 epochs
    .venv/bin/python scripts/train_default_model.py --resume --epochs 36    # the shipped model: 36

The recipe is the paper's (§3.2.2) through `activescrew train`, with the official YOLOX-nano
augmentation (Mosaic scale 0.5-1.5, no MixUp) instead of the large models' (scale 0.1-2.0, MixUp):
the screws in 640x480 views are 8-30 px, and a mosaic tile at scale 0.1 shrinks them below one
stride. Input 480 px keeps them about 0.75x their native size.
"""

from __future__ import annotations

import argparse

from activescrew.detection.engine.config import AugmentConfig, TrainConfig
from activescrew.detection.engine.trainer import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--epochs", type=int, default=24)
    parser.add_argument("--out", default="runs/nano-sim-top")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    args = parser.parse_args()
    cfg = TrainConfig(
        data="data/sim-top",
        val_data="data/sim-val-top",
        model="yolox-nano",
        out=args.out,
        epochs=args.epochs,
        batch_size=16,
        img_size=480,
        warmup_epochs=1,
        no_aug_epochs=4,
        eval_interval=4,
        threads=args.threads,
        augment=AugmentConfig(mosaic_scale=(0.5, 1.5), enable_mixup=False, mixup_prob=0.0),
    )
    train(cfg, resume=args.out if args.resume else None)


if __name__ == "__main__":
    main()
