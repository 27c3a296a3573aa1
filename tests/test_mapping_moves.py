"""The mapper without a simulator: its way back to the start pose when the direct move is refused, and
which sightings it aligns with."""

from __future__ import annotations

import numpy as np
import pytest

from activescrew.geometry.transforms import invert, rotation_angle
from activescrew.hardware.interfaces import CollisionError, MoveResult
from activescrew.hardware.safety import SafetyLimits
from activescrew.mapping.plan import ScanPlan
from activescrew.mapping.scan import MapConfig, PackMapper
from activescrew.sim import ur10e
from activescrew.sim.config import default_T_flange_camera

from .active_fakes import FakeArm
from .test_mapping_fusion import K, obs

POST_XY = np.array([0.05, 0.05])  # a vertical post the arm must keep 3 cm away from, base frame, m


def _segment_distance_xy(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    d = b - a
    t = 0.0 if not d.any() else float(np.clip((p - a) @ d / (d @ d), 0.0, 1.0))
    return float(np.linalg.norm(a + t * d - p))


class PostArm(FakeArm):
    """Refuses any step whose straight path passes within 3 cm of the post, without moving."""

    def move_to(self, T_base_tcp: np.ndarray) -> MoveResult:
        command = self.limits.limit_step(self._T, T_base_tcp)
        if _segment_distance_xy(self._T[:2, 3], command[:2, 3], POST_XY) < 0.03:
            raise CollisionError("the step would hit the post")
        return super().move_to(T_base_tcp)


def _at(x: float, y: float, z: float = 0.5) -> np.ndarray:
    T = np.diag([1.0, -1.0, -1.0, 1.0])  # looking down
    T[:3, 3] = [x, y, z]
    return T


def _mapper(config: MapConfig | None = None) -> tuple[PackMapper, PostArm]:
    arm = PostArm(_at(0.0, 0.0), SafetyLimits())
    plan = ScanPlan(viewpoints=[], base_positions=[np.eye(4)], tiles=[])
    mapper = PackMapper(None, None, arm, plan, config, reachable=lambda T: True)  # type: ignore[arg-type]
    return mapper, arm


def test_refused_way_home_steps_back_along_the_path_taken() -> None:
    mapper, arm = _mapper()
    # out along x, then along y: both legs pass the post at 5 cm; the straight way back passes over it
    assert mapper._move_direct(_at(0.1, 0.0)) is None
    assert mapper._move_direct(_at(0.1, 0.1)) is None
    assert mapper._move_direct(_at(0.0, 0.0)) is not None
    np.testing.assert_allclose(arm.tcp_pose(), _at(0.1, 0.1), atol=1e-9)  # refused where it stood
    assert mapper._go_home() is None
    np.testing.assert_allclose(arm.tcp_pose(), _at(0.0, 0.0), atol=1e-9)
    # it went back through (0.1, 0): every command stayed 3 cm clear of the post
    legs = zip(arm.commands, arm.commands[1:], strict=False)
    assert all(_segment_distance_xy(a[:2, 3], b[:2, 3], POST_XY) >= 0.03 for a, b in legs)
    assert any(np.allclose(c[:3, 3], [0.1, 0.0, 0.5]) for c in arm.commands[4:])
    assert mapper.meter.trail == []  # home again: nothing left to retrace


def test_without_a_recorded_path_the_refusal_is_reported() -> None:
    mapper, arm = _mapper()
    assert mapper._move_direct(_at(0.1, 0.0)) is None
    assert mapper._move_direct(_at(0.1, 0.1)) is None
    mapper.meter.trail.clear()  # as after a base change: the steps taken no longer lead home
    error = mapper._go_home()
    assert error is not None and "post" in error
    np.testing.assert_allclose(arm.tcp_pose(), _at(0.1, 0.1), atol=1e-9)


def test_a_screw_seen_only_steeply_is_mapped_but_not_aligned_with() -> None:
    """Its aligned view would not see it: the part beside it that hid it from every other view is in the way."""
    mapper, _ = _mapper()
    p = np.array([0.5, 0.0, 0.1])
    mapper.observations.append(obs(p, 0, cls="hex_nut", tilt=60.0))
    assert mapper._fuse(negative_evidence=False) == []  # while scanning: nothing to align with
    mapped = mapper._fuse()
    assert len(mapped) == 1 and mapped[0].needs_revisit
    np.testing.assert_allclose(mapped[0].position_base_m, p)


class IKArm(FakeArm):
    """FakeArm whose joints are the UR10e IK solution nearest its last joints."""

    def __init__(self, T_base_tcp: np.ndarray, limits: SafetyLimits, T_tcp_camera: np.ndarray) -> None:
        super().__init__(T_base_tcp, limits, T_tcp_camera)
        self._q = ur10e.inverse(T_base_tcp)[0]

    def joint_positions(self) -> np.ndarray:
        solution = ur10e.ik_closest(self._T, self._q)
        assert solution is not None
        self._q = np.asarray(solution)
        return self._q.copy()


def _rolled_view(T_camera: np.ndarray, dx: float, roll_deg: float) -> np.ndarray:
    a = np.radians(roll_deg)
    R = np.eye(4)
    R[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T = T_camera @ R
    T[0, 3] += dx
    return T


def test_a_view_rolled_almost_half_a_turn_is_taken_rolled_back_by_half_a_turn() -> None:
    T_tcp_camera = default_T_flange_camera()
    T_camera = _at(0.6, 0.0)
    arm = IKArm(T_camera @ invert(T_tcp_camera), SafetyLimits(), T_tcp_camera)
    plan = ScanPlan(viewpoints=[], base_positions=[np.eye(4)], tiles=[])
    mapper = PackMapper(None, None, arm, plan, None, reachable=lambda T: True)  # type: ignore[arg-type]
    far = _rolled_view(T_camera, 0.1, 170.0)
    chosen = mapper._least_turn(far)
    # the same image footprint: same position and optical axis, the roll 180 deg away
    np.testing.assert_allclose(chosen[:3, 3], far[:3, 3])
    np.testing.assert_allclose(chosen[:3, 2], far[:3, 2], atol=1e-12)
    np.testing.assert_allclose(chosen[:3, 0], -far[:3, 0], atol=1e-12)
    assert np.degrees(rotation_angle(T_camera, chosen)) < 15.0
    near = _rolled_view(T_camera, 0.1, 10.0)
    np.testing.assert_allclose(mapper._least_turn(near), near)
    # off, or when the rolled view is unreachable, the view stays as planned
    off = PackMapper(None, None, arm, plan, MapConfig(least_turn_roll=False), reachable=lambda T: True)  # type: ignore[arg-type]
    np.testing.assert_allclose(off._least_turn(far), far)
    blocked = PackMapper(None, None, arm, plan, None, reachable=lambda T: bool(np.allclose(T, far)))  # type: ignore[arg-type]
    np.testing.assert_allclose(blocked._least_turn(far), far)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"cluster_angle_deg": -1.0},
        {"cluster_angle_deg": 200.0},
        {"attempted_radius_m": -0.015},
        {"border_px": -2.0},
        {"box_centre_height": 1.5},
        {"max_box_aspect": 0.0},
        {"depth_check_m": -0.01},
        {"retreat_m": -0.2},
        # refused only by the unscrewing order, after the whole scan, until this check
        {"turn_cost_m_per_rad": -0.2},
    ],
)
def test_nonsense_map_settings_are_refused_before_the_arm_moves(kwargs) -> None:
    with pytest.raises(ValueError, match="MapConfig"):
        MapConfig(**kwargs)


def test_look_past_views_are_chosen_within_the_cells_standoff_limit(monkeypatch) -> None:
    from activescrew.mapping import scan
    from activescrew.mapping.fusion import ViewRecord
    from activescrew.mapping.plan import SurfacePatch

    asked: list[float] = []

    def choose(*args, **kwargs):
        asked.append(kwargs.get("min_standoff_m", 0.0))
        return None

    monkeypatch.setattr(scan, "next_look_past_view", choose)
    limits = SafetyLimits(min_standoff_m=0.25)
    tile = SurfacePatch("cover", np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), (0.1, 0.1))
    plan = ScanPlan(viewpoints=[], base_positions=[np.eye(4)], tiles=[tile])
    mapper = PackMapper(None, None, PostArm(_at(0.0, 0.0), limits), plan, None, limits, reachable=lambda T: True)  # type: ignore[arg-type]
    mapper.view_records.append(ViewRecord(0, _at(0.0, 0.0), K, np.zeros((120, 160), np.float32), 4))
    assert mapper._look_past() == 0
    assert asked == [0.25]
