"""3-D pictures (PNG) of the pack's surfaces: the mapped screws with their axes and the unscrewing path
(``draw_map``), or the planned viewpoints (``draw_plan``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from activescrew.mapping.plan import SurfacePatch


def _figure() -> tuple[Any, Any]:
    """A 3-D figure and its axes, matplotlib on its file-only backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(9, 7))
    return fig, fig.add_subplot(projection="3d")


def _draw_surfaces(ax: Any, patches: list[SurfacePatch] | None) -> list[np.ndarray]:
    """The tiles as grey polygons (mm); returns their corners."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if not patches:
        return []
    polys = [1000 * p.corners()[[0, 1, 3, 2]] for p in patches]
    ax.add_collection3d(Poly3DCollection(polys, facecolor=(0.7, 0.7, 0.72, 0.35), edgecolor=(0.4, 0.4, 0.4, 0.6)))
    return polys


def _save(fig: Any, ax: Any, out: Path, title: str, points_mm: np.ndarray | None, elev: float) -> Path:
    """Labels, equal axes around ``points_mm`` (grown by 50 mm), the legend, and the PNG."""
    import matplotlib.pyplot as plt

    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(title)
    if points_mm is not None and len(points_mm):
        lo, hi = points_mm.min(0) - 50, points_mm.max(0) + 50
        span = float((hi - lo).max())
        mid = (lo + hi) / 2
        ax.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
        ax.set_ylim(mid[1] - span / 2, mid[1] + span / 2)
        ax.set_zlim(max(mid[2] - span / 2, -50), mid[2] + span / 2)
    if ax.get_legend_handles_labels()[0]:  # an empty map has nothing to label
        ax.legend(loc="upper left", fontsize=8)
    ax.view_init(elev=elev, azim=-135)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def draw_map(
    path: str | Path,
    result: Any,
    patches: list[SurfacePatch] | None = None,
    title: str = "screw map",
    truth_positions_m: np.ndarray | None = None,
) -> Path:
    """Write the picture to ``path``: surfaces grey, screws by class (a square around those a later stage
    found), axes, path in visiting order (mm)."""
    fig, ax = _figure()
    _draw_surfaces(ax, patches)
    screws = result.screws
    colours = {"hex_screw": "tab:blue", "hex_nut": "tab:orange"}
    p = None
    if screws:
        p = 1000 * np.array([s.position_base_m for s in screws])
        a = np.array([s.axis_base for s in screws])
        for cls, colour in colours.items():
            sel = [i for i, s in enumerate(screws) if s.class_name == cls]
            if sel:
                ax.scatter(p[sel, 0], p[sel, 1], p[sel, 2], s=18, c=colour, label=cls, depthshade=False)
        ax.quiver(p[:, 0], p[:, 1], p[:, 2], a[:, 0], a[:, 1], a[:, 2], length=25, color="k", linewidth=0.6)
        later = [i for i, stage in enumerate(getattr(result, "stage_of_screw", [])) if stage > 1]
        if later:  # a map made in stages: the screws found once parts were off
            ax.scatter(p[later, 0], p[later, 1], p[later, 2], s=70, marker="s", facecolors="none",
                       edgecolors="k", label="found after parts came off", depthshade=False)
        route = p[result.order]
        ax.plot(
            route[:, 0], route[:, 1], route[:, 2], color="tab:red", linewidth=1.0, label="unscrewing order"
        )
        ax.scatter(*route[0], s=60, marker="*", c="tab:red")
    if truth_positions_m is not None and len(truth_positions_m):
        t = 1000 * np.asarray(truth_positions_m)
        ax.scatter(t[:, 0], t[:, 1], t[:, 2], s=30, facecolors="none", edgecolors="tab:green", label="truth")
    for phase, colour, label in (
        ("scan", "tab:gray", "scan views"),
        ("look_past", "tab:purple", "look-past views"),
        ("gap", "tab:olive", "pattern-gap views"),
        ("confirm", "tab:brown", "confirmation views"),
    ):
        views = [np.array(v["T_ref_camera"])[:3, 3] * 1000 for v in result.views
                 if v["phase"] == phase and "T_ref_camera" in v]  # an earlier map's views (--previous) have no pose
        if views:
            v = np.array(views)
            ax.scatter(v[:, 0], v[:, 1], v[:, 2], s=12, marker="^", c=colour, label=label)
    return _save(fig, ax, Path(path), title, p, elev=55)


def draw_plan(path: str | Path, plan: Any, patches: list[SurfacePatch] | None = None, title: str = "scan plan") -> Path:
    """Write a picture of ``plan`` (a ``ScanPlan``) to ``path``: surfaces grey, each viewpoint's camera
    (reference frame, mm) with its optical axis, numbered in visiting order, coloured by base position."""
    import matplotlib.pyplot as plt

    fig, ax = _figure()
    points = list(_draw_surfaces(ax, patches))
    colours = plt.get_cmap("tab10")
    for base in sorted({v.base_index for v in plan.viewpoints}):
        views = [(i, v) for i, v in enumerate(plan.viewpoints) if v.base_index == base]
        c = 1000 * np.array([v.T_ref_camera[:3, 3] for _, v in views])  # [V, 3] mm
        axis = np.array([v.T_ref_camera[:3, 2] for _, v in views])  # optical axes
        label = "viewpoints" if len(plan.base_positions) == 1 else f"viewpoints, base position {base}"
        ax.scatter(c[:, 0], c[:, 1], c[:, 2], s=16, marker="^", color=colours(base % 10), label=label)
        ax.quiver(c[:, 0], c[:, 1], c[:, 2], axis[:, 0], axis[:, 1], axis[:, 2], length=80,
                  color=colours(base % 10), linewidth=0.6)
        for (i, _), xyz in zip(views, c, strict=True):
            ax.text(*xyz, str(i), fontsize=6)
        points.append(c)
    unseen = f", {len(plan.uncovered)} tiles unseen" if plan.uncovered else ""
    pts = np.concatenate(points) if points else None
    return _save(fig, ax, Path(path), f"{title}: {len(plan.viewpoints)} viewpoints{unseen}", pts, elev=35)
