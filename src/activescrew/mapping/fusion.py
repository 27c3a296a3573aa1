"""Fusing the screw detections of many views into one list of unique screws (base frame).

Each detection becomes an :class:`Observation` with its camera pose. Observations are associated
greedily, best first, by 3-D distance (a tighter radius across classes; two from one view only when
they are so close that they must be duplicate boxes of one screw),
positions are merged with inverse-variance weights (depth noise grows with z^2, oblique views are
penalised), the class is voted, and the axis comes from the best-aligned plane fit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import angle_between, invert, transform_points

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FusionConfig:
    """How detections are associated and weighted."""

    associate_radius_m: float = 0.010  # same-class detections closer than this are one screw, m
    associate_radius_other_class_m: float = 0.006  # ...and detections of different classes, m
    # two detections of one view this close are one screw seen twice (a network's duplicate boxes, or
    # one box per class): real heads cannot be this close, the smallest washer is 10 mm across, m
    same_view_duplicate_radius_m: float = 0.004
    depth_noise_per_m: float = 0.08 / (430.0 * 0.05)  # D435 sigma_z = k z^2, k = subpixel / (f b), 1/m
    sigma_floor_m: float = 0.0003  # position sigma that no single view beats (calibration, pixels), m
    oblique_gain: float = 3.0  # sigma grows by (1 + gain * tan(view angle)): aligned views weigh more
    truncated_factor: float = 10.0  # sigma multiplier for boxes cut by the image border
    size_power: float = 4.0  # weight x (box size / the screw's largest box)^power: hiding shrinks boxes
    # a box whose raised part stands this much higher than the median of the screw's boxes takes in
    # something above the head (a cable or busbar edge, mostly in close aligned views, whose centre is then
    # 5-11 mm off): its weight is multiplied by tall_head_factor (chosen on packs 11000-11039), m
    tall_head_excess_m: float = 0.003
    tall_head_factor: float = 0.1  # ...the weight multiplier (1 = off), -
    # A nut on its stud stands taller than a screw head on its washer: in views within
    # head_class_max_angle_deg of the axis, a hex_nut box whose raised part is lower than nut_min_head_height_m,
    # or a hex_screw box higher than screw_max_head_height_m, votes for its class with head_class_factor
    # of its weight (the simulated packs' fasteners, views within 20 deg: nuts 6.1-10.9 mm, screws 3.7-7.8 mm,
    # 5th-95th percentile; chosen on packs 11000-11039; set the factor to 1 for other fasteners), m
    nut_min_head_height_m: float = 0.005
    screw_max_head_height_m: float = 0.009
    head_class_max_angle_deg: float = 20.0  # ...deg
    head_class_factor: float = 0.2  # ...the vote multiplier (1 = off), -
    # ...and such a hex_screw box takes in a busbar or cable over the head too, its centre 6-9 mm off: its
    # weight (position and vote) is multiplied by this (1 = off; the scan's fusions keep 1; chosen on the
    # recorded development maps 11000-11019), -
    too_tall_screw_factor: float = 0.1
    # ...and a hex_nut box lower than nut_min_head_height_m fitted another plane (a look-past box of a busbar
    # nut, 58 deg off its axis, fitted one facing the camera, read 2.6 mm and placed the nut 6.2 mm off): the
    # same (1 = off; the scan's fusions keep 1; chosen on the recorded development maps 11000-11019), -
    too_low_nut_factor: float = 0.1
    # a final-map hex_screw whose every box with depth on its raised part reads higher than this is dropped:
    # no screw head on its washer stands that tall (the lowest box of each matched hex_screw of the recorded
    # development maps 11000-11019 read at most 8.9 mm, from any angle), but a busbar or cable edge and a nut
    # taken for a screw do (4 wrong entries there, both detectors); the scan's fusions keep them; inf = off, m
    screw_entry_max_head_height_m: float = 0.010
    max_view_angle_deg: float = 52.0  # detections seen more obliquely are not fused (box centre off), deg
    # ...except that a screw detected well only from views up to this angle (beside or under a busbar's
    # edge: the other views see nothing, or only part of the head) is mapped with them, when no mapped
    # screw lies within associate_radius_m; max_view_angle_deg turns it off (66 chosen on packs 11000-11039,
    # 70 on the development maps 11000-11019: a busbar nut seen whole only from 68 deg), deg
    steep_only_max_view_angle_deg: float = 70.0
    aligned_angle_deg: float = 3.0  # a view this close to the screw's axis counts as aligned, deg
    min_confidence: float = 0.5  # final-map screws below this confidence are dropped (chosen on packs 11000-11007)
    scan_min_confidence: float = 0.35  # ...and while scanning, so that alignments and revisits can still confirm them
    # screws whose every box is unreliable (cut by the border, too long, or off the measured depth) need
    # this many views: 1 keeps them all, 2 drops single sightings; 3: heads
    # seen side-on above a flange's front face came back in 2 views (chosen on packs 11000-11019: 5 of
    # the truth double's 9 wrong entries and 2 of the network's 7 went, no matched screw), -
    min_views_all_unreliable: int = 3
    # ...and are dropped when more than this many views should have seen them and did not: on the recorded
    # development maps 11000-11019 such screws with 2-5 misses were all wrong entries (5 of them, both
    # detectors), the one correct one had none, -
    all_unreliable_max_misses: int = 1
    # final-map screws whose detections score below this on average... (0 = off; chosen on packs 11000-11019)
    weak_mean_score: float = 0.5
    # ...and whose fused position is less certain than this are dropped: many weak detections make a
    # high noisy-OR confidence, but a true screw gets a good aligned view (0.3-0.9 mm), m
    weak_max_sigma_m: float = 0.001
    miss_margin: float = 0.05  # a view "should have seen" a screw this far (image fraction) inside, -
    miss_max_angle_deg: float = 50.0  # ...from at most this angle off its axis, deg
    # ...and measured depth no nearer than this in front of it: a busbar 8-11 mm above a module cover
    # hides the cover screws under it (at 10 mm a bar 8-10 mm up did not count; chosen on packs 11000-11039), m
    miss_occlusion_m: float = 0.005
    # ...less this many times the screw's fused position sigma, but at least miss_occlusion_min_m: an
    # uncertain position may sit mm above the head, so a part right above the head reads nearer to it
    # than it is (3 heads under parts 4-6 mm up, fused 2-4 mm high; 0 = off; chosen on packs 11000-11019), -
    miss_occlusion_sigma_gain: float = 2.0
    miss_occlusion_min_m: float = 0.001  # ...m
    # ...and the view has no detection at all this close to it: above the association radius, below the
    # closest two screws of a pack (21 mm), so a neighbour's detection excuses no miss (chosen on packs
    # 11000-11039: 3 of 14 wrong entries went at 8-20 mm against 25, none of 2 587 matched screws), m
    miss_radius_m: float = 0.015
    # Misses do not lower the confidence of a screw seen in at least miss_exempt_min_views views, one of
    # them within miss_exempt_max_angle_deg of its axis with a whole box scoring at least miss_exempt_min_score:
    # a network misses well-visible heads in some top views, and those misses removed such screws (0 views = off)
    miss_exempt_min_views: int = 2
    miss_exempt_max_angle_deg: float = 25.0  # ...deg
    miss_exempt_min_score: float = 0.85  # ...-
    # final-map screws of one class closer than this are one screw that association split in two (two
    # boxes of one view, or groups seeded with different classes); the one with the more certain position
    # stays (then the more confident); 0 = off.
    # The association radius: no two real screws of a pack are this close (chosen on packs 11000-11019), m
    final_duplicate_radius_m: float = 0.010
    # Observations a detection verifier checked (Observation.verified) take its class and probability
    # as class and score, and are dropped when that probability is below verified_min_score; the scan
    # fuses with the detector's own (mapping.scan: dropping steep true boxes there loses the alignments
    # that show those screws best)
    use_verifier: bool = True
    verified_min_score: float = 0.5  # ...(chosen on recorded development maps 11000-11019), -
    # A screw that the final map would drop only for its misses is placed again on the other observations
    # within associate_radius_m of it (steep ones up to steep_only_max_view_angle_deg included) when
    # that position leaves enough misses out to keep it: a box from above whose depth lies on the part
    # over a hidden head places the head on that part, where every other view sees nothing, while the
    # steep view that looked under the part placed it right (False = off)
    relocate_missed: bool = True

    def __post_init__(self) -> None:
        if self.associate_radius_m <= 0 or self.associate_radius_other_class_m <= 0:
            raise ValueError("FusionConfig: association radii must be positive")
        if not 0 <= self.same_view_duplicate_radius_m < self.associate_radius_other_class_m:
            raise ValueError(
                "FusionConfig.same_view_duplicate_radius_m must be >= 0 and below associate_radius_other_class_m, "
                f"got {self.same_view_duplicate_radius_m}"
            )
        if not 0.0 <= self.final_duplicate_radius_m < 0.05:
            raise ValueError(
                f"FusionConfig.final_duplicate_radius_m must be in [0, 0.05) m, got {self.final_duplicate_radius_m}"
            )
        if self.min_views_all_unreliable < 1:
            raise ValueError(f"FusionConfig.min_views_all_unreliable must be >= 1, got {self.min_views_all_unreliable}")
        if self.all_unreliable_max_misses < 0:
            raise ValueError(
                f"FusionConfig.all_unreliable_max_misses must be >= 0, got {self.all_unreliable_max_misses}"
            )
        if self.tall_head_excess_m <= 0 or not 0.0 <= self.tall_head_factor <= 1.0:
            raise ValueError(
                "FusionConfig: tall_head_excess_m must be positive (m) and tall_head_factor in [0, 1], got "
                f"{self.tall_head_excess_m} and {self.tall_head_factor}"
            )
        if not 0.0 <= self.head_class_factor <= 1.0 or self.nut_min_head_height_m >= self.screw_max_head_height_m:
            raise ValueError(
                "FusionConfig: head_class_factor must be in [0, 1] and nut_min_head_height_m below "
                f"screw_max_head_height_m, got {self.head_class_factor}, {self.nut_min_head_height_m} and "
                f"{self.screw_max_head_height_m}"
            )
        for name in ("too_tall_screw_factor", "too_low_nut_factor"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"FusionConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if not self.screw_entry_max_head_height_m > self.screw_max_head_height_m:
            raise ValueError(
                "FusionConfig.screw_entry_max_head_height_m must be above screw_max_head_height_m (m; inf = off), "
                f"got {self.screw_entry_max_head_height_m} and {self.screw_max_head_height_m}"
            )
        if self.weak_max_sigma_m <= 0:
            raise ValueError(f"FusionConfig.weak_max_sigma_m must be positive (m), got {self.weak_max_sigma_m}")
        if not 0.0 < self.max_view_angle_deg <= self.steep_only_max_view_angle_deg <= 90.0:
            raise ValueError(
                "FusionConfig: need 0 < max_view_angle_deg <= steep_only_max_view_angle_deg <= 90 (deg), got "
                f"{self.max_view_angle_deg} and {self.steep_only_max_view_angle_deg}"
            )
        if self.miss_occlusion_sigma_gain < 0 or not 0.0 <= self.miss_occlusion_min_m <= self.miss_occlusion_m:
            raise ValueError(
                "FusionConfig: miss_occlusion_sigma_gain must be >= 0 and miss_occlusion_min_m in "
                f"[0, miss_occlusion_m] m, got {self.miss_occlusion_sigma_gain} and {self.miss_occlusion_min_m}"
            )
        if self.miss_exempt_min_views < 0 or not 0.0 < self.miss_exempt_max_angle_deg <= 90.0:
            raise ValueError(
                "FusionConfig: miss_exempt_min_views must be >= 0 and miss_exempt_max_angle_deg in (0, 90] deg, got "
                f"{self.miss_exempt_min_views} and {self.miss_exempt_max_angle_deg}"
            )
        for name in ("aligned_angle_deg", "head_class_max_angle_deg", "miss_max_angle_deg"):
            if not 0.0 <= getattr(self, name) <= 90.0:
                raise ValueError(f"FusionConfig.{name} must be in [0, 90] deg, got {getattr(self, name)}")
        if self.miss_radius_m < 0 or not 0.0 <= self.miss_margin < 0.5:
            raise ValueError(
                "FusionConfig: miss_radius_m must be >= 0 (m) and miss_margin in [0, 0.5), got "
                f"{self.miss_radius_m} and {self.miss_margin}"
            )
        if (
            not (self.depth_noise_per_m >= 0 and self.sigma_floor_m >= 0)
            or self.depth_noise_per_m + self.sigma_floor_m <= 0
            or not (self.oblique_gain >= 0 and self.truncated_factor > 0 and self.size_power >= 0)
        ):
            raise ValueError(
                "FusionConfig: depth_noise_per_m (1/m) and sigma_floor_m (m) must be >= 0 and not both 0, "
                "oblique_gain and size_power >= 0 and truncated_factor > 0, got "
                f"{self.depth_noise_per_m}, {self.sigma_floor_m}, {self.oblique_gain}, {self.size_power} and "
                f"{self.truncated_factor}"
            )
        for name in ("min_confidence", "scan_min_confidence", "weak_mean_score", "verified_min_score",
                     "miss_exempt_min_score"):  # fmt: skip
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"FusionConfig.{name} must be in [0, 1), got {getattr(self, name)}")


@dataclass(frozen=True)
class Observation:
    """One detection of one screw in one view, localised in the base frame."""

    position_base_m: FloatArray  # [3] top centre, base frame, m
    axis_base: FloatArray  # [3] unit axis out of the surface (local plane normal), base frame
    class_name: str
    score: float  # detector score, 0..1
    view_id: int  # which capture it came from
    T_base_camera: FloatArray  # camera pose of that capture
    plane_inliers: int = 0  # inliers of the local background plane
    truncated: bool = False  # the box touches the image border
    source: str = "scan"  # "scan", "align" (active-loop views), "revisit", "look_past" or "confirm"
    box_xyxy: FloatArray | None = None  # [4] the detection's box, px (edge coordinates)
    intrinsics: Intrinsics | None = None  # of the view, to project other estimates into the box
    head_height_m: float | None = None  # raised part above the local plane, m; None: no depth on it
    verified: tuple[str, float] | None = None  # the detection verifier's class and probability; None: unchecked

    # Cached: fusion asks for both many times per observation, and the fields never change (frozen).
    @cached_property
    def view_angle_deg(self) -> float:
        """Angle between the optical axis and -axis (0 = aligned, CONVENTIONS.md), deg."""
        return math.degrees(angle_between(self.T_base_camera[:3, 2], -np.asarray(self.axis_base)))

    @cached_property
    def depth_m(self) -> float:
        """Camera z of the screw, m."""
        return float(transform_points(invert(self.T_base_camera), self.position_base_m)[2])


# Observation's cached properties, which replace() does not carry over
_OBSERVATION_CACHE = tuple(n for n, v in vars(Observation).items() if isinstance(v, cached_property))


@dataclass(frozen=True)
class ViewRecord:
    """What one capture could have seen: for negative evidence (a screw in view but not detected)."""

    view_id: int
    T_base_camera: FloatArray
    intrinsics: Intrinsics
    depth_m: NDArray[np.floating]  # [H, W] depth, m (0 = none); may be subsampled by ``depth_stride``
    depth_stride: int = 1  # pixel (u, v) of the intrinsics is depth_m[v // stride, u // stride]


@dataclass
class FusedScrew:
    """One unique screw of the map."""

    position_base_m: FloatArray  # [3] inverse-variance weighted top centre, base frame, m
    axis_base: FloatArray  # [3] from the best-aligned observation
    class_name: str  # voted
    confidence: float  # vote share x noisy-OR of scores x (views + 1) / (views + 1 + misses), 0..1
    views: int  # distinct views that detected it
    sigma_m: float  # 1-sigma of the fused position, m
    best_view_angle_deg: float  # smallest view angle among its observations, deg
    aligned: bool  # seen at least once within aligned_angle_deg, its box not truncated
    misses: int = 0  # views that should have seen it but did not detect it (counted or not, FusionConfig.miss_exempt_*)
    observations: list[Observation] = field(default_factory=list)

    @property
    def needs_revisit(self) -> bool:
        """Seen only obliquely: localise it again from an aligned view."""
        return not self.aligned


def observation_sigma_m(obs: Observation, config: FusionConfig) -> float:
    """Position uncertainty (1 sigma, m) of one observation."""
    z = max(obs.depth_m, 0.05)
    base = math.hypot(config.depth_noise_per_m * z * z, config.sigma_floor_m)
    angle = math.radians(min(obs.view_angle_deg, 80.0))
    sigma = base * (1.0 + config.oblique_gain * math.tan(angle))
    return sigma * (config.truncated_factor if obs.truncated else 1.0)


def class_vote(obs: Observation, config: FusionConfig) -> float:
    """What ``obs`` adds to the vote for its class per unit of weight: its score, less where its head
    height speaks against the class (``FusionConfig.nut_min_head_height_m`` and what follows it)."""
    vote = max(obs.score, 1e-6)
    return vote * config.head_class_factor if _height_misfits_class(obs, config) else vote


def _class_tally(obs: Sequence[Observation], weights: Sequence[float], votes: Sequence[float]) -> dict[str, float]:
    """Per class, the sum of weight x class_vote over ``obs`` (the first class seen first)."""
    tally: dict[str, float] = {}
    for o, w, v in zip(obs, weights, votes, strict=True):
        tally[o.class_name] = tally.get(o.class_name, 0.0) + w * v
    return tally


class _Track:
    def __init__(self, obs: Observation, weight: float, vote: float) -> None:
        self.obs = [obs]
        self.weights = [weight]
        self.votes = [vote]  # class_vote of each observation
        self.views = {obs.view_id}
        self._sum = weight * np.asarray(obs.position_base_m, dtype=float)
        self._wsum = weight
        self._update()

    def _update(self) -> None:
        # association asks every track for both once per observation: keep them, they change only in add()
        self.position: FloatArray = self._sum / self._wsum
        votes = _class_tally(self.obs, self.weights, self.votes)
        self.leading_class = max(votes, key=lambda k: votes[k])

    def add(self, obs: Observation, weight: float, vote: float) -> None:
        self.obs.append(obs)
        self.weights.append(weight)
        self.votes.append(vote)
        self.views.add(obs.view_id)
        self._sum = self._sum + weight * np.asarray(obs.position_base_m, dtype=float)
        self._wsum += weight
        self._update()


def associate(observations: list[Observation], config: FusionConfig | None = None) -> list[list[int]]:
    """Groups of observation indices that are the same screw (best observations seed the groups)."""
    cfg = config or FusionConfig()
    sigmas = [observation_sigma_m(o, cfg) for o in observations]
    order = sorted(range(len(observations)), key=lambda i: sigmas[i])
    tracks: list[_Track] = []
    members: list[list[int]] = []
    positions = np.empty((len(observations), 3))  # [T, 3] the tracks' positions, rows 0..len(tracks)-1
    # Tracks farther than every radius are never chosen: a vectorised distance screens them out, and the
    # rest are decided on the exact distance as before (the screen's margin covers its rounding).
    screen_m = max(cfg.same_view_duplicate_radius_m, cfg.associate_radius_m, cfg.associate_radius_other_class_m)
    screen_m = screen_m * (1.0 + 1e-9) + 1e-12
    for i in order:
        obs = observations[i]
        weight = 1.0 / sigmas[i] ** 2
        best, best_d = -1, math.inf
        offsets = positions[: len(tracks)] - obs.position_base_m  # [T, 3]
        for t in np.flatnonzero(np.sqrt((offsets * offsets).sum(axis=1)) < screen_m).tolist():
            track = tracks[t]
            d = float(np.linalg.norm(track.position - obs.position_base_m))
            if obs.view_id in track.views:
                radius = cfg.same_view_duplicate_radius_m  # otherwise one view never sees a screw twice
            elif track.leading_class == obs.class_name:
                radius = cfg.associate_radius_m
            else:
                radius = cfg.associate_radius_other_class_m
            if d < radius and d < best_d:
                best, best_d = t, d
        if best < 0:
            tracks.append(_Track(obs, weight, class_vote(obs, cfg)))
            members.append([i])
            best = len(tracks) - 1
        else:
            tracks[best].add(obs, weight, class_vote(obs, cfg))
            members[best].append(i)
        positions[best] = tracks[best].position
    return _merge_oblique(observations, members, cfg)


def _in_box(point_base: FloatArray, obs: Observation, pad_px: float = 2.0) -> bool:
    if obs.box_xyxy is None or obs.intrinsics is None:
        return False
    p = transform_points(invert(obs.T_base_camera), point_base)
    if p[2] <= 0:
        return False
    k = obs.intrinsics
    x, y = k.fx * p[0] / p[2] + k.cx + 0.5, k.fy * p[1] / p[2] + k.cy + 0.5  # to box edge coordinates
    x1, y1, x2, y2 = obs.box_xyxy
    return bool(x1 - pad_px <= x <= x2 + pad_px and y1 - pad_px <= y <= y2 + pad_px)


def _merge_oblique(
    observations: list[Observation], members: list[list[int]], cfg: FusionConfig
) -> list[list[int]]:
    """Fold weak groups (one view, or only oblique views) into a stronger group inside all their boxes.

    An oblique box centre can miss the top centre by a centimetre (washer and flanks fill the box)
    and a fit on the wrong background plane misses it along the ray, more than the association
    radius; the box itself still contains the screw. Groups of only truncated boxes near a full
    group are dropped: their centres are not the screw's.
    """

    def strength(group: list[int]) -> tuple[bool, int, float]:
        angle = min(
            (observations[i].view_angle_deg for i in group if not observations[i].truncated), default=90.0
        )
        return (
            angle <= cfg.aligned_angle_deg,
            len({observations[i].view_id for i in group}),
            -min(observation_sigma_m(observations[i], cfg) for i in group),
        )

    def centre(group: list[int]) -> FloatArray:
        w = np.array([1.0 / observation_sigma_m(observations[i], cfg) ** 2 for i in group])
        return _weighted_position([observations[i] for i in group], w)

    groups = [list(g) for g in members]
    alive = [True] * len(groups)
    strengths = [strength(g) for g in groups]
    centres = [centre(g) for g in groups]
    view_sets = [{observations[i].view_id for i in g} for g in groups]
    by_strength = sorted(range(len(groups)), key=lambda i: strengths[i])
    for gi in by_strength:
        st = strengths[gi]
        if st[0] and st[1] > 1:
            continue
        obs = [observations[i] for i in groups[gi]]
        for hi in reversed(by_strength):
            if hi == gi or not alive[hi] or strengths[hi] <= st or view_sets[gi] & view_sets[hi]:
                continue
            if np.linalg.norm(centres[hi] - centres[gi]) > 0.03:
                continue
            if all(o.truncated for o in obs) or all(_in_box(centres[hi], o) for o in obs):
                groups[hi] = groups[hi] + groups[gi]
                view_sets[hi] |= view_sets[gi]
                alive[gi] = False
                break
    return [g for g, keep in zip(groups, alive, strict=True) if keep]


class _ViewGeometry:
    """The views of negative evidence with their inverse poses and, stacked, what screens them quickly."""

    def __init__(self, views: list[ViewRecord]) -> None:
        self.views = views
        self.T_camera_base = np.array([invert(v.T_base_camera) for v in views]).reshape(-1, 4, 4)  # [V, 4, 4]
        self.rotations, self.translations = self.T_camera_base[:, :3, :3], self.T_camera_base[:, :3, 3]
        k = [v.intrinsics for v in views]
        self.fx, self.fy = np.array([i.fx for i in k]), np.array([i.fy for i in k])
        self.cx, self.cy = np.array([i.cx for i in k]), np.array([i.cy for i in k])
        self.width, self.height = np.array([i.width for i in k], float), np.array([i.height for i in k], float)

    def maybe_in_view(self, position: FloatArray, margin: float) -> list[int]:
        """Indices of the views that may see ``position`` (base frame, m) in front of them and inside the
        image by ``margin`` (image fraction): a screen with 1 px and 1 mm to spare, decided exactly later."""
        p = self.rotations @ position + self.translations  # [V, 3]
        z = p[:, 2]
        safe = np.where(z > 0.1, z, 1.0)
        u, v = self.fx * p[:, 0] / safe + self.cx, self.fy * p[:, 1] / safe + self.cy
        mu, mv = margin * self.width - 1.0, margin * self.height - 1.0
        ok = (z > 0.149) & (z < 1.501) & (u >= mu) & (u <= self.width - mu) & (v >= mv) & (v <= self.height - mv)
        return np.flatnonzero(ok).tolist()


def _misses(
    position: FloatArray,
    axis: FloatArray,
    seen_views: set[int],
    geometry: _ViewGeometry,
    cfg: FusionConfig,
    detected_near: dict[int, FloatArray],
    sigma_m: float,
) -> int:
    """Views that should have detected a screw at ``position`` (base frame, m; fused sigma ``sigma_m``, m)
    and did not."""
    count = 0
    occlusion_m = max(cfg.miss_occlusion_min_m, cfg.miss_occlusion_m - cfg.miss_occlusion_sigma_gain * sigma_m)
    for i in geometry.maybe_in_view(position, cfg.miss_margin):
        view = geometry.views[i]
        if view.view_id in seen_views:
            continue
        k = view.intrinsics
        p = transform_points(geometry.T_camera_base[i], position)
        if not 0.15 < p[2] < 1.5:
            continue
        u, v = k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy
        mu, mv = cfg.miss_margin * k.width, cfg.miss_margin * k.height
        if not (mu <= u <= k.width - 1 - mu and mv <= v <= k.height - 1 - mv):
            continue
        if math.degrees(angle_between(view.T_base_camera[:3, 2], -axis)) > cfg.miss_max_angle_deg:
            continue
        near = detected_near.get(view.view_id)
        if (
            near is not None
            and len(near)
            and float(np.min(np.linalg.norm(near - position, axis=1))) < (cfg.miss_radius_m)
        ):
            continue  # that view detected something here; association, not detection, split them
        s = view.depth_stride
        r, c = int(round(v)) // s, int(round(u)) // s
        patch = np.asarray(view.depth_m[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2], dtype=float)
        valid = patch[patch > 0]
        if valid.size and float(np.median(valid)) < p[2] - occlusion_m:
            continue  # something is in front of it
        count += 1
    return count


def metric_box_size_m(obs: Observation) -> float | None:
    """Geometric mean of the box sides at the screw's depth, m (None without box or intrinsics)."""
    if obs.box_xyxy is None or obs.intrinsics is None:
        return None
    x1, y1, x2, y2 = obs.box_xyxy
    return float(np.sqrt(max(x2 - x1, 0.0) * max(y2 - y1, 0.0)) * obs.depth_m / obs.intrinsics.fx)


def _weights(obs: list[Observation], cfg: FusionConfig) -> FloatArray:
    """Inverse variances, lowered for boxes smaller than the group's largest (partly hidden screws) and
    for boxes whose raised part stands well above the group's median (something above the head)."""
    w = np.array([1.0 / observation_sigma_m(o, cfg) ** 2 for o in obs])
    sizes = [metric_box_size_m(o) for o in obs]
    known = [s for s in sizes if s is not None and s > 0]
    if known:
        biggest = max(known)
        w = w * np.array([1.0 if s is None else (s / biggest) ** cfg.size_power for s in sizes])
    return w * _tall_head_factors(obs, cfg)


def _tall_head_factors(obs: list[Observation], cfg: FusionConfig) -> FloatArray:
    """``cfg.tall_head_factor`` for observations whose head height exceeds the median of those that have
    one by more than ``cfg.tall_head_excess_m`` (needs two head heights), at most
    ``cfg.too_tall_screw_factor`` for hex_screw boxes taller than a screw can be and ``cfg.too_low_nut_factor``
    for hex_nut boxes lower than a nut can be, else 1."""
    heights = np.array([np.nan if o.head_height_m is None else o.head_height_m for o in obs], dtype=float)
    known = np.isfinite(heights)
    factors = np.ones(len(obs))
    if known.sum() >= 2:
        tall = known & (heights - float(np.median(heights[known])) > cfg.tall_head_excess_m)
        factors = np.where(tall, cfg.tall_head_factor, 1.0)
    misfit_caps = [
        (cfg.too_tall_screw_factor if o.class_name == "hex_screw" else cfg.too_low_nut_factor)
        if _height_misfits_class(o, cfg)
        else 1.0
        for o in obs
    ]
    return np.minimum(factors, misfit_caps)


def _height_misfits_class(obs: Observation, cfg: FusionConfig) -> bool:
    """A box seen within ``cfg.head_class_max_angle_deg`` of its axis whose raised part its class cannot
    have: a hex_screw higher than ``cfg.screw_max_head_height_m``, a hex_nut lower than
    ``cfg.nut_min_head_height_m``."""
    h = obs.head_height_m
    if h is None or obs.view_angle_deg > cfg.head_class_max_angle_deg:
        return False
    return (obs.class_name == "hex_screw" and h > cfg.screw_max_head_height_m) or (
        obs.class_name == "hex_nut" and h < cfg.nut_min_head_height_m
    )


def _consistent(obs: list[Observation], cfg: FusionConfig) -> list[Observation]:
    """The largest-weight subset of observations within half the association radius of one of them."""
    if len(obs) < 2:
        return obs
    pts = np.array([o.position_base_m for o in obs])
    w = _weights(obs, cfg)
    near = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2) <= cfg.associate_radius_m / 2
    support = near.astype(float) @ w + 1e-9 * near.sum(1)
    best = int(np.argmax(support))
    return [o for o, keep in zip(obs, near[best], strict=True) if keep]


def fuse(
    observations: list[Observation],
    config: FusionConfig | None = None,
    views: list[ViewRecord] | None = None,
    excused: Sequence[tuple[int, FloatArray]] = (),
) -> list[FusedScrew]:
    """Unique screws from all observations; ``views`` adds negative evidence to the confidence.
    ``excused`` (view id, position in the base frame, m) are detections kept out of the map that still
    count as "that view detected something here" (no miss).

    Observations up to ``max_view_angle_deg`` are fused; then screws that only steeper observations (up
    to ``steep_only_max_view_angle_deg``) saw whole (the others' boxes, if any, all unreliable) are added
    where no fused screw lies within the association radius.
    """
    cfg = config or FusionConfig()
    if cfg.use_verifier:
        observations = verified_observations(observations, cfg.verified_min_score)
    screws = _fuse_up_to(observations, cfg, views, excused)
    if cfg.steep_only_max_view_angle_deg <= cfg.max_view_angle_deg:
        return screws
    steep_cfg = replace(cfg, max_view_angle_deg=cfg.steep_only_max_view_angle_deg)
    return screws + [
        s
        for s in _fuse_up_to(observations, steep_cfg, views, excused)
        if _seen_well_only_steeply(s, cfg.max_view_angle_deg)
        and all(float(np.linalg.norm(s.position_base_m - k.position_base_m)) > cfg.associate_radius_m for k in screws)
    ]


def verified_observations(observations: list[Observation], min_score: float) -> list[Observation]:
    """Checked observations with the verifier's class and probability as class and score, without those
    it gives less than ``min_score``; unchecked ones as they are."""
    out = []
    for o in observations:
        if o.verified is None:
            out.append(o)
        elif o.verified[1] >= min_score:
            checked = replace(o, class_name=o.verified[0], score=float(o.verified[1]))
            # the pose, axis and position are the same: keep what the original has cached of them
            for name in _OBSERVATION_CACHE:
                if name in o.__dict__:
                    checked.__dict__[name] = o.__dict__[name]
            out.append(checked)
    return out


def _seen_well_only_steeply(screw: FusedScrew, max_view_angle_deg: float) -> bool:
    """Every box of ``screw`` within ``max_view_angle_deg`` is unreliable and some steeper one is not:
    a head under a busbar's edge, cut off in the views from above, whole from the side."""
    return all(o.truncated for o in screw.observations if o.view_angle_deg <= max_view_angle_deg) and any(
        not o.truncated for o in screw.observations if o.view_angle_deg > max_view_angle_deg
    )


def _fuse_up_to(
    observations: list[Observation],
    cfg: FusionConfig,
    views: list[ViewRecord] | None,
    excused: Sequence[tuple[int, FloatArray]] = (),
) -> list[FusedScrew]:
    """``fuse`` over the observations seen within ``cfg.max_view_angle_deg``."""
    steeper = [
        o for o in observations if cfg.max_view_angle_deg < o.view_angle_deg <= cfg.steep_only_max_view_angle_deg
    ]
    observations = [o for o in observations if o.view_angle_deg <= cfg.max_view_angle_deg]
    out: list[FusedScrew] = []
    per_view: dict[int, list[FloatArray]] = {}
    for o in observations:
        per_view.setdefault(o.view_id, []).append(np.asarray(o.position_base_m, dtype=float))
    for view_id, position in excused:
        per_view.setdefault(view_id, []).append(np.asarray(position, dtype=float))
    detected_near = {k: np.array(v) for k, v in per_view.items()}
    geometry = _ViewGeometry(views or [])
    for group in associate(observations, cfg):
        support = [observations[i] for i in group]
        obs = _consistent(support, cfg)  # position, class and axis from the consistent core
        w = _weights(obs, cfg)
        position = _weighted_position(obs, w)
        votes = _class_tally(obs, w.tolist(), [class_vote(o, cfg) for o in obs])
        cls = max(votes, key=lambda k: votes[k])
        share = votes[cls] / sum(votes.values())
        angles = [o.view_angle_deg for o in obs]
        full_angles = [a for a, o in zip(angles, obs, strict=True) if not o.truncated] or [90.0]
        # the axis of the best-aligned, untruncated fit (most plane inliers breaks ties)
        best = min(
            range(len(obs)), key=lambda i: (obs[i].truncated, round(angles[i], 1), -obs[i].plane_inliers)
        )
        axis = np.asarray(obs[best].axis_base, dtype=float)
        axis = axis / np.linalg.norm(axis)
        seen = {o.view_id for o in support}
        sigma_m = float(1.0 / math.sqrt(w.sum()))
        misses = _misses(position, axis, seen, geometry, cfg, detected_near, sigma_m) if views else 0
        confidence = _confidence(share, support, cls, misses, cfg)
        dropped_for_misses = confidence < cfg.min_confidence <= _confidence(share, support, cls, 0, cfg)
        if dropped_for_misses and cfg.relocate_missed and views:
            moved = _relocated(position, axis, cls, share, obs, support, steeper, geometry, cfg, detected_near)
            if moved is not None:  # the observations that now place it give its view angles
                position, sigma_m, support, misses, confidence, placing = moved
                seen = {o.view_id for o in support}
                angles = [o.view_angle_deg for o in placing]
                full_angles = [a for a, o in zip(angles, placing, strict=True) if not o.truncated] or [90.0]
        if confidence < cfg.min_confidence:
            continue
        if all(o.truncated for o in support) and (
            len(seen) < cfg.min_views_all_unreliable or misses > cfg.all_unreliable_max_misses
        ):
            continue
        if _weak(support, sigma_m, cfg):
            continue
        if cls == "hex_screw" and _every_box_taller_than(support, cfg.screw_entry_max_head_height_m):
            continue
        out.append(
            FusedScrew(
                position_base_m=position,
                axis_base=axis,
                class_name=cls,
                confidence=float(confidence),
                views=len(seen),
                sigma_m=sigma_m,
                best_view_angle_deg=float(min(angles)),
                aligned=bool(min(full_angles) <= cfg.aligned_angle_deg),
                misses=misses,
                observations=support,
            )
        )
    return drop_close_duplicates(out, cfg.final_duplicate_radius_m)


class _Relocation(NamedTuple):
    position: FloatArray  # [3] the new position, base frame, m
    sigma_m: float  # its 1-sigma, m
    support: list[Observation]  # the screw's observations with the group that places it
    misses: int  # at the new position
    confidence: float
    placing: list[Observation]  # the group that places it


def _weighted_position(obs: Sequence[Observation], weights: FloatArray) -> FloatArray:
    """The ``weights``-weighted mean of the observations' positions, base frame, m."""
    return (weights[:, None] * np.array([o.position_base_m for o in obs])).sum(0) / weights.sum()


def _confidence(share: float, support: list[Observation], cls: str, misses: int, cfg: FusionConfig) -> float:
    """Vote ``share`` x noisy-OR of the ``cls`` scores x (views + 1) / (views + 1 + counted misses)."""
    views = len({o.view_id for o in support})
    counted = 0 if misses and _seen_clearly(support, views, cfg) else misses
    noisy_or = 1.0 - float(np.prod([1.0 - min(max(o.score, 0.0), 1.0) for o in support if o.class_name == cls]))
    # one pseudo-hit: a single miss (hidden behind a thin part) does not halve the confidence
    return share * noisy_or * (views + 1) / (views + 1 + counted)


def _relocated(
    position: FloatArray,
    axis: FloatArray,
    cls: str,
    share: float,
    core: list[Observation],
    support: list[Observation],
    steeper: list[Observation],
    geometry: _ViewGeometry,
    cfg: FusionConfig,
    detected_near: dict[int, FloatArray],
) -> _Relocation | None:
    """``position`` (base frame, m) moved onto the heaviest consistent group of the other observations of
    class ``cls`` within the association radius (the group's ``support`` outside its ``core``, and
    ``steeper`` ones) whose position keeps the confidence at ``cfg.min_confidence``, or None. The class
    ``share`` of the vote and the ``axis`` (base frame) stay the core's: its plane fits are the best-aligned."""
    in_core, in_support = {id(o) for o in core}, {id(o) for o in support}
    others = [o for o in support if id(o) not in in_core and o.class_name == cls] + [
        o
        for o in steeper
        if o.class_name == cls and float(np.linalg.norm(o.position_base_m - position)) < cfg.associate_radius_m
    ]
    while others:
        alternative = _consistent(others, cfg)
        w = _weights(alternative, cfg)
        moved = _weighted_position(alternative, w)
        if float(np.linalg.norm(moved - position)) >= cfg.associate_radius_m / 2:
            with_it = support + [o for o in alternative if id(o) not in in_support]
            sigma_m = float(1.0 / math.sqrt(w.sum()))
            misses = _misses(moved, axis, {o.view_id for o in with_it}, geometry, cfg, detected_near, sigma_m)
            confidence = _confidence(share, with_it, cls, misses, cfg)
            if confidence >= cfg.min_confidence:
                return _Relocation(moved, sigma_m, with_it, misses, confidence, alternative)
        taken = {id(o) for o in alternative}
        others = [o for o in others if id(o) not in taken]
    return None


def _seen_clearly(support: list[Observation], views: int, cfg: FusionConfig) -> bool:
    """Enough views, and one near-aligned whole box scoring high: misses do not count against it."""
    if cfg.miss_exempt_min_views <= 0 or views < cfg.miss_exempt_min_views:
        return False
    return any(
        not o.truncated and o.view_angle_deg <= cfg.miss_exempt_max_angle_deg and o.score >= cfg.miss_exempt_min_score
        for o in support
    )


def drop_close_duplicates(screws: list[FusedScrew], radius_m: float) -> list[FusedScrew]:
    """``screws`` without those that have a screw of the same class closer than ``radius_m`` (m) whose
    position is more certain (smaller ``sigma_m``; equal: more confident); the order is kept. 0 keeps all.

    Which of two duplicates is the screw is a question of position, so the position's certainty decides
    (the aligned view's entry), not the detector's confidence."""
    if radius_m <= 0:
        return screws
    kept: list[int] = []
    for i in sorted(range(len(screws)), key=lambda i: (screws[i].sigma_m, -screws[i].confidence)):
        s = screws[i]
        if not any(
            screws[k].class_name == s.class_name
            and float(np.linalg.norm(screws[k].position_base_m - s.position_base_m)) < radius_m
            for k in kept
        ):
            kept.append(i)
    return [screws[i] for i in sorted(kept)]


def _weak(support: list[Observation], sigma_m: float, cfg: FusionConfig) -> bool:
    """Detections weak on average, placed no better than ``weak_max_sigma_m``: many weak boxes, not a screw.

    A detection at least ``weak_mean_score`` from a confirmation view (``mapping.confirm``) clears the
    sighting: that view was aimed at it, closer, to test exactly this.
    """
    if any(o.source == "confirm" and o.score >= cfg.weak_mean_score for o in support):
        return False
    return float(np.mean([o.score for o in support])) < cfg.weak_mean_score and sigma_m > cfg.weak_max_sigma_m


def _every_box_taller_than(support: list[Observation], max_head_height_m: float) -> bool:
    """Every box with depth on its raised part reads higher than ``max_head_height_m`` (m); False when none has
    depth there."""
    heights = [o.head_height_m for o in support if o.head_height_m is not None]
    return bool(heights) and min(heights) > max_head_height_m
