"""`activescrew geometry-demo`: the perception core on a synthetic D435 view of a screw on a tilted plate."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def configure_geometry_demo(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tilt-deg", type=float, default=30.0, help="plate tilt from the optical axis (default 30)")
    parser.add_argument("--distance-m", type=float, default=0.40, help="camera-to-screw distance (default 0.40)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    parser.add_argument("--out", default="runs/geometry-demo", help="figure folder (default runs/geometry-demo)")


def synthetic_screw_view(tilt_deg: float, distance_m: float, seed: int):  # type: ignore[no-untyped-def]
    """A grey plate tilted about the camera's x axis with an 8 mm-high bright hex head at the centre."""
    import cv2

    from activescrew.geometry.camera import Intrinsics, deproject, project
    from activescrew.geometry.transforms import rotation_from_rotvec

    rng = np.random.default_rng(seed)
    k = Intrinsics.d435()
    normal = rotation_from_rotvec([np.radians(tilt_deg), 0, 0]) @ np.array([0.0, 0.0, -1.0])
    centre = np.array([0.0, 0.0, distance_m])
    u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
    rays = deproject(u, v, 1.0, k)
    depth = (normal @ centre) / (rays @ normal)
    rgb = np.full((k.height, k.width, 3), (88, 96, 104), np.uint8)
    # hex head of an M8 screw (13 mm across flats) standing 5.3 mm proud
    e1 = np.cross(normal, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    corners = [centre + 0.0075 * (np.cos(a) * e1 + np.sin(a) * e2) for a in np.arange(6) * np.pi / 3 + 0.2]
    hexagon = np.round(project(np.array(corners), k)).astype(np.int32)
    head = np.zeros((k.height, k.width), np.uint8)
    cv2.fillConvexPoly(head, hexagon, 1)
    rgb[head > 0] = (200, 200, 190)
    depth_head = ((normal @ centre) + 0.0053) / (rays @ normal)
    depth = np.where(head > 0, depth_head, depth)
    depth = depth + rng.normal(0, depth**2 * 0.08 / (430 * 0.05))
    depth = np.round(depth * 1000) / 1000
    rgb = np.clip(rgb + rng.normal(0, 3, rgb.shape), 0, 255).astype(np.uint8)
    x1, y1 = hexagon.min(axis=0)
    x2, y2 = hexagon.max(axis=0) + 1
    return rgb, depth.astype(np.float32), k, (float(x1), float(y1), float(x2), float(y2)), normal


def run_geometry_demo(args: argparse.Namespace) -> int:
    import cv2

    from activescrew.geometry.camera import depth_to_points
    from activescrew.geometry.plane import fit_plane_ransac
    from activescrew.geometry.transforms import angle_between
    from activescrew.perception.segment import segment_screw

    rgb, depth, k, box, normal = synthetic_screw_view(args.tilt_deg, args.distance_m, args.seed)
    t0 = time.perf_counter()
    seg = segment_screw(rgb, box, margin=10)
    points = depth_to_points(depth, k, mask=seg.background_mask)
    fit = fit_plane_ransac(points, seed=args.seed)
    elapsed_ms = 1000 * (time.perf_counter() - t0)
    error_deg = np.degrees(angle_between(fit.normal, normal))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    x0, y0, x1, y1 = seg.crop_xyxy
    crop = rgb[y0:y1, x0:x1].copy()
    overlay = crop.copy()
    overlay[seg.screw_mask[y0:y1, x0:x1]] = (255, 80, 60)
    overlay[seg.background_mask[y0:y1, x0:x1]] = (60, 160, 255)
    panel = np.hstack([crop, (0.5 * crop + 0.5 * overlay).astype(np.uint8)])
    panel = cv2.resize(panel, None, fx=6, fy=6, interpolation=cv2.INTER_NEAREST)
    figure = out / "split.png"
    cv2.imwrite(str(figure), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))

    print("Synthetic D435 view: M8 hex head on a plate, background split + RANSAC plane fit")
    print(f"| {'quantity':<28} | {'value':>24} |")
    print(f"|{'-' * 30}|{'-' * 26}|")
    rows = [
        ("plate tilt / distance", f"{args.tilt_deg:.1f} deg / {args.distance_m:.2f} m"),
        ("box (x1, y1, x2, y2) px", ", ".join(f"{b:.0f}" for b in box)),
        ("background points", f"{len(points)}"),
        ("RANSAC iterations / inliers", f"{fit.iterations} / {int(fit.inliers.sum())}"),
        ("true normal (camera)", np.array2string(normal, precision=4)),
        ("fitted normal (camera)", np.array2string(fit.normal, precision=4)),
        ("normal error", f"{error_deg:.3f} deg"),
        ("plane RMS", f"{fit.rms_m * 1000:.2f} mm"),
        ("split + fit time", f"{elapsed_ms:.1f} ms"),
    ]
    for name, value in rows:
        print(f"| {name:<28} | {value:>24} |")
    print(f"figure: {figure}")
    return 0
