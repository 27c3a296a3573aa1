"""Simulated cell benchmark: frame rate with ground truth, dataset throughput, realism checks.

    python benchmarks/sim_render.py [--frames 30] [--dataset-images 20]

Prints Markdown tables. Targets (issue 3): >= 20 RGB-D frames/s with ground truth at 640x480;
depth residual std within 20% of the D435 model at 0.3 and 0.5 m; segmentation boxes within 1 px of
the projected geometry of unoccluded screws.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from activescrew.geometry.transforms import invert, make_transform  # noqa: E402
from activescrew.sim import ColourConfig, DepthNoiseConfig, RenderConfig, SimCell, SimConfig  # noqa: E402
from activescrew.sim.dataset import DatasetConfig, write_dataset  # noqa: E402

DOWN = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])


def fps(width: int, height: int, shadows: bool, frames: int) -> tuple[float, float]:
    """Frames per wall-clock second and per CPU second (all threads of this process)."""
    cell = SimCell(1, SimConfig(width=width, height=height, render=RenderConfig(shadows=shadows)))
    rng = np.random.default_rng(0)
    poses = []
    for i in range(5):
        poses.append(cell.reset_view("top" if i % 2 else "oblique", rng))
    cell.capture()  # GL context creation is not part of the frame rate
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(frames):
        cell.teleport_camera(poses[i % len(poses)], check_collisions=False)
        cell.capture()
        cell.ground_truth()
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    cell.close()
    return frames / dt, frames / dc


def dataset_rate(images: int, shadows: bool) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_dataset(tmp, DatasetConfig(images=images, seed=0, views="mixed", shadows=shadows, images_per_pack=10))
        return images / (time.perf_counter() - t0)


def depth_residual(z_m: float) -> tuple[float, float]:
    """Measured and modelled residual std (m) on the table seen 15 deg off its normal at range z_m."""
    noise = DepthNoiseConfig()
    cfg = SimConfig(with_pack=False, depth_noise=noise, colour=ColourConfig(enabled=False))
    tilt = math.radians(15.0)
    R = DOWN @ np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    with SimCell(0, cfg) as cell:
        cell.teleport_camera(make_transform(R, np.array([0.62, 0.0, 0.0]) - R[:, 2] * z_m))
        frame = cell.capture()
        truth = cell.noiseless_depth()
    ok = (frame.depth_m > 0) & (truth > 0)
    residual = frame.depth_m[ok].astype(np.float64) - truth[ok]
    sigma = noise.sigma_m(truth[ok].astype(np.float64))
    model = math.sqrt(float(np.mean(np.square(sigma))) + noise.depth_unit_m**2 / 12)
    return float(np.std(residual)), model


def box_errors(views: int) -> np.ndarray:
    """|segmentation box - projected-geometry box| (px) per edge, unoccluded untruncated screws."""
    errs = []
    rng = np.random.default_rng(5)
    for seed in (2, 3):
        with SimCell(seed) as cell:
            intr = cell.intrinsics
            for i in range(views):
                cell.reset_view("top" if i % 2 else "oblique", rng)
                cell.capture(noiseless=True)
                T_cb = invert(cell.T_base_camera)
                for t in cell.ground_truth():
                    if t.box_xyxy is None or t.visible_fraction < 0.95:
                        continue
                    pts = np.concatenate(cell.spec(t.screw_id).convex_parts_base) @ T_cb[:3, :3].T + T_cb[:3, 3]
                    u = intr.fx * pts[:, 0] / pts[:, 2] + intr.cx + 0.5
                    v = intr.fy * pts[:, 1] / pts[:, 2] + intr.cy + 0.5
                    proj = np.array([u.min(), v.min(), u.max(), v.max()])
                    if proj[0] < 1 or proj[1] < 1 or proj[2] > intr.width - 1 or proj[3] > intr.height - 1:
                        continue
                    errs.append(np.abs(np.asarray(t.box_xyxy) - proj))
    return np.array(errs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30, help="timed frames per resolution and shadow setting (30)")
    ap.add_argument("--dataset-images", type=int, default=20, help="images per timed dataset (20)")
    args = ap.parse_args()
    if args.frames < 1:
        ap.error(f"--frames must be >= 1, got {args.frames}")
    if args.dataset_images < 1:
        ap.error(f"--dataset-images must be >= 1, got {args.dataset_images}")
    print(f"machine: {os.cpu_count()} CPU cores, MUJOCO_GL={os.environ.get('MUJOCO_GL')}, "
          f"load average {os.getloadavg()[0]:.1f}\n")
    print("| frame | shadows | RGB-D + GT frames/s | frames per CPU-second |")
    print("|---|---|---|---|")
    for w, h in ((640, 480), (1280, 720)):
        for shadows in (False, True):
            wall, cpu = fps(w, h, shadows, args.frames)
            print(f"| {w}x{h} | {'on' if shadows else 'off'} | {wall:.1f} | {cpu:.1f} |")
    print("\n| dataset (640x480, mixed views, PNG + depth + COCO + VOC) | images/s |")
    print("|---|---|")
    for shadows in (True, False):
        rate = dataset_rate(args.dataset_images, shadows)
        print(f"| shadows {'on' if shadows else 'off'} | {rate:.1f} |")
    print("\n| realism check | measured | model / target | ratio | pass |")
    print("|---|---|---|---|---|")
    for z in (0.3, 0.5):
        std, model = depth_residual(z)
        ratio = std / model
        print(f"| depth residual std at {z} m | {std * 1000:.3f} mm | {model * 1000:.3f} mm | {ratio:.2f} |"
              f" {'yes' if abs(ratio - 1) <= 0.2 else 'NO'} |")
    errs = box_errors(6)
    if errs.size:
        within = float(np.mean(np.all(errs <= 1.0, axis=1)))
        print(f"| seg box vs projected geometry ({len(errs)} screws) | max {errs.max():.2f} px, "
              f"mean {errs.mean():.2f} px | <= 1 px | {within:.0%} within | {'yes' if errs.max() <= 1.0 else 'NO'} |")


if __name__ == "__main__":
    main()
