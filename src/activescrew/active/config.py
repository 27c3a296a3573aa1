"""Configuration of the active alignment loop (paper §2.1, Fig. 4)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from activescrew.active.localize import FASTENER_HEAD_HEIGHT_RANGE_M
from activescrew.perception.refine import BoxRefineConfig


@dataclass(frozen=True)
class ActiveLoopConfig:
    """Every default is the documented behaviour of `activescrew run`."""

    standoff_m: float = 0.30  # camera distance from the target screw's top along its normal after a move, m
    angle_tolerance_deg: float = 1.0  # converged when optical axis and -normal differ by less than this, deg
    centre_tolerance_px: float = 12.0  # ...and the target box centre is this close to the principal point, px
    max_iterations: int = 5  # capture/fit/move cycles; then one more capture: converged if aligned, else not_converged
    margin_px: int = 10  # relaxed crop around the target box for Otsu (paper §3.1: 10 px)
    widen_margins_px: tuple[int, ...] = (20, 40)  # crop margins tried in turn when background points are too few
    min_background_points: int = 60  # fewer background depth points than this cannot fit a plane
    ransac_threshold_m: float = 0.001  # RANSAC inlier distance, m (1 mm)
    ransac_probability: float = 0.99  # RANSAC success probability P (paper: 0.99)
    ransac_max_iterations: int = 1000  # cap on RANSAC hypotheses
    min_depth_m: float = 0.1  # depth nearer than this is invalid (D435 minimum range), m
    max_depth_m: float = 2.0  # depth farther than this is ignored, m
    no_screw_backoff_m: float = 0.10  # when nothing is detected, back the camera off along its axis by this, m
    no_screw_backoffs: int = 1  # how many back-offs to try before reporting no_screws
    target_fallbacks: int = 2  # when Otsu finds no screw in the chosen box, try this many next-nearest boxes
    # the first target's raised part must be this high above its plane, else the next-nearest box is
    # tried (within target_fallbacks), m; the whole-pack map's MapConfig filters observations alike
    head_height_range_m: tuple[float, float] = FASTENER_HEAD_HEIGHT_RANGE_M
    # when the arm refuses the aligned pose before moving (out of reach, outside the safety envelope),
    # turn the camera only this fraction of the way from its line of sight to the normal, the first
    # fraction the arm accepts; the loop then reports partially_aligned unless a later move aligns; ()
    # turns it off (the refusal aborts)
    partial_alignment_fractions: tuple[float, ...] = (0.75, 0.5, 0.25)
    # rolls about the optical axis tried, after the current roll, for a refused aligned pose and then
    # for each partial one: the camera sits beside the flange, so a roll moves the flange (above the
    # camera instead of below it near the table), deg; () keeps the roll
    refused_pose_rolls_deg: tuple[float, ...] = (180.0,)
    # a move the arm refuses midway (a collision or the envelope ahead) goes back along its path to
    # where it began, so that another box or a partial alignment can be tried from there
    retrace_refused_moves: bool = True
    frame_retries: int = 3  # reads retried when a frame is missing or stale before aborting
    max_steps_per_move: int = 200  # safety-capped steps one move may take before it counts as unreachable
    screw_top_percentile: float = 90.0  # height percentile of the screw part taken as the head's top
    # a background plane whose normal lies farther than this from the box-centre ray is seen edge-on (a
    # vertical edge from above) and is refused as a failed plane fit, deg
    max_plane_incidence_deg: float = 85.0
    seed: int = 0  # RANSAC seed; iteration i uses seed + i
    refine_boxes: bool = True  # tighten the post-detection boxes (False: keep the detector's boxes)
    # ...by the loop's box_refiner network when it has one, else to the raised depth region with this
    # rule (perception/refine.py); None: only a box_refiner refines
    box_refinement: BoxRefineConfig | None = field(default_factory=BoxRefineConfig)

    def __post_init__(self) -> None:
        if self.standoff_m <= 0:
            raise ValueError(f"standoff_m must be positive, got {self.standoff_m}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be at least 1, got {self.max_iterations}")
        if self.target_fallbacks < 0:
            raise ValueError(f"target_fallbacks must be >= 0, got {self.target_fallbacks}")
        if not 0 <= self.head_height_range_m[0] < self.head_height_range_m[1]:
            raise ValueError(
                f"head_height_range_m must be (low, high) with 0 <= low < high, got {self.head_height_range_m}"
            )
        if not all(0.0 < f < 1.0 for f in self.partial_alignment_fractions):
            raise ValueError(
                f"partial_alignment_fractions must lie strictly between 0 and 1, got {self.partial_alignment_fractions}"
            )
        if not 0.0 < self.max_plane_incidence_deg <= 90.0:
            raise ValueError(f"max_plane_incidence_deg must lie in (0, 90], got {self.max_plane_incidence_deg}")
        if self.angle_tolerance_deg <= 0 or self.centre_tolerance_px <= 0:
            raise ValueError("angle_tolerance_deg and centre_tolerance_px must be positive")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def screw_fit_options(self) -> dict[str, Any]:
        """The keyword arguments of ``localize.fit_screw`` that this config sets (all but margin and seed)."""
        return {
            "min_background_points": self.min_background_points,
            "threshold_m": self.ransac_threshold_m,
            "probability": self.ransac_probability,
            "max_iterations": self.ransac_max_iterations,
            "min_depth_m": self.min_depth_m,
            "max_depth_m": self.max_depth_m,
            "top_percentile": self.screw_top_percentile,
            "max_incidence_deg": self.max_plane_incidence_deg,
        }
