"""Training plots as PNG (matplotlib, Agg backend): the loss curve (paper Fig. 19) and PR curves."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _smooth(values: Sequence[float], weight: float = 0.6) -> list[float]:
    """Exponential smoothing (TensorBoard-style) for the "smooth" curves of Fig. 19.

    A NaN or infinite value (a diverged epoch) is a gap in the smooth curve too; it does not enter the
    running mean, which would otherwise stay NaN/inf for every later epoch.
    """
    out: list[float] = []
    last: float | None = None
    for v in values:
        if not math.isfinite(v):
            out.append(math.nan)
            continue
        last = v if last is None else weight * last + (1 - weight) * v
        out.append(last)
    return out


def plot_loss_curve(history: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Train and validation total loss per epoch, raw and smoothed, like the paper's Fig. 19."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [int(r["epoch"]) for r in history]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for key, label, colour in (("train_total_loss", "train loss", "tab:red"), ("val_loss", "val loss", "tab:orange")):
        pts = [(e, float(r[key])) for e, r in zip(epochs, history, strict=True) if r.get(key) is not None]
        if not pts:
            continue
        xs, ys = zip(*pts, strict=True)
        ax.plot(xs, ys, color=colour, linewidth=1.5, label=label)
        if len(ys) >= 10:  # smoothing a few sparse evaluation points only adds lag
            ax.plot(xs, _smooth(ys), color=colour, linestyle="--", linewidth=1.5, label=f"smooth {label}")
    ax.set_xlabel("Epoch")
    ax.set_ylabel("Loss")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_pr_curves(curves: dict[str, dict[str, list[float]]], path: str | Path) -> Path:
    """Precision-recall curve per class at IoU 0.50 (solid) and 0.75 (dashed), from ``coco_map``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5), dpi=120)
    for k, (name, c) in enumerate(curves.items()):
        colour = f"C{k}"
        r = np.asarray(c["recall"])
        ap50, ap75 = float(np.mean(c["precision50"])), float(np.mean(c["precision75"]))
        ax.plot(r, c["precision50"], color=colour, label=f"{name} IoU 0.50 (AP {100 * ap50:.1f})")
        ax.plot(r, c["precision75"], color=colour, linestyle="--", label=f"{name} IoU 0.75 (AP {100 * ap75:.1f})")
    ax.set_xlabel("Recall")
    ax.set_ylabel("Precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out
