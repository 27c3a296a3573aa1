"""D435-like sensor models applied to clean renders: stereo depth noise with holes, colour noise and blur."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from activescrew.sim.config import ColourConfig, DepthNoiseConfig


class GaussianBank:
    """Standard normal samples drawn once, read per frame from a random offset.

    numpy's normal generator costs about 20 ms per 640x480x3 frame on a slow 2-core machine; slicing
    a seeded bank at a random offset costs well under 1 ms and keeps the frames reproducible.
    """

    def __init__(self, seed: int | list[int], size: int = 1 << 21) -> None:
        self._data = np.random.default_rng(seed).standard_normal(size, dtype=np.float32)

    def draw(self, shape: tuple[int, ...], rng: np.random.Generator) -> NDArray[np.float32]:
        n = int(np.prod(shape))
        if n > self._data.size:
            return rng.standard_normal(shape, dtype=np.float32)
        start = int(rng.integers(0, self._data.size - n + 1))
        sign = np.float32(1.0 if rng.random() < 0.5 else -1.0)
        return (self._data[start : start + n] * sign).reshape(shape)


def _normal(shape: tuple[int, ...], rng: np.random.Generator, bank: GaussianBank | None) -> NDArray[np.float32]:
    return bank.draw(shape, rng) if bank is not None else rng.standard_normal(shape, dtype=np.float32)


def occlusion_edges(depth_m: NDArray[np.float32], jump_m: float) -> NDArray[np.bool_]:
    """Pixels on the far side of a depth jump larger than ``jump_m`` to a 4-neighbour (m)."""
    d = depth_m.astype(np.float32)
    far = np.zeros(d.shape, dtype=bool)
    dx = d[:, 1:] - d[:, :-1]
    far[:, 1:] |= dx > jump_m  # right pixel is farther
    far[:, :-1] |= dx < -jump_m
    dy = d[1:, :] - d[:-1, :]
    far[1:, :] |= dy > jump_m
    far[:-1, :] |= dy < -jump_m
    return far


def apply_depth_noise(
    depth_true_m: NDArray[np.float32],
    luma: NDArray[np.uint8] | NDArray[np.float32],
    metal: NDArray[np.bool_],
    cfg: DepthNoiseConfig,
    rng: np.random.Generator,
    bank: GaussianBank | None = None,
) -> NDArray[np.float32]:
    """Measured depth (m, 0 = invalid) from noiseless depth along the optical axis (m).

    ``luma`` is the rendered brightness (0..255) and ``metal`` marks pixels on metallic materials,
    which lose depth where they show a highlight. The true depth of background pixels must be 0.
    """
    if depth_true_m.ndim != 2 or depth_true_m.size == 0:
        raise ValueError(f"apply_depth_noise: depth must be a non-empty HxW array, got shape {depth_true_m.shape}")
    if np.shape(luma) != depth_true_m.shape or np.shape(metal) != depth_true_m.shape:
        raise ValueError(f"apply_depth_noise: luma {np.shape(luma)} and metal {np.shape(metal)} must have the "
                         f"depth's shape {depth_true_m.shape}")
    z = depth_true_m.astype(np.float32)
    valid = (z >= cfg.min_range_m) & (z <= cfg.max_range_m)
    if cfg.enabled:
        sigma = np.float32(cfg.subpixel / (cfg.focal_px * cfg.baseline_m)) * z * z
        noisy = z + _normal(z.shape, rng, bank) * sigma
        # one uniform draw per pixel serves every hole mechanism: each still fires with its own probability
        u = rng.random(z.shape, dtype=np.float32)
        holes = u < cfg.random_drop_prob
        holes |= occlusion_edges(depth_true_m, cfg.discontinuity_m) & (u < cfg.discontinuity_drop_prob)
        # the matcher fails on textureless dark and specular areas in blobs, not in single pixels
        h, w = z.shape
        coarse = rng.random((max(2, h // 6), max(2, w // 6)), dtype=np.float32)
        blob = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)
        holes |= (luma < cfg.dark_luma) & (blob < cfg.dark_drop_prob)
        holes |= metal & (luma > cfg.specular_luma) & (blob < cfg.specular_drop_prob)
        valid &= ~holes
    else:
        noisy = z
    unit = np.float32(cfg.depth_unit_m)
    quantised = np.round(noisy / unit) * unit
    quantised[~valid | (quantised <= 0)] = 0.0
    return quantised.astype(np.float32, copy=False)


def apply_colour_model(rgb: NDArray[np.uint8], cfg: ColourConfig, rng: np.random.Generator,
                       bank: GaussianBank | None = None) -> NDArray[np.uint8]:
    """Exposure gain, slight blur and sensor noise on a clean HxWx3 uint8 render."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0 or rgb.dtype != np.uint8:
        raise ValueError(f"apply_colour_model: image must be a non-empty HxWx3 uint8 array, got {rgb.dtype} "
                         f"{rgb.shape}")
    if not cfg.enabled:
        return rgb
    gain = float(rng.uniform(*cfg.exposure_range))
    sigma = float(rng.uniform(*cfg.blur_sigma_px))
    img = cv2.convertScaleAbs(rgb, alpha=gain)  # saturating uint8 gain
    if sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    levels = np.arange(256, dtype=np.float32)
    std_lut = cfg.read_noise + cfg.shot_noise * np.sqrt(levels)  # added as stds: ColourConfig
    noise = _normal(img.shape, rng, bank) * std_lut[np.asarray(img, dtype=np.uint8)]
    noise += img
    np.clip(noise, 0, 255, out=noise)
    return np.rint(noise).astype(np.uint8)
