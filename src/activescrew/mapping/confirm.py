"""Confirmation views: a second, closer look at sightings too weak for the map.

After the scan, the revisits and the look-past views, some fused screws fall short of the final map's
rules (confidence, all-unreliable, weak-score): most are false detections, but some are real heads
that one steep view showed from its only open side, small and with a weak score. A confirmation view
looks at such a sighting again from the direction of its best detection, closer, so the head fills
more pixels: a real head is detected again, a false detection is not (and, within
``FusionConfig.miss_max_angle_deg`` of the axis, counts as a miss).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from activescrew.geometry.transforms import look_along
from activescrew.mapping.fusion import FusedScrew

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ConfirmConfig:
    """Which sightings get a confirmation view, and from where."""

    # at most this many confirmation views per map (0: off); on development packs the network used 2.9
    # per pack, the truth double 0.4
    views: int = 10
    # closer than the scan (0.42 m) and look-past (0.38 m) views, from which a cover screw is 10-18 px wide, m
    standoff_m: float = 0.28
    # sightings that more views should have detected and did not are false detections, not weak ones
    max_misses: int = 2
    # look from the best detection within this angle of the axis when there is one (90: the best of all), deg
    fused_view_angle_deg: float = 90.0
    # steep views stay this much further from the screw's surface than SafetyLimits.min_standoff_m, m
    standoff_margin_m: float = 0.01
    # sightings this close to a screw of the map are that screw's duplicate or other-class boxes, m
    duplicate_radius_m: float = 0.010
    # candidates from the detector's own classes and scores, also where a detection verifier checked the
    # boxes: it drops most weak sightings before a second look could show them (development packs
    # 11000-11019 with the first, scratch-trained verifier: 44 views and 1 354 screws mapped, against 3
    # and 1 345)
    unverified_candidates: bool = True

    def __post_init__(self) -> None:
        if self.views < 0 or self.max_misses < 0:
            raise ValueError(f"ConfirmConfig: views and max_misses must be >= 0, got {self.views}, {self.max_misses}")
        if self.standoff_m <= 0 or self.duplicate_radius_m < 0 or self.standoff_margin_m < 0:
            raise ValueError(
                "ConfirmConfig: standoff_m must be > 0 and duplicate_radius_m, standoff_margin_m >= 0, got "
                f"{self.standoff_m}, {self.duplicate_radius_m}, {self.standoff_margin_m}"
            )
        if not 0.0 < self.fused_view_angle_deg <= 90.0:
            raise ValueError(f"ConfirmConfig: fused_view_angle_deg must be in (0, 90], got {self.fused_view_angle_deg}")


def confirmation_candidates(
    unfiltered: Sequence[FusedScrew], mapped: Sequence[FusedScrew], cfg: ConfirmConfig
) -> list[FusedScrew]:
    """Fused screws of ``unfiltered`` (the map without its dropping rules) that the map (``mapped``) lacks,
    with at most ``cfg.max_misses`` misses and no mapped screw within ``cfg.duplicate_radius_m``."""
    kept = np.array([s.position_base_m for s in mapped]).reshape(-1, 3)  # [M, 3]
    out = []
    for s in unfiltered:
        if s.misses > cfg.max_misses or not s.observations:
            continue
        if len(kept) and float(np.min(np.linalg.norm(kept - s.position_base_m, axis=1))) < cfg.duplicate_radius_m:
            continue
        out.append(s)
    return out


def confirmation_pose(
    screw: FusedScrew, standoff_m: float, fused_view_angle_deg: float = 90.0, min_surface_distance_m: float = 0.0
) -> FloatArray:
    """T_ref_camera looking at the screw's fused top centre from its best-scored detection's camera
    direction, ``standoff_m`` away, with that camera's roll (reference frame of the observations).

    Detections seen within ``fused_view_angle_deg`` of the axis are preferred when there are any: fusion
    uses steeper ones only for a screw that no such view saw (``FusionConfig.max_view_angle_deg``). A
    steep view moves back along its ray until the camera is ``min_surface_distance_m`` from the screw's
    surface plane (``SafetyLimits.min_standoff_m``: 0.28 m at 60 deg would put it 0.14 m from it).
    """
    axis = np.asarray(screw.axis_base, dtype=float)
    fused = [o for o in screw.observations if o.view_angle_deg <= fused_view_angle_deg]
    best = max(fused or screw.observations, key=lambda o: o.score)
    T = np.asarray(best.T_base_camera, dtype=float)
    direction = T[:3, 3] - screw.position_base_m
    if float(np.linalg.norm(direction)) < 1e-6:
        direction = axis
    direction = direction / np.linalg.norm(direction)
    height = float(direction @ axis) / float(np.linalg.norm(axis))  # surface distance per metre of ray
    if height > 1e-6:
        standoff_m = max(standoff_m, min_surface_distance_m / height)
    return look_along(direction, screw.position_base_m, standoff_m, up_hint=-T[:3, 1])
