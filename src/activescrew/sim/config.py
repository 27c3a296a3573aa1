"""Configuration of the simulated cell: camera, depth noise, colour model, rendering and the arm."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import check_transform, make_transform
from activescrew.hardware.safety import MAX_JOINT_JUMP_RAD, SafetyLimits


def _number(owner: str, name: str, value: object, lo: float = -math.inf, hi: float = math.inf,
            lo_open: bool = False, allow_inf: bool = False) -> float:
    """``value`` as a float, or ValueError naming ``owner.name`` unless it is a real number in the range."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{owner}.{name} must be a number, got {value!r}")
    v = float(value)
    bad = math.isnan(v) or (math.isinf(v) and not allow_inf) or v < lo or v > hi or (lo_open and v == lo)
    if bad:
        lo_txt = "(" if lo_open else "["
        raise ValueError(f"{owner}.{name} must be {'a' if allow_inf else 'a finite'} number in {lo_txt}{lo}, {hi}], "
                         f"got {value!r}")
    return v


def _range(owner: str, name: str, value: Any, lo: float, lo_open: bool = False) -> None:
    """A (low, high) pair of finite numbers with lo <= low <= high."""
    try:
        low, high = tuple(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be a (low, high) pair, got {value!r}") from None
    a = _number(owner, f"{name}[0]", low, lo, lo_open=lo_open)
    b = _number(owner, f"{name}[1]", high, lo, lo_open=lo_open)
    if a > b:
        raise ValueError(f"{owner}.{name} must be (low, high) with low <= high, got {value!r}")


def default_T_flange_camera() -> NDArray[np.float64]:
    """D435 on a bracket beside the flange: 75 mm off the flange axis, 35 mm out, looking along flange +z."""
    return make_transform(np.eye(3), [0.0, -0.075, 0.035])


@dataclass(frozen=True)
class DepthNoiseConfig:
    """D435 stereo depth model: sigma_z = z^2 * subpixel / (focal_px * baseline_m), plus holes."""

    subpixel: float = 0.08  # disparity noise of the stereo matcher, px
    focal_px: float = 430.0  # focal length of the depth imagers at the 848x480 depth mode, px
    baseline_m: float = 0.050  # stereo baseline, m
    depth_unit_m: float = 0.001  # quantisation step of the depth stream, m (D435 default 1 mm)
    min_range_m: float = 0.15  # nearer than this the D435 returns no depth, m
    max_range_m: float = 4.0  # farther than this depth is dropped, m
    discontinuity_m: float = 0.012  # a jump to a neighbour larger than this invalidates the far pixel, m
    discontinuity_drop_prob: float = 0.85  # probability that such an occlusion-edge pixel is invalid
    dark_luma: float = 18.0  # pixels darker than this (0..255) have no texture for the matcher
    dark_drop_prob: float = 0.6  # probability that a dark pixel is invalid
    specular_luma: float = 235.0  # pixels brighter than this on metal are specular highlights (0..255)
    specular_drop_prob: float = 0.8  # probability that a highlight pixel on metal is invalid
    random_drop_prob: float = 0.002  # isolated random dropouts, per pixel
    enabled: bool = True  # False returns the noiseless depth (still quantised and range-limited)

    def __post_init__(self) -> None:
        own = "DepthNoiseConfig"
        _number(own, "subpixel", self.subpixel, 0.0)
        for name in ("focal_px", "baseline_m", "depth_unit_m", "discontinuity_m"):
            _number(own, name, getattr(self, name), 0.0, lo_open=True, allow_inf=name == "discontinuity_m")
        lo = _number(own, "min_range_m", self.min_range_m, 0.0)
        hi = _number(own, "max_range_m", self.max_range_m, 0.0, lo_open=True, allow_inf=True)
        if lo >= hi:
            raise ValueError(f"DepthNoiseConfig: min_range_m {self.min_range_m} must be below max_range_m "
                             f"{self.max_range_m}")
        for name in ("discontinuity_drop_prob", "dark_drop_prob", "specular_drop_prob", "random_drop_prob"):
            _number(own, name, getattr(self, name), 0.0, 1.0)
        for name in ("dark_luma", "specular_luma"):
            _number(own, name, getattr(self, name), allow_inf=True)

    def sigma_m(self, z_m: NDArray[np.float64] | float) -> NDArray[np.float64] | float:
        """Model standard deviation of depth (m) at range z (m), before quantisation."""
        return np.square(z_m) * self.subpixel / (self.focal_px * self.baseline_m)

    def residual_std_m(self, z_m: float) -> float:
        """Expected std (m) of measured minus true depth, including uniform quantisation error."""
        s = float(self.sigma_m(z_m))
        return float(np.sqrt(s * s + self.depth_unit_m**2 / 12.0))


@dataclass(frozen=True)
class ColourConfig:
    """Colour-sensor model applied to the rendered image."""

    exposure_range: tuple[float, float] = (0.85, 1.15)  # per-frame gain drawn uniformly from this range
    blur_sigma_px: tuple[float, float] = (0.35, 0.8)  # Gaussian blur sigma range, px
    read_noise: float = 2.0  # signal-independent part of the noise std, grey levels (0..255)
    shot_noise: float = 0.25  # signal-dependent part: the std is read_noise + shot_noise * sqrt(level)
    # (the two parts add as stds, not in quadrature: a simple curve, 2-6 levels, not fitted to a D435)
    enabled: bool = True  # False returns the clean render

    def __post_init__(self) -> None:
        _range("ColourConfig", "exposure_range", self.exposure_range, 0.0, lo_open=True)
        _range("ColourConfig", "blur_sigma_px", self.blur_sigma_px, 0.0)
        _number("ColourConfig", "read_noise", self.read_noise, 0.0)
        _number("ColourConfig", "shot_noise", self.shot_noise, 0.0)


@dataclass(frozen=True)
class RenderConfig:
    """Renderer quality; shadows cost about half the frame rate, anti-aliasing more."""

    shadows: bool = False  # shadow maps from the key light (off: about twice the frame rate)
    shadow_size: int = 1024  # shadow map resolution, px
    antialias_samples: int = 0  # multisample anti-aliasing samples (0 = off, fastest)
    randomize_lighting: bool = False  # draw new light positions and colours for every capture

    def __post_init__(self) -> None:
        for name, lo in (("shadow_size", 1), ("antialias_samples", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < lo:
                raise ValueError(f"RenderConfig.{name} must be an integer >= {lo}, got {value!r}")


@dataclass(frozen=True)
class TexturedPlane:
    """A flat textured rectangle added to the scene (e.g. a ChArUco board for calibration).

    The image spans the rectangle exactly: image column u grows along the plane's +x, row v along
    its -y, so the image appears unmirrored when viewed from the +z side (the side it faces).
    """

    image_rgb: NDArray[np.uint8]  # [H, W, 3] RGB texture
    size_m: tuple[float, float]  # full width (along +x) and height (along y) of the rectangle, m
    T_base_plane: NDArray[np.float64]  # pose of the rectangle's centre in the base frame; it faces +z
    name: str = "board"  # geom name in the model

    def __post_init__(self) -> None:
        own = f"TexturedPlane({self.name!r})"
        img = np.asarray(self.image_rgb)
        if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3) or img.shape[0] == 0 or img.shape[1] == 0:
            raise ValueError(f"{own}.image_rgb must be a non-empty HxWx3 (or HxW grey) image, got shape {img.shape}")
        integral = img.dtype != np.bool_ and np.issubdtype(img.dtype, np.integer)
        if not integral or (img.dtype != np.uint8 and (img.min() < 0 or img.max() > 255)):
            raise ValueError(f"{own}.image_rgb must be uint8 RGB (0..255), got {img.dtype} "
                             f"with values {img.min()}..{img.max()}")
        try:
            w, h = self.size_m
        except (TypeError, ValueError):
            raise ValueError(f"{own}.size_m must be (width, height) in m, got {self.size_m!r}") from None
        # a plane of size 0 is infinite in MuJoCo
        _number(own, "size_m[0]", w, 0.0, lo_open=True)
        _number(own, "size_m[1]", h, 0.0, lo_open=True)
        check_transform(self.T_base_plane, f"{own}.T_base_plane")
        if not isinstance(self.name, str) or not self.name or any(c in self.name for c in "\"'<>&"):
            raise ValueError(f"TexturedPlane.name must be a non-empty name without quotes or <>&, got {self.name!r}")


@dataclass(frozen=True)
class SimConfig:
    """The simulated cell. All poses are in the robot base frame."""

    width: int = 640  # image width, px (640x480 or 1280x720 like the D435 colour stream)
    height: int = 480  # image height, px
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)  # D435 depth noise model
    colour: ColourConfig = field(default_factory=ColourConfig)  # colour noise, blur, exposure
    render: RenderConfig = field(default_factory=RenderConfig)  # shadows, anti-aliasing, lighting
    limits: SafetyLimits = field(default_factory=SafetyLimits)  # envelope every arm motion passes
    T_flange_camera: NDArray[np.float64] = field(default_factory=default_T_flange_camera)  # eye-in-hand mount
    pack_centre_m: tuple[float, float] = (0.62, 0.0)  # x, y of the pack centre on the table, m
    check_collisions: bool = True  # refuse arm motions whose path hits the pack or table
    collision_margin_m: float = 0.005  # clearance required between arm/camera and the scene, m
    # a step follows its straight TCP segment in sub-steps of at most 5 mm and 1 deg, as moveL does; a
    # joint turning more than this in one sub-step is a singularity moveL cannot pass: refused, rad
    max_joint_jump_rad: float = MAX_JOINT_JUMP_RAD
    visible_fraction_threshold: float = 0.3  # below this a screw is marked crowd/difficult in datasets
    extra_planes: tuple[TexturedPlane, ...] = ()  # textured rectangles added to the scene (boards)
    with_pack: bool = True  # False leaves only the table (e.g. a calibration scene)

    def __post_init__(self) -> None:
        try:
            Intrinsics.d435(self.width, self.height)
        except ValueError as exc:
            raise ValueError(f"SimConfig: image size {self.width}x{self.height}: {exc}") from None
        check_transform(self.T_flange_camera, "SimConfig.T_flange_camera")
        try:
            cx, cy = self.pack_centre_m
        except (TypeError, ValueError):
            raise ValueError(f"SimConfig.pack_centre_m must be (x, y) in m, got {self.pack_centre_m!r}") from None
        _number("SimConfig", "pack_centre_m[0]", cx)
        _number("SimConfig", "pack_centre_m[1]", cy)
        # NaN would silently switch collision checks off (no distance is below it)
        _number("SimConfig", "collision_margin_m", self.collision_margin_m, 0.0)
        if not 0.0 < self.max_joint_jump_rad <= math.pi:
            raise ValueError(f"SimConfig.max_joint_jump_rad must be in (0, pi] rad, got {self.max_joint_jump_rad}")
        if not 0.0 <= self.visible_fraction_threshold <= 1.0:
            raise ValueError(
                f"SimConfig.visible_fraction_threshold must be in [0, 1], got {self.visible_fraction_threshold}"
            )
