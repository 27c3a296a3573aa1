"""Configuration of the simulated cell: camera, depth noise, colour model, rendering and the arm."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import make_transform
from activescrew.hardware.safety import MAX_JOINT_JUMP_RAD, SafetyLimits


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
    read_noise: float = 2.0  # additive Gaussian noise std, grey levels (0..255)
    shot_noise: float = 0.25  # signal-dependent noise: std = shot_noise * sqrt(level), grey levels
    enabled: bool = True  # False returns the clean render


@dataclass(frozen=True)
class RenderConfig:
    """Renderer quality; shadows cost about half the frame rate, anti-aliasing more."""

    shadows: bool = False  # shadow maps from the key light (off: about twice the frame rate)
    shadow_size: int = 1024  # shadow map resolution, px
    antialias_samples: int = 0  # multisample anti-aliasing samples (0 = off, fastest)
    randomize_lighting: bool = False  # draw new light positions and colours for every capture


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
        T = np.asarray(self.T_flange_camera, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"SimConfig.T_flange_camera must be 4x4, got {T.shape}")
        if not 0.0 < self.max_joint_jump_rad <= math.pi:
            raise ValueError(f"SimConfig.max_joint_jump_rad must be in (0, pi] rad, got {self.max_joint_jump_rad}")
        if not 0.0 <= self.visible_fraction_threshold <= 1.0:
            raise ValueError(
                f"SimConfig.visible_fraction_threshold must be in [0, 1], got {self.visible_fraction_threshold}"
            )
