"""Plane-fit accuracy and speed on D435-like depth patches.

Compares activescrew's fit_plane_ransac with Open3D's segment_plane at the same threshold, the
oracle (TLS on the true plane points only) and the Cramér-Rao floor of the inverse-depth model.

    .venv/bin/python benchmarks/plane_fit.py [--trials 20] [--seed 0] [--json OUT]

Generator (per trial): pinhole 615 px at 640x480; a plane at distance z tilted by `tilt` about a
random in-plane axis, seen through a square window; axial noise sigma_z = z^2 * 0.08 / (430 * 0.050) m;
1 mm quantisation; 2-8 % holes; outliers = a raised disk 3-8 mm proud of the plane near the window
centre (like a screw head and washer) plus depth spikes (a fifth of the outlier budget).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from activescrew.geometry.camera import Intrinsics, deproject
from activescrew.geometry.plane import fit_plane_ransac, fit_plane_tls
from activescrew.geometry.transforms import angle_between, rotation_from_rotvec

SUBPIXEL = 0.08
BASELINE_M = 0.050
FOCAL_DEPTH_PX = 430.0
QUANT_M = 0.001
K_NOISE = SUBPIXEL / (FOCAL_DEPTH_PX * BASELINE_M)  # sigma_z = K_NOISE * z^2


@dataclass
class Patch:
    points: np.ndarray  # [N, 3] camera frame, m
    normal: np.ndarray  # [3] true normal, toward the camera
    plane_mask: np.ndarray  # [N] True for points on the plane (not disk, not spike)


def make_patch(rng: np.random.Generator, z: float, window: int, outlier_frac: float, tilt_deg: float) -> Patch:
    k = Intrinsics.d435()
    u0 = rng.uniform(k.cx - 100, k.cx + 100 - window)
    v0 = rng.uniform(k.cy - 80, k.cy + 80 - window)
    u, v = np.meshgrid(np.arange(window) + round(u0), np.arange(window) + round(v0))
    rays = deproject(u, v, 1.0, k).reshape(-1, 3)
    axis_angle = rng.uniform(0, 2 * np.pi)
    tilt_axis = np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
    normal = rotation_from_rotvec(tilt_axis * np.radians(tilt_deg)) @ np.array([0.0, 0.0, -1.0])
    centre_ray = rays.mean(axis=0)
    anchor = centre_ray / centre_ray[2] * z
    d = normal @ anchor
    z_true = d / (rays @ normal)
    pts_true = rays * z_true[:, None]
    offset = np.zeros(len(rays))
    spike = np.zeros(len(rays), bool)
    if outlier_frac > 0:
        disk_frac = outlier_frac * 0.8
        # disk centred near the window centre with the area fraction asked for
        extent = np.ptp(pts_true[:, :2], axis=0).prod()
        radius = np.sqrt(disk_frac * extent / np.pi)
        centre = anchor + rng.normal(0, 0.1 * radius, 3)
        in_plane = pts_true - centre
        in_plane -= np.outer(in_plane @ normal, normal)
        disk = np.linalg.norm(in_plane, axis=1) < radius
        offset[disk] = rng.uniform(0.003, 0.008)
        spike = (rng.random(len(rays)) < outlier_frac * 0.2) & ~disk
    # raise along the normal: where the ray hits the plane moved toward the camera by offset
    z_obs = (d + offset) / (rays @ normal)
    z_obs[spike] *= rng.uniform(0.7, 1.3, spike.sum())
    z_obs = z_obs + rng.normal(0, K_NOISE * z_obs**2)
    z_obs = np.round(z_obs / QUANT_M) * QUANT_M
    holes = rng.random(len(rays)) < rng.uniform(0.02, 0.08)
    keep = ~holes & (z_obs > 0)
    pts = rays[keep] * z_obs[keep, None]
    plane_mask = (offset == 0)[keep] & ~spike[keep]
    return Patch(pts, normal, plane_mask)


def cramer_rao_median_deg(points: np.ndarray, rng: np.random.Generator, samples: int = 4000) -> float:
    """Median normal error of an efficient estimator under the inverse-depth noise model."""
    z = points[:, 2]
    design = np.column_stack([points[:, 0] / z, points[:, 1] / z, np.ones(len(z))])
    var_w = K_NOISE**2 + QUANT_M**2 / (12 * z**4)
    fisher = (design / var_w[:, None]).T @ design
    cov = np.linalg.inv(fisher)
    coeffs = np.linalg.lstsq(design, 1 / z, rcond=None)[0]
    g = np.linalg.norm(coeffs)
    n = coeffs / g
    J = (np.eye(3) - np.outer(n, n)) / g
    cov_n = J @ cov @ J.T
    draws = rng.multivariate_normal(np.zeros(3), cov_n, size=samples, method="eigh")
    return float(np.degrees(np.median(np.linalg.norm(draws, axis=1))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=20, help="patches per cell (20)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the patches and fits (0)")
    parser.add_argument("--threshold", type=float, default=0.001, help="inlier threshold, m (0.001)")
    parser.add_argument("--json", help="write the per-cell results here")
    args = parser.parse_args()
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    if not args.threshold > 0:
        parser.error(f"--threshold must be > 0 (metres), got {args.threshold}")

    o3d: Any
    try:
        import open3d as o3d
    except ImportError:  # the bench extra is not installed
        o3d = None

    rng = np.random.default_rng(args.seed)
    zs, windows, outliers, tilts = (0.25, 0.40, 0.60), (30, 80), (0.0, 0.2, 0.4), (0, 15, 30, 45)
    methods = ["ours", "ours_unrefined", "open3d", "oracle", "cramer_rao"]
    rows = []
    pooled: dict[str, list[float]] = {m: [] for m in methods}
    times: dict[str, list[float]] = {"ours": [], "ours_unrefined": [], "open3d": []}
    fit_windows: list[int] = []  # the window of each timed fit
    fit_points: list[int] = []  # ...and its number of points
    for z, window, out, tilt in itertools.product(zs, windows, outliers, tilts):
        errs: dict[str, list[float]] = {m: [] for m in methods}
        for _ in range(args.trials):
            patch = make_patch(rng, z, window, out, tilt)
            n_true = patch.normal
            seed = int(rng.integers(1 << 31))
            fit_windows.append(window)
            fit_points.append(len(patch.points))
            t0 = time.perf_counter()
            fit = fit_plane_ransac(patch.points, threshold=args.threshold, seed=seed)
            times["ours"].append(time.perf_counter() - t0)
            errs["ours"].append(np.degrees(angle_between(fit.normal, n_true)))
            t0 = time.perf_counter()
            raw = fit_plane_ransac(patch.points, threshold=args.threshold, seed=seed, refine=False)
            times["ours_unrefined"].append(time.perf_counter() - t0)
            errs["ours_unrefined"].append(np.degrees(angle_between(raw.normal, n_true)))
            if o3d is not None:
                cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(patch.points))
                t0 = time.perf_counter()
                model, _ = cloud.segment_plane(
                    distance_threshold=args.threshold, ransac_n=3, num_iterations=1000, probability=0.99
                )
                times["open3d"].append(time.perf_counter() - t0)
                n_o3d = np.asarray(model[:3])
                errs["open3d"].append(np.degrees(min(angle_between(n_o3d, n_true), angle_between(-n_o3d, n_true))))
            oracle = fit_plane_tls(patch.points[patch.plane_mask])
            errs["oracle"].append(np.degrees(angle_between(oracle.normal, n_true)))
            errs["cramer_rao"].append(cramer_rao_median_deg(patch.points[patch.plane_mask], rng, 500))
        row = {"z_m": z, "window_px": window, "outliers": out, "tilt_deg": tilt}
        for m in methods:
            if errs[m]:
                row[f"{m}_median_deg"] = float(np.median(errs[m]))
                row[f"{m}_p95_deg"] = float(np.percentile(errs[m], 95))
                pooled[m].extend(errs[m])
        rows.append(row)

    print(f"## Plane fit: {args.trials} patches per cell, threshold {args.threshold * 1000:g} mm\n")
    print("| z (m) | window (px) | outliers | ours median / p95 (deg) | open3d median / p95 | oracle median "
          "/ p95 | CRB median | ours / oracle |")
    print("|---|---|---|---|---|---|---|---|")
    for z, window, out in itertools.product(zs, windows, outliers):
        cell = [r for r in rows if r["z_m"] == z and r["window_px"] == window and r["outliers"] == out]

        def agg(m: str, cell=cell) -> str:
            if f"{m}_median_deg" not in cell[0]:
                return "n/a"
            med = np.median([r[f"{m}_median_deg"] for r in cell])
            p95 = np.median([r[f"{m}_p95_deg"] for r in cell])
            return f"{med:.3f} / {p95:.3f}"

        ratio = max(r["ours_median_deg"] / r["oracle_median_deg"] for r in cell)
        crb = np.median([r["cramer_rao_median_deg"] for r in cell])
        print(f"| {z:.2f} | {window} | {out:.0%} | {agg('ours')} | {agg('open3d')} | {agg('oracle')} | "
              f"{crb:.3f} | {ratio:.2f} (worst tilt) |")
    print()
    worst = max(rows, key=lambda r: r["ours_median_deg"] / r["oracle_median_deg"])
    print("| pooled over all cells | median (deg) | p95 (deg) | median ms per fit |")
    print("|---|---|---|---|")
    for m in methods:
        if pooled[m]:
            ms = f"{1000 * np.median(times[m]):.2f}" if m in times and times[m] else "-"
            print(f"| {m} | {np.median(pooled[m]):.3f} | {np.percentile(pooled[m], 95):.3f} | {ms} |")
    print()
    print("| window (px) | points per fit (median) | " + " | ".join(f"{m} median ms" for m in times) + " |")
    print("|---|---|" + "---|" * len(times))
    by_window = np.array(fit_windows)
    for window in windows:
        sel = by_window == window
        cells = [f"{1000 * np.median(np.array(t)[sel]):.2f}" if t else "-" for t in times.values()]
        print(f"| {window} | {int(np.median(np.array(fit_points)[sel]))} | " + " | ".join(cells) + " |")
    print()
    print(f"worst cell ours/oracle median ratio: {worst['ours_median_deg'] / worst['oracle_median_deg']:.2f} "
          f"(z {worst['z_m']}, window {worst['window_px']}, outliers {worst['outliers']}, tilt {worst['tilt_deg']})")
    # None: not measured (open3d is not installed)
    targets: dict[str, bool | None] = {
        "pooled median <= oracle": bool(np.median(pooled["ours"]) <= np.median(pooled["oracle"])),
        "no cell median > 2x oracle": bool(
            all(r["ours_median_deg"] <= 2 * r["oracle_median_deg"] for r in rows)
        ),
        "median ms <= open3d": bool(np.median(times["ours"]) <= np.median(times["open3d"])) if times["open3d"]
        else None,
    }
    for name, ok in targets.items():
        print(f"target {name}: {'n/a (open3d not installed)' if ok is None else 'met' if ok else 'MISSED'}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"cells": rows, "targets": targets}, fh, indent=1)


if __name__ == "__main__":
    main()
