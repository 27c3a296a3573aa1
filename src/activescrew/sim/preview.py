"""Preview montages of simulated views, for people (docs, sanity checks)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from activescrew.sim.cell import SimCell
from activescrew.sim.config import RenderConfig, SimConfig


def write_montage(out: str | Path, seed: int = 0, tiles: int = 6, tile_width: int = 320,
                  boxes: bool = False, config: SimConfig | None = None) -> Path:
    """Render ``tiles`` views (alternating top and oblique, two packs) into a JPEG-quality PNG grid."""
    if tiles < 1:
        raise ValueError(f"--tiles must be >= 1, got {tiles}")
    if tile_width < 1:
        raise ValueError(f"--tile-width must be >= 1 px, got {tile_width}")
    rng = np.random.default_rng([seed, 21])
    if config is None:
        config = SimConfig(render=RenderConfig(shadows=True))
    imgs = []
    cell = None
    for i in range(tiles):
        if i % max(1, tiles // 2) == 0:
            if cell is not None:
                cell.close()
            cell = SimCell(int(rng.integers(0, 2**31 - 1)), config)
        assert cell is not None
        cell.reset_view("top" if i % 2 == 0 else "oblique", rng)
        cell.randomize_lighting(rng)
        frame = cell.capture()
        img = frame.rgb.copy()
        if boxes:
            for t in cell.ground_truth():
                if t.box_xyxy is None:
                    continue
                x1, y1, x2, y2 = (int(v) for v in t.box_xyxy)
                seen = t.visible_fraction >= cell.config.visible_fraction_threshold
                colour = (40, 220, 40) if seen else (230, 40, 40)
                cv2.rectangle(img, (x1, y1), (x2 - 1, y2 - 1), colour, 1)
        h = int(round(img.shape[0] * tile_width / img.shape[1]))
        imgs.append(cv2.resize(img, (tile_width, h), interpolation=cv2.INTER_AREA))
    if cell is not None:
        cell.close()
    cols = 3 if tiles >= 3 else tiles
    rows = -(-tiles // cols)
    blank = np.zeros_like(imgs[0])
    grid = [np.hstack([imgs[r * cols + c] if r * cols + c < len(imgs) else blank for c in range(cols)])
            for r in range(rows)]
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    # reduce to 64 levels per channel: indistinguishable here and much smaller PNGs for the docs
    mont = (np.vstack(grid) // 4 * 4).astype(np.uint8)
    cv2.imwrite(str(path), cv2.cvtColor(mont, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return path
