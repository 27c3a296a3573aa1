"""Confirmation views: which sightings get a second, closer look, and from where."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from activescrew.active.records import Detections2D
from activescrew.geometry.transforms import angle_between, look_along
from activescrew.hardware.interfaces import RGBDFrame
from activescrew.hardware.safety import SafetyLimits
from activescrew.mapping.confirm import ConfirmConfig, confirmation_candidates, confirmation_pose
from activescrew.mapping.fusion import FusedScrew, FusionConfig, fuse
from activescrew.mapping.plan import ScanPlan
from activescrew.mapping.scan import MapConfig, PackMapper

from .active_fakes import FakeArm
from .test_mapping_fusion import K, obs


def _screw(p, observations, misses=0) -> FusedScrew:
    return FusedScrew(
        position_base_m=np.asarray(p, float), axis_base=np.array([0.0, 0.0, 1.0]), class_name="hex_screw",
        confidence=0.3, views=len(observations), sigma_m=0.003, best_view_angle_deg=60.0, aligned=False,
        misses=misses, observations=observations,
    )


def test_only_weak_sightings_the_map_lacks_and_few_views_missed_are_candidates():
    mapped_p = np.array([0.5, 0.0, 0.1])
    mapped = [_screw(mapped_p, [obs(mapped_p, 0)])]
    weak = _screw([0.6, 0.0, 0.1], [obs([0.6, 0.0, 0.1], 1, tilt=60.0, score=0.4)], misses=2)
    missed = _screw([0.7, 0.0, 0.1], [obs([0.7, 0.0, 0.1], 1, tilt=60.0, score=0.4)], misses=3)
    duplicate = _screw(mapped_p + [0.006, 0.0, 0.0], [obs(mapped_p, 2, tilt=30.0, score=0.3)])
    unfiltered = [*mapped, weak, missed, duplicate]
    assert confirmation_candidates(unfiltered, mapped, ConfirmConfig()) == [weak]
    assert confirmation_candidates(unfiltered, mapped, ConfirmConfig(max_misses=3)) == [weak, missed]
    assert confirmation_candidates(unfiltered, mapped, ConfirmConfig(duplicate_radius_m=0.005)) == [weak, duplicate]
    assert confirmation_candidates(unfiltered, [], ConfirmConfig()) == unfiltered[:2] + [duplicate]


def test_a_single_weak_steep_sighting_is_a_candidate_of_the_fused_map():
    p = np.array([0.6, 0.1, 0.12])
    observations = [obs(p, 0, tilt=60.0, score=0.4)]  # one steep box, score 0.4: below the map's 0.5
    cfg = FusionConfig()
    assert fuse(observations, cfg) == []
    unfiltered = fuse(observations, replace(cfg, min_confidence=0.0, min_views_all_unreliable=1, weak_mean_score=0.0))
    assert [len(s.observations) for s in confirmation_candidates(unfiltered, [], ConfirmConfig())] == [1]


@pytest.mark.parametrize("tilt", [0.0, 40.0, 62.0])
def test_the_pose_looks_at_the_screw_closer_from_its_best_detection(tilt):
    p = np.array([0.6, 0.1, 0.12])
    best = obs(p, 0, tilt=tilt, azimuth=30.0, score=0.6)
    other = obs(p, 1, tilt=20.0, azimuth=200.0, score=0.3)
    T = confirmation_pose(_screw(p, [other, best]), 0.2, min_surface_distance_m=0.12)
    # 0.2 m away, or further where that would bring the camera within 0.12 m of the surface
    expected = max(0.2, 0.12 / np.cos(np.radians(tilt)))
    assert np.linalg.norm(T[:3, 3] - p) == pytest.approx(expected)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    # the optical axis points at the screw, from where the best detection's camera stood
    np.testing.assert_allclose(T[:3, 2], (p - T[:3, 3]) / expected, atol=1e-9)
    assert np.degrees(angle_between(T[:3, 2], best.T_base_camera[:3, 2])) < 1e-6
    # ...with that camera's roll: image up is the same
    assert np.degrees(angle_between(T[:3, 1], best.T_base_camera[:3, 1])) < 1e-6


def test_the_pose_prefers_a_detection_that_fusion_uses():
    p = np.array([0.6, 0.1, 0.12])
    steep = obs(p, 0, tilt=62.0, score=0.7)
    fused = obs(p, 1, tilt=30.0, azimuth=90.0, score=0.4)
    screw = _screw(p, [steep, fused])
    for limit, chosen in ((90.0, steep), (52.0, fused)):
        T = confirmation_pose(screw, 0.3, fused_view_angle_deg=limit)
        assert np.degrees(angle_between(T[:3, 2], chosen.T_base_camera[:3, 2])) < 1e-6
    only_steep = _screw(p, [steep])
    T = confirmation_pose(only_steep, 0.3, fused_view_angle_deg=52.0)  # none within 52 deg: the steep one
    assert np.degrees(angle_between(T[:3, 2], steep.T_base_camera[:3, 2])) < 1e-6


def test_bad_settings_are_refused():
    for bad in ({"views": -1}, {"max_misses": -1}, {"standoff_m": 0.0}, {"duplicate_radius_m": -0.1},
                {"standoff_margin_m": -0.01}, {"fused_view_angle_deg": 0.0}, {"fused_view_angle_deg": 95.0}):
        with pytest.raises(ValueError, match="ConfirmConfig"):
            ConfirmConfig(**bad)


def test_a_confirmation_detection_clears_the_weak_score_rule():
    p = np.array([0.6, 0.1, 0.12])
    weak = [obs(p, 0, tilt=60.0, score=0.3), obs(p, 1, tilt=62.0, azimuth=20.0, score=0.45)]
    assert fuse(weak) == []  # mean score under 0.5, placed no better than 1 mm
    again = obs(p, 2, tilt=60.0, azimuth=10.0, score=0.55)
    assert fuse([*weak, again]) == []  # one more box of the same kind: still weak on average
    confirmed = fuse([*weak, replace(again, source="confirm")])
    assert len(confirmed) == 1 and np.linalg.norm(confirmed[0].position_base_m - p) < 1e-3
    assert fuse([*weak, replace(again, source="confirm", score=0.45)]) == []  # a weak second look clears nothing


class _BlankCamera:
    """A flat table 0.28 m in front of wherever the camera is; the detector below finds nothing on it."""

    def __init__(self) -> None:
        self.intrinsics = K

    def read(self) -> RGBDFrame:
        return RGBDFrame(rgb=np.zeros((K.height, K.width, 3), np.uint8),
                         depth_m=np.full((K.height, K.width), 0.28, np.float32), intrinsics=K)


class _NoBoxes:
    def detect(self, image: np.ndarray) -> Detections2D:
        return Detections2D(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64), [])


def test_the_mapper_takes_a_closer_view_of_a_weak_sighting_and_not_of_a_missed_one():
    start = look_along(np.array([0.0, 0.0, 1.0]), np.array([0.4, 0.0, 0.1]), 0.4, np.array([1.0, 0.0, 0.0]))
    arm = FakeArm(start, SafetyLimits())
    plan = ScanPlan(viewpoints=[], base_positions=[np.eye(4)], tiles=[])
    config = MapConfig(confirm=ConfirmConfig(views=2, standoff_m=0.2))
    mapper = PackMapper(_NoBoxes(), _BlankCamera(), arm, plan, config, reachable=lambda T: True)  # type: ignore[arg-type]
    p = np.array([0.5, 0.05, 0.1])
    mapper.observations.append(obs(p, 0, tilt=60.0, azimuth=45.0, score=0.4))
    assert mapper._confirm() == 1
    assert [v["phase"] for v in mapper.views] == ["confirm"]
    T = arm.camera_pose()
    assert np.degrees(angle_between(T[:3, 2], p - T[:3, 3])) < 1e-3
    # 0.2 m along a ray 60 deg off the axis is 0.1 m from the surface: it stops 0.16 m from it instead
    assert (T[:3, 3] - p)[2] == pytest.approx(SafetyLimits().min_standoff_m + 0.01, abs=1e-6)
    assert mapper.meter.motion_s["confirm"] > 0 and mapper.meter.motion_s["scan"] == 0
    # the view found nothing: a sighting seen 60 deg off its axis gains no miss from it, and stays unmapped
    assert mapper._fuse() == []
    # a sighting that three views should have detected and did not gets no confirmation view
    missed = _screw(p, [obs(p, 0, tilt=60.0, azimuth=45.0, score=0.4)], misses=3)

    def fused(observations, cfg, views=None, excused=()):  # the map without its rules has it; the map does not
        return [missed] if cfg.min_confidence == 0.0 else []

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("activescrew.mapping.scan.fuse", fused)
        assert mapper._confirm() == 0
        missed = replace(missed, misses=2)
        assert mapper._confirm() == 1
