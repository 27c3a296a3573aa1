"""HTML report of one loop run: every stage as an image, a convergence plot, and the numbers."""

from __future__ import annotations

import html
import json
import os
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from activescrew.active.records import IterationRecord, LoopResult
from activescrew.geometry.camera import project

_COLOURS = {"hex_screw": (40, 220, 90), "hex_nut": (255, 170, 30)}


def _save(path: Path, rgb: NDArray[np.uint8]) -> str:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path.name


def draw_detections(
    rgb: NDArray[np.uint8], record: IterationRecord, labels: list[str] | None = None
) -> NDArray[np.uint8]:
    """Boxes on the frame; the target b_min in red, with its fitted normal drawn from the top centre."""
    out = rgb.copy()
    det = record.detections
    for i, box in enumerate(det.boxes_xyxy):
        x1, y1, x2, y2 = (int(round(float(v))) for v in box)
        colour = (230, 40, 40) if i == record.target_index else _COLOURS.get(det.class_names[i], (200, 200, 200))
        cv2.rectangle(out, (x1, y1), (x2 - 1, y2 - 1), colour, 2 if i == record.target_index else 1)
        text = labels[i] if labels else f"{det.class_names[i]} {det.scores[i]:.2f}"
        cv2.putText(out, text, (x1, max(y1 - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.38, colour, 1, cv2.LINE_AA)
    if record.plane is not None and record.target_position_base_m is not None and record.normal_camera is not None:
        k = record.frame.intrinsics
        T_camera_base = np.linalg.inv(record.T_base_camera)
        top = T_camera_base[:3, :3] @ record.target_position_base_m + T_camera_base[:3, 3]
        tip = top + 0.04 * record.normal_camera
        if top[2] > 0 and tip[2] > 0:
            a, b = project(np.stack([top, tip]), k)
            cv2.arrowedLine(out, tuple(int(v) for v in a), tuple(int(v) for v in b), (255, 60, 200), 2, tipLength=0.25)
    return out


def post_detection_labels(result: LoopResult) -> list[str]:
    """One label per post-detection box: class, score and base-frame position (mm), or "(no 3-D)"."""
    detections = result.post_detections
    if detections is None:
        return []
    by_box = {tuple(np.round(s.box_xyxy, 2)): s for s in result.screws}
    labels = []
    for i, box in enumerate(detections.boxes_xyxy):
        s = by_box.get(tuple(np.round(np.asarray(box, float), 2)))
        if s is None:
            labels.append(f"{detections.class_names[i]} (no 3-D)")
        else:
            x, y, z = s.position_base_m * 1000
            labels.append(f"{s.class_name} {s.score:.2f} ({x:.0f},{y:.0f},{z:.0f}) mm")
    return labels


def _crop_stages(record: IterationRecord, scale: int = 6) -> dict[str, NDArray[np.uint8]]:
    seg = record.segmentation
    assert seg is not None
    x0, y0, x1, y1 = seg.crop_xyxy
    crop = record.frame.rgb[y0:y1, x0:x1]

    def big(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
        return np.asarray(cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST), np.uint8)

    otsu = np.repeat((seg.otsu_mask[y0:y1, x0:x1] * 255).astype(np.uint8)[..., None], 3, axis=2)
    hull = np.repeat((seg.screw_mask[y0:y1, x0:x1] * 255).astype(np.uint8)[..., None], 3, axis=2)
    points = crop.copy() // 2
    if record.plane is not None and record.background_points_camera is not None:
        k = record.frame.intrinsics
        uv = np.round(project(record.background_points_camera, k)).astype(int) - [x0, y0]
        inl = record.plane.inliers
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < x1 - x0) & (uv[:, 1] >= 0) & (uv[:, 1] < y1 - y0)
        points[uv[ok & inl, 1], uv[ok & inl, 0]] = (60, 200, 255)
        points[uv[ok & ~inl, 1], uv[ok & ~inl, 0]] = (255, 60, 60)
    return {"crop": big(crop), "otsu": big(otsu), "hull": big(hull), "points": big(points)}


def _plane_plot(record: IterationRecord, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = record.background_points_camera
    plane = record.plane
    assert pts is not None and plane is not None
    fig = plt.figure(figsize=(5, 4), dpi=100)
    ax = fig.add_subplot(projection="3d")
    p = pts[:: max(1, len(pts) // 1500)] * 1000
    inl = plane.inliers[:: max(1, len(pts) // 1500)]
    ax.scatter(p[inl, 0], p[inl, 1], p[inl, 2], s=2, c="tab:blue", label="inliers")
    ax.scatter(p[~inl, 0], p[~inl, 1], p[~inl, 2], s=2, c="tab:red", label="outliers")
    c = plane.point * 1000
    n = plane.normal * 15
    ax.quiver(c[0], c[1], c[2], n[0], n[1], n[2], color="magenta", linewidth=2, label="normal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"background plane: {int(plane.inliers.sum())} inliers, rms {plane.rms_m * 1000:.2f} mm", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path.name


def _convergence_plot(result: LoopResult, path: Path, truth: dict[str, Any] | None) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    its = [it for it in result.iterations if it.angle_error_deg is not None]
    fig, ax = plt.subplots(1, 2, figsize=(8, 3), dpi=100)
    ax[0].semilogy(
        [it.index for it in its], [max(it.angle_error_deg or 0, 1e-3) for it in its], "o-", label="loop estimate"
    )
    ax[0].axhline(1.0, color="grey", ls="--", label="tolerance 1 deg")
    if truth and truth.get("final_angle_error_deg") is not None:
        ax[0].plot([its[-1].index], [max(truth["final_angle_error_deg"], 1e-3)], "r*", ms=10, label="truth (final)")
    ax[0].set_xlabel("iteration")
    ax[0].set_ylabel("angle error (deg)")
    ax[0].legend(fontsize=7)
    ax[1].plot([it.index for it in its], [it.centre_error_px for it in its], "o-")
    ax[1].set_xlabel("iteration")
    ax[1].set_ylabel("target off-centre (px)")
    from matplotlib.ticker import MaxNLocator

    for a in ax:
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path.name


def write_report(
    result: LoopResult, out_dir: str | Path, summary: dict[str, Any], title: str = "Active screw detection"
) -> Path:
    """Write ``report.html`` and its images into out_dir; returns the HTML path.

    Everything is drawn in a temporary folder first and then moved in, ``report.html`` last: a
    report that fails halfway leaves an earlier one in out_dir as it was."""
    final = Path(out_dir)
    final.mkdir(parents=True, exist_ok=True)
    out = Path(tempfile.mkdtemp(prefix=".report-", dir=final))
    try:
        _write_report(result, out, summary, title)
        for file in sorted(out.iterdir(), key=lambda f: f.name == "report.html"):
            os.replace(file, final / file.name)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return final / "report.html"


def _write_report(result: LoopResult, out: Path, summary: dict[str, Any], title: str) -> None:
    truth = summary.get("truth")
    sections: list[str] = []

    def img(name: str, caption: str, width: int | None = None) -> str:
        w = f' width="{width}"' if width else ""
        return f'<figure><img src="{html.escape(name)}"{w}><figcaption>{html.escape(caption)}</figcaption></figure>'

    if result.iterations:
        first = result.iterations[0]
        parts = [
            img(
                _save(out / "pre_detection.png", draw_detections(first.frame.rgb, first)),
                f"1. pre-detection: {len(first.detections)} boxes; b_min (nearest the arm) in red",
                640,
            )
        ]
        if first.segmentation is not None:
            stages = _crop_stages(first)
            captions = {
                "crop": f"2. relaxed crop ({first.margin_px} px margin)",
                "otsu": f"3. Otsu threshold {first.segmentation.otsu_threshold:.0f} "
                f"({'bright' if first.segmentation.screw_is_bright else 'dark'} screw)",
                "hull": "4. convex hull: screw part (white)",
                "points": "5. background depth points: inliers blue, outliers red",
            }
            parts += [img(_save(out / f"stage_{k}.png", v), captions[k]) for k, v in stages.items()]
        if first.plane is not None:
            parts.append(img(_plane_plot(first, out / "plane.png"), "6. fitted plane and normal (camera frame)"))
        sections.append("<h2>First iteration, stage by stage</h2><div class=row>" + "".join(parts) + "</div>")
        views = []
        for it in result.iterations:
            name = _save(out / f"view_{it.index}.png", draw_detections(it.frame.rgb, it))
            angle = "n/a" if it.angle_error_deg is None else f"{it.angle_error_deg:.2f} deg"
            caption = f"iteration {it.index}: angle error {angle}"
            if it.alignment_fraction is not None and it.alignment_fraction < 1.0:
                caption += f"; aligned pose out of reach, then turned {100 * it.alignment_fraction:.0f} % of the way"
            views.append(img(name, caption, 420))
        sections.append("<h2>7. Views during alignment</h2><div class=row>" + "".join(views) + "</div>")
        sections.append("<h2>Convergence</h2>" + img(_convergence_plot(result, out / "convergence.png", truth), ""))
    if result.post_frame is not None and result.iterations:
        # the post-detection boxes as localised (refined with the depth when the loop did so)
        post = result.post_detections if result.post_detections is not None else result.iterations[-1].detections
        last = replace(result.iterations[-1], detections=post)
        image = draw_detections(result.post_frame.rgb, last, post_detection_labels(result))
        name = _save(out / "post_detection.png", image)
        sections.append("<h2>8. Post-detection with 3-D positions (base frame)</h2>" + img(name, "", 960))
    rows = "".join(
        f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>"
        for k, v in summary.get("table", {}).items()
    )
    screw_rows = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>"
        for row in summary.get("screw_rows", [])
    )
    header = "".join(f"<th>{html.escape(str(h))}</th>" for h in summary.get("screw_header", []))
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:20px;max-width:1400px}} .row{{display:flex;flex-wrap:wrap;gap:12px}}
figure{{margin:0}} figcaption{{font-size:12px;color:#444}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 8px;font-size:13px}}</style></head><body>
<h1>{html.escape(title)}</h1>
<p><b>Outcome: {html.escape(result.outcome)}</b> — {html.escape(result.message)}</p>
<table>{rows}</table>
{"".join(sections)}
<h2>Localised screws</h2><table><tr>{header}</tr>{screw_rows}</table>
<h2>Raw JSON</h2><pre style="font-size:11px">{html.escape(json.dumps(summary.get("json", {}), indent=1)[:20000])}</pre>
</body></html>"""
    (out / "report.html").write_text(page)
