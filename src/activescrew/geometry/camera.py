"""Pinhole camera model in the OpenCV optical frame (+x right, +y down, +z forward).

Pixel convention (see CONVENTIONS.md): the centre of pixel (column i, row j) is at (u, v) = (i, j).
Boxes use continuous edge coordinates; :func:`box_point_to_pixel` converts between the two.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# Intel RealSense D435 colour sensor (OV2740, 69.4 x 42.5 deg): fx at 1920x1080 is about 1380 px.
# At 640x480 (a 4:3 crop of the 1280x720 mode scaled by 1/2) this gives about 615 px.
_D435_FX_AT_1280 = 922.5


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, no distortion (the D435 colour stream reports none)."""

    fx: float  # focal length along u, px
    fy: float  # focal length along v, px
    cx: float  # principal point u, px (pixel-centre convention)
    cy: float  # principal point v, px
    width: int  # image width, px
    height: int  # image height, px

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"Intrinsics.{name} must be a positive finite number, got {value!r}")
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"Intrinsics.{name} must be finite, got {getattr(self, name)!r}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value <= 0:
                raise ValueError(f"Intrinsics.{name} must be a positive integer, got {value!r}")

    @classmethod
    def d435(cls, width: int = 640, height: int = 480) -> Intrinsics:
        """Nominal D435 colour-stream intrinsics for 640x480 (fx = 615 px) or 1280x720 (fx = 922.5 px)."""
        if (width, height) == (640, 480):
            f = _D435_FX_AT_1280 * 640 / 960  # 4:3 mode crops 1280x720's sensor area to 960 px wide
        elif width * 9 == height * 16:
            f = _D435_FX_AT_1280 * width / 1280
        elif width * 3 == height * 4:
            f = _D435_FX_AT_1280 * width / 960
        else:
            raise ValueError(f"no D435 colour mode with aspect {width}x{height}; use 4:3 or 16:9")
        return cls(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)

    @property
    def matrix(self) -> FloatArray:
        """3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera resampled to another resolution."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
        )

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "intrinsics") -> Intrinsics:
        """From ``{width, height, fx, fy, cx, cy}`` or Open3D's ``intrinsic_matrix`` (column-major)."""
        try:
            if "intrinsic_matrix" in data:
                k = np.asarray(data["intrinsic_matrix"], dtype=float).reshape(3, 3, order="F")
                return cls(
                    fx=float(k[0, 0]),
                    fy=float(k[1, 1]),
                    cx=float(k[0, 2]),
                    cy=float(k[1, 2]),
                    width=int(data["width"]),
                    height=int(data["height"]),
                )
            values: dict[str, Any] = {key: data[key] for key in _FIELDS}
            return cls(
                fx=float(values["fx"]),
                fy=float(values["fy"]),
                cx=float(values["cx"]),
                cy=float(values["cy"]),
                width=int(values["width"]),
                height=int(values["height"]),
            )
        except KeyError as exc:
            raise ValueError(f"{source}: missing field {exc.args[0]!r}") from None

    @classmethod
    def from_json(cls, path: str | Path) -> Intrinsics:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: cannot read camera parameters ({exc})") from None
        return cls.from_dict(data, source=str(path))


_FIELDS = ("fx", "fy", "cx", "cy", "width", "height")


def project(points_camera: ArrayLike, intrinsics: Intrinsics) -> FloatArray:
    """Project camera-frame points [N, 3] (m) to pixels [N, 2] (u, v); z must be positive."""
    p = np.asarray(points_camera, dtype=float)
    single = p.ndim == 1
    p = np.atleast_2d(p)
    if p.shape[-1] != 3:
        raise ValueError(f"project: points must have shape [N, 3], got {p.shape}")
    z = p[:, 2]
    if np.any(z <= 0):
        raise ValueError("project: points must lie in front of the camera (z > 0)")
    uv = np.stack([intrinsics.fx * p[:, 0] / z + intrinsics.cx, intrinsics.fy * p[:, 1] / z + intrinsics.cy], -1)
    return uv[0] if single else uv


def deproject(u: ArrayLike, v: ArrayLike, depth_m: ArrayLike, intrinsics: Intrinsics) -> FloatArray:
    """Pixels (u, v) with depth along the optical axis (m) to camera-frame points [..., 3] (m)."""
    u_arr, v_arr, z = np.broadcast_arrays(
        np.asarray(u, dtype=float), np.asarray(v, dtype=float), np.asarray(depth_m, dtype=float)
    )
    x = (u_arr - intrinsics.cx) / intrinsics.fx * z
    y = (v_arr - intrinsics.cy) / intrinsics.fy * z
    return np.stack([x, y, z], axis=-1)


def valid_depth_mask(depth_m: ArrayLike, min_depth_m: float = 0.1, max_depth_m: float = 10.0) -> NDArray[np.bool_]:
    """True where depth is a finite measurement inside [min_depth_m, max_depth_m]."""
    d = np.asarray(depth_m, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d >= min_depth_m) & (d <= max_depth_m) & (d > 0)


def depth_to_points(
    depth_m: ArrayLike,
    intrinsics: Intrinsics,
    mask: ArrayLike | None = None,
    min_depth_m: float = 0.1,
    max_depth_m: float = 10.0,
) -> FloatArray:
    """Camera-frame points [N, 3] (m) of an HxW depth image, dropping 0, NaN, inf and out-of-range depth.

    ``mask`` (HxW bool) restricts the pixels used. The D435's minimum range is about 0.1 m at 640x480.
    """
    d = np.asarray(depth_m, dtype=float)
    if d.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth_to_points: depth is {d.shape}, intrinsics say {(intrinsics.height, intrinsics.width)}")
    keep = valid_depth_mask(d, min_depth_m, max_depth_m)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != d.shape:
            raise ValueError(f"depth_to_points: mask is {m.shape}, depth is {d.shape}")
        keep &= m
    v, u = np.nonzero(keep)
    return deproject(u, v, d[v, u], intrinsics).reshape(-1, 3)


def box_point_to_pixel(x: ArrayLike, y: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Box edge coordinates (COCO/xyxy) to intrinsics pixel coordinates: subtract half a pixel."""
    return np.asarray(x, dtype=float) - 0.5, np.asarray(y, dtype=float) - 0.5


def pixel_to_box_point(u: ArrayLike, v: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Intrinsics pixel coordinates to box edge coordinates: add half a pixel."""
    return np.asarray(u, dtype=float) + 0.5, np.asarray(v, dtype=float) + 0.5
