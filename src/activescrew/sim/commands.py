"""``activescrew sim``: synthetic datasets and preview montages from the simulated cell."""

from __future__ import annotations

import argparse
from pathlib import Path


def configure_sim(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", metavar="ACTION")
    ds = sub.add_parser("dataset", help="render a labelled dataset (PNG, 16-bit depth, COCO, VOC, cameras.json)")
    ds.add_argument("--out", required=True, type=Path, help="output directory")
    ds.add_argument("--images", type=int, default=100, help="number of images (default 100)")
    ds.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ds.add_argument("--views", choices=["top", "oblique", "mixed"], default="mixed",
                    help="top = aligned views (the paper's bias), oblique = --oblique-deg off the normal, "
                         "mixed = both (default)")
    ds.add_argument("--oblique-deg", type=float, nargs=2, default=(25.0, 65.0), metavar=("LOW", "HIGH"),
                    help="range oblique views are drawn from, deg off the screw's normal (default 25 65)")
    ds.add_argument("--top-fraction", type=float, default=0.5,
                    help="share of top views with --views mixed (default 0.5)")
    ds.add_argument("--img-size", default="640x480", help="WIDTHxHEIGHT, 4:3 or 16:9 (default 640x480)")
    ds.add_argument("--images-per-pack", type=int, default=25, help="images before a new pack (default 25)")
    ds.add_argument("--crowd-below", type=float, default=0.3,
                    help="visible fraction under which a screw is crowd/difficult (default 0.3)")
    ds.add_argument("--no-shadows", action="store_true", help="render without shadows (faster)")
    pv = sub.add_parser("preview", help="write a montage PNG of sample views with ground-truth boxes")
    pv.add_argument("--out", required=True, type=Path, help="output PNG")
    pv.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    pv.add_argument("--tiles", type=int, default=6, help="number of views (default 6)")
    pv.add_argument("--tile-width", type=int, default=320, help="width of one tile, px (default 320)")
    pv.add_argument("--boxes", action="store_true", help="draw ground-truth boxes")


def run_sim(args: argparse.Namespace) -> int:
    if args.sim_command == "dataset":
        from tqdm import tqdm

        from activescrew.sim.dataset import DatasetConfig, with_size, write_dataset

        try:
            cfg = with_size(
                DatasetConfig(images=args.images, seed=args.seed, views=args.views,
                              images_per_pack=args.images_per_pack,
                              oblique_deg=(args.oblique_deg[0], args.oblique_deg[1]), top_fraction=args.top_fraction,
                              visible_fraction_threshold=args.crowd_below, shadows=not args.no_shadows),
                args.img_size,
            )
        except ValueError as exc:
            raise SystemExit(f"activescrew sim dataset: {exc}") from None
        try:
            with tqdm(total=cfg.images, unit="img", desc="sim dataset") as bar:
                summary = write_dataset(args.out, cfg, progress=bar.update)
        except FileExistsError as exc:
            raise SystemExit(f"activescrew sim dataset: --out {exc}") from None
        print(f"wrote {summary['images']} images, {summary['annotations']} boxes "
              f"({summary['crowd']} crowd) to {summary['out']}")
        return 0
    if args.sim_command == "preview":
        from activescrew.sim.preview import write_montage

        try:
            path = write_montage(args.out, seed=args.seed, tiles=args.tiles, tile_width=args.tile_width,
                                 boxes=args.boxes)
        except ValueError as exc:
            raise SystemExit(f"activescrew sim preview: {exc}") from None
        print(f"wrote {path}")
        return 0
    print("usage: activescrew sim {dataset,preview} ... (see --help)")
    return 2
