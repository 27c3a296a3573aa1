import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from activescrew.active.config import ActiveLoopConfig
from activescrew.active.loop import ActiveScrewDetector
from activescrew.geometry.transforms import angle_between, look_along, make_transform, rotation_angle
from activescrew.hardware.interfaces import CollisionError, UnreachablePose
from activescrew.hardware.safety import SafetyLimits
from tests.active_fakes import FakeArm, FakeCamera, SceneDetector, oblique_setup


def run_loop(scene, arm, camera=None, detector=None, config=None, limits=None):
    camera = camera or FakeCamera(scene, arm)
    detector = detector or SceneDetector(scene, arm)
    loop = ActiveScrewDetector(detector, camera, arm, config or ActiveLoopConfig(), limits or arm.limits)
    return loop.run()


@pytest.mark.parametrize(("tilt", "view"), [(0.0, 30.0), (35.0, 45.0), (60.0, 25.0)])
def test_loop_aligns_with_the_surface_normal(tilt, view):
    scene, arm = oblique_setup(tilt, view)
    result = run_loop(scene, arm)
    assert result.outcome == "converged", result.message
    assert len(result.iterations) <= 3
    final_z = result.post_T_base_camera[:3, 2]
    assert np.degrees(angle_between(final_z, -scene.normal)) < 1.0
    # the first estimate saw the view angle; the last one is within tolerance
    assert result.iterations[0].angle_error_deg > 10
    assert result.iterations[-1].angle_error_deg < 1.0
    # every screw in the aligned view is localised at its top centre
    assert len(result.screws) >= 2
    for screw in result.screws:
        nearest = min(scene.screws, key=lambda c: np.linalg.norm(c - screw.position_base_m))
        top = nearest + scene.height_m * scene.normal
        assert np.linalg.norm(screw.position_base_m - top) < 0.0015
        assert np.degrees(angle_between(screw.axis_base, scene.normal)) < 1.0
    json_doc = result.to_json()
    assert json_doc["converged"] is True and json_doc["outcome"] == "converged"
    assert {"angle_error_deg", "normal_camera", "T_base_camera", "inliers", "ms"} <= set(json_doc["iterations"][0])
    assert {"class", "score", "box_xyxy", "position_base_m", "axis_base"} <= set(json_doc["screws"][0])


def test_target_is_the_screw_nearest_the_camera():
    scene, arm = oblique_setup(0.0, 40.0)
    result = run_loop(scene, arm, config=ActiveLoopConfig(max_iterations=1))
    first = result.iterations[0]
    T_camera_base = np.linalg.inv(first.T_base_camera)
    depths = [(T_camera_base[:3, :3] @ c + T_camera_base[:3, 3])[2] for c in scene.screws]
    chosen = first.target_position_base_m
    nearest = scene.screws[int(np.argmin(depths))]
    assert np.linalg.norm(chosen - nearest) < 0.01


def test_no_detections_backs_off_then_reports_no_screws():
    scene, arm = oblique_setup()
    start = arm.tcp_pose()
    detector = SceneDetector(scene, arm, empty=True)
    result = run_loop(scene, arm, detector=detector, config=ActiveLoopConfig(no_screw_backoffs=1))
    assert result.outcome == "no_screws" and result.screws == []
    assert detector.calls == 2
    # one back-off along -z of the camera, then nothing
    moved = arm.tcp_pose()[:3, 3] - start[:3, 3]
    assert np.linalg.norm(moved) == pytest.approx(0.10, abs=1e-6)
    assert np.dot(moved, start[:3, 2]) == pytest.approx(-0.10, abs=1e-6)


@pytest.mark.parametrize(
    "corrupt", [lambda d: np.zeros_like(d), lambda d: np.full_like(d, np.nan)], ids=["zero", "nan"]
)
def test_missing_depth_reports_too_few_background_points_without_moving(corrupt):
    scene, arm = oblique_setup()
    camera = FakeCamera(scene, arm, depth_override=corrupt)
    result = run_loop(scene, arm, camera=camera)
    assert result.outcome == "too_few_background_points"
    assert "margins tried: [10, 20, 40]" in result.message
    assert arm.commands == []


def test_box_at_the_image_border_is_handled():
    scene, arm = oblique_setup(20.0, 35.0)
    scene.screws = scene.screws[:1]
    # shift the camera so the only screw is cut by the left edge of the image
    T = arm.tcp_pose()
    T[:3, 3] += T[:3, 0] * 0.21
    arm._T = T
    result = run_loop(scene, arm)
    first_box = result.iterations[0].detections.boxes_xyxy[0]
    assert first_box[0] == 0.0 and first_box[2] < 10
    assert result.outcome == "converged", result.message
    assert result.iterations[-1].centre_error_px < 12


def test_move_refused_by_safety_limits_aborts_and_sends_nothing_more():
    # the start view is at y = -0.28 m, the aligned pose at y = 0: outside this workspace
    limits = SafetyLimits(workspace_min_m=(0.0, -0.5, 0.05), workspace_max_m=(1.0, -0.1, 1.0))
    scene, arm = oblique_setup(35.0, 45.0, limits=limits)
    strict = ActiveLoopConfig(partial_alignment_fractions=(), refused_pose_rolls_deg=())
    result = run_loop(scene, arm, limits=limits, config=strict)
    assert result.outcome == "unsafe_motion"
    assert "workspace" in result.message or "outside" in result.message
    assert arm.stops == 1
    sent = len(arm.commands)
    assert sent <= 1  # the refused move raised before or at its first step
    for T in arm.commands:
        assert np.all(T[:3, 3] <= np.array(limits.workspace_max_m) + 1e-9)


def test_an_aligned_pose_out_of_the_workspace_turns_part_of_the_way_and_post_detects_from_there(tmp_path):
    limits = SafetyLimits(workspace_min_m=(0.0, -0.5, 0.05), workspace_max_m=(1.0, -0.1, 1.0))
    scene, arm = oblique_setup(35.0, 45.0, limits=limits)
    result = run_loop(scene, arm, limits=limits)
    assert result.outcome == "partially_aligned", result.message
    assert not result.converged and "off the normal" in result.message
    fractions = [r.alignment_fraction for r in result.iterations if r.alignment_fraction is not None]
    assert fractions and all(0 < f < 1 for f in fractions)
    for T in arm.commands:
        assert np.all(T[:3, 3] <= np.array(limits.workspace_max_m) + 1e-9)
    # nearer the normal than at the start, and the post-detection localised screws from there
    first, last = result.iterations[0].angle_error_deg, result.iterations[-1].angle_error_deg
    truth_last = np.degrees(angle_between(result.post_T_base_camera[:3, 2], -scene.normal))
    assert last < first - 10 and abs(truth_last - last) < 1.0
    assert result.screws and result.post_frame is result.iterations[-1].frame
    assert result.to_json()["iterations"][0]["alignment_fraction"] == fractions[0]
    # the report says why the views stop short of the normal
    from activescrew.active.commands import summarise
    from activescrew.active.report import write_report

    html = write_report(result, tmp_path, summarise(result, None, "scene double")).read_text()
    assert "partially_aligned" in html and f"turned {100 * fractions[0]:.0f} % of the way" in html


def test_a_refused_aligned_pose_is_tried_with_the_camera_rolled_over():
    # a vertical wall; the camera hangs 75 mm beside the flange (as on the cell's bracket), so with
    # image up the flange is below the camera, and every aligned pose puts it below z = 0.30 m
    limits = SafetyLimits(workspace_min_m=(-0.9, -0.9, 0.30))
    scene, _ = oblique_setup(90.0, 40.0)
    T_tcp_camera = make_transform(translation=[0.0, -0.075, 0.0])
    direction = np.cos(np.radians(40)) * scene.normal + np.sin(np.radians(40)) * np.array([0.0, 0.0, 1.0])
    T_start = look_along(direction, scene.point + 0.006 * scene.normal, 0.4, up_hint=[0, 0, 1.0])
    outcomes = {}
    for rolls in ((180.0,), ()):
        arm = FakeArm(T_start @ np.linalg.inv(T_tcp_camera), limits, T_tcp_camera)
        result = run_loop(scene, arm, limits=limits, config=ActiveLoopConfig(refused_pose_rolls_deg=rolls))
        outcomes[rolls] = result.outcome
        assert all(T[2, 3] >= 0.30 - 1e-9 for T in arm.commands)
        if rolls:
            assert result.outcome == "converged", result.message
            # image down now points up: the flange is above the camera
            assert T_start[2, 1] < -0.5 and result.post_T_base_camera[2, 1] > 0.9
    assert outcomes[()] != "converged"


class _ArmThatCannotReachFarX(FakeArm):
    """Refuses (before moving) any TCP target beyond x = 0.48 m, as an IK that has no solution there."""

    def __init__(self, *args):
        super().__init__(*args)
        self.targets = []  # targets of the commands sent

    def move_to(self, T_base_tcp):
        if T_base_tcp[0, 3] > 0.48:
            raise UnreachablePose(f"no IK solution at x = {T_base_tcp[0, 3]:.3f} m")
        self.targets.append(T_base_tcp.copy())
        return super().move_to(T_base_tcp)


def test_a_refused_first_pose_aligns_with_the_next_nearest_screw_instead():
    # flat plate, screws at x = 0.50 (b_min, in the image centre), 0.46 and 0.50 (y = 0.035); only
    # the pose over the second one can be reached
    for fallbacks, outcome in ((2, "converged"), (0, "unreachable")):
        scene, fake = oblique_setup(0.0, 40.0)
        arm = _ArmThatCannotReachFarX(fake.tcp_pose(), fake.limits)
        result = run_loop(scene, arm, config=ActiveLoopConfig(target_fallbacks=fallbacks))
        assert result.outcome == outcome, result.message
        assert all(T[0, 3] <= 0.48 for T in arm.targets)
    assert np.linalg.norm(run_target(result) - scene.screws[0]) < 0.015  # the strict run stopped at b_min
    scene, fake = oblique_setup(0.0, 40.0)
    arm = _ArmThatCannotReachFarX(fake.tcp_pose(), fake.limits)
    result = run_loop(scene, arm)
    assert np.linalg.norm(run_target(result) - scene.screws[1]) < 0.015
    assert arm.commands


def _in_the_obstacle(T):
    return T[0, 3] > 0.475 and T[1, 3] > -0.05


class _ArmThatCollidesNearTheFirstScrew(FakeArm):
    """Refuses (CollisionError) the capped step that would enter a region above b_min: a collision
    found only partway along the move over it (the start view is outside the region)."""

    def move_to(self, T_base_tcp):
        command = self.limits.limit_step(self._T, T_base_tcp)
        if _in_the_obstacle(command):
            raise CollisionError(f"move refused: wrist would touch the pack at {command[:3, 3].round(3)} m")
        return super().move_to(T_base_tcp)


def test_a_move_refused_midway_goes_back_and_tries_the_next_screw():
    small_steps = SafetyLimits(max_step_translation_m=0.01)
    for retrace, outcome in ((True, "converged"), (False, "collision")):
        scene, fake = oblique_setup(0.0, 40.0, limits=small_steps)
        start = fake.tcp_pose()
        arm = _ArmThatCollidesNearTheFirstScrew(start, small_steps)
        config = ActiveLoopConfig(
            retrace_refused_moves=retrace, partial_alignment_fractions=(), refused_pose_rolls_deg=()
        )
        result = run_loop(scene, arm, config=config, limits=small_steps)
        assert result.outcome == outcome, result.message
        assert not any(_in_the_obstacle(T) for T in arm.commands)
        if retrace:
            # back at the start pose before the next-nearest screw's move
            assert any(np.allclose(T, start, atol=1e-9) for T in arm.commands)
            assert np.linalg.norm(run_target(result) - scene.screws[1]) < 0.015
        else:
            assert not np.allclose(arm.tcp_pose(), start)  # stopped where the refusal came
            assert len(arm.commands) > 1


@pytest.mark.parametrize(("tilt", "view"), [(0.0, 40.0), (35.0, 45.0)])
def test_a_first_target_without_a_raised_head_is_passed_over(tilt, view):
    # screw 0, b_min, is a printed disk level with the plane: Otsu splits it, but it is no fastener
    for height_range, expected in (((0.0, 1.0), 0), (ActiveLoopConfig().head_height_range_m, 1)):
        scene, arm = oblique_setup(tilt, view)
        scene.flat = (0,)
        result = run_loop(scene, arm, config=ActiveLoopConfig(head_height_range_m=height_range))
        assert result.outcome == "converged", result.message
        top = scene.screws[expected] + scene._height(expected) * scene.normal
        assert np.linalg.norm(run_target(result) - top) < 0.002


def run_target(result):
    return result.iterations[-1].target_position_base_m


def test_camera_that_stops_delivering_frames_aborts_safely():
    scene, arm = oblique_setup()
    camera = FakeCamera(scene, arm, fail_after=1)
    result = run_loop(scene, arm, camera=camera, config=ActiveLoopConfig(frame_retries=2))
    assert result.outcome == "camera_failed"
    assert camera.reads == 1 + 3  # the first frame, then three failed reads
    commands_before_abort = len(arm.commands)
    assert commands_before_abort > 0  # it moved once after the first frame ...
    assert arm.stops == 1  # ... then stopped and sent nothing more
    assert len(result.iterations) == 1


def test_standoff_below_the_safety_minimum_is_refused():
    scene, arm = oblique_setup()
    result = run_loop(scene, arm, config=ActiveLoopConfig(standoff_m=0.05))
    assert result.outcome == "unsafe_motion"
    assert arm.commands == []


@settings(max_examples=16, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    tilt=st.floats(0.0, 60.0),
    view=st.floats(20.0, 60.0),
    standoff=st.floats(0.1, 0.6),
    seed=st.integers(0, 1000),
    y_max=st.floats(-0.12, 0.9),
)
def test_no_command_outside_the_safety_limits(tilt, view, standoff, seed, y_max):
    # a workspace wall at y_max (the start view lies at y < -0.13 m) refuses some aligned poses, so the
    # fallbacks, rolled-over and partial alignments are fuzzed as well
    defaults = SafetyLimits()
    limits = SafetyLimits(workspace_min_m=defaults.workspace_min_m,
                          workspace_max_m=(defaults.workspace_max_m[0], y_max, defaults.workspace_max_m[2]))
    scene, arm = oblique_setup(tilt, view, seed=seed, limits=limits)
    run_loop(scene, arm, config=ActiveLoopConfig(standoff_m=standoff, max_iterations=3), limits=limits)
    previous = None
    lo, hi = np.array(limits.workspace_min_m), np.array(limits.workspace_max_m)
    for T in arm.commands:
        assert np.all(T[:3, 3] >= lo - 1e-9) and np.all(T[:3, 3] <= hi + 1e-9)
        if previous is not None:
            assert np.linalg.norm(T[:3, 3] - previous[:3, 3]) <= limits.max_step_translation_m + 1e-9
            assert rotation_angle(previous, T) <= limits.max_step_rotation_rad + 1e-9
        previous = T


class GhostBoxDetector(SceneDetector):
    """The scene's boxes plus, first, a 3 x 3 px box on the nearest screw's centre that cannot be segmented."""

    def detect(self, rgb):
        from activescrew.active.records import Detections2D

        real = super().detect(rgb)
        k = FakeCamera(self.scene, self.arm).intrinsics
        T_camera_base = np.linalg.inv(self.arm.camera_pose())
        depths = [(T_camera_base[:3, :3] @ c + T_camera_base[:3, 3])[2] for c in self.scene.screws]
        c = self.scene.screws[int(np.argmin(depths))] + self.scene.height_m * self.scene.normal
        p = T_camera_base[:3, :3] @ c + T_camera_base[:3, 3]
        u, v = k.fx * p[0] / p[2] + k.cx + 0.5, k.fy * p[1] / p[2] + k.cy + 0.5
        ghost = np.array([[u - 1.5, v - 1.5, u + 1.5, v + 1.5]], np.float32)
        return Detections2D(
            np.vstack([ghost, real.boxes_xyxy]).astype(np.float32),
            np.concatenate([[0.99], real.scores]).astype(np.float32),
            np.concatenate([[0], real.labels]).astype(np.int64),
            [real.class_names[0] if real.class_names else "hex_screw", *real.class_names],
        )


def test_a_box_that_cannot_be_segmented_falls_back_to_the_next_nearest():
    scene, arm = oblique_setup(0.0, 35.0)
    result = run_loop(scene, arm, detector=GhostBoxDetector(scene, arm))
    assert result.outcome == "converged", result.message
    assert all(it.target_index != 0 for it in result.iterations)  # never the ghost
    scene, arm = oblique_setup(0.0, 35.0)
    strict = run_loop(scene, arm, detector=GhostBoxDetector(scene, arm), config=ActiveLoopConfig(target_fallbacks=0))
    assert strict.outcome == "segmentation_failed"


def test_post_detection_boxes_are_tightened_to_the_raised_depth():
    scene, arm = oblique_setup(35.0, 40.0)
    result = run_loop(scene, arm)
    assert result.outcome == "converged", result.message
    detected = result.post_detections_as_detected.boxes_xyxy.astype(float)
    refined = result.post_detections.boxes_xyxy.astype(float)
    # the detector double pads the disk's projected extent by 1 px on every side
    disk = detected + np.array([1.0, 1.0, -1.0, -1.0])
    assert np.abs(refined - disk).max() <= 1.0
    assert np.abs(refined - disk).mean() < 0.6
    assert [s.box_xyxy.tolist() for s in result.screws] == [b.tolist() for b in refined[: len(result.screws)]]

    for config in (ActiveLoopConfig(refine_boxes=False), ActiveLoopConfig(box_refinement=None)):
        scene, arm = oblique_setup(35.0, 40.0)
        plain = run_loop(scene, arm, config=config)
        assert np.array_equal(plain.post_detections.boxes_xyxy, plain.post_detections_as_detected.boxes_xyxy)


class ShiftingRefiner:
    """A box-refiner double: moves every box 2 px right and records what it was given."""

    def __init__(self):
        self.calls = []

    def refine(self, rgb, depth_m, boxes_xyxy):
        self.calls.append((rgb.shape, depth_m.shape, np.asarray(boxes_xyxy).copy()))
        return np.asarray(boxes_xyxy) + np.array([2.0, 0.0, 2.0, 0.0])


def test_a_box_refiner_replaces_the_depth_rule_and_only_in_the_aligned_view():
    scene, arm = oblique_setup(35.0, 40.0)
    refiner = ShiftingRefiner()
    loop = ActiveScrewDetector(
        SceneDetector(scene, arm), FakeCamera(scene, arm), arm, ActiveLoopConfig(), arm.limits, box_refiner=refiner
    )
    result = loop.run()
    assert result.outcome == "converged", result.message
    assert len(refiner.calls) == 1  # the post-detection only, not the alignment iterations
    detected = result.post_detections_as_detected.boxes_xyxy
    assert np.array_equal(refiner.calls[0][2], detected)
    assert np.allclose(result.post_detections.boxes_xyxy, detected + np.array([2.0, 0.0, 2.0, 0.0]))

    scene, arm = oblique_setup(35.0, 40.0)
    refiner = ShiftingRefiner()
    loop = ActiveScrewDetector(
        SceneDetector(scene, arm), FakeCamera(scene, arm), arm, ActiveLoopConfig(refine_boxes=False), arm.limits,
        box_refiner=refiner,
    )
    result = loop.run()
    assert not refiner.calls
    assert np.array_equal(result.post_detections.boxes_xyxy, result.post_detections_as_detected.boxes_xyxy)


def test_a_given_first_target_replaces_the_nearest_box():
    scene, arm = oblique_setup(0.0, 40.0)
    nearest = run_loop(scene, arm, config=ActiveLoopConfig(max_iterations=1)).iterations[0].target_position_base_m
    other = max(scene.screws, key=lambda c: np.linalg.norm(c - nearest))
    scene, arm = oblique_setup(0.0, 40.0)
    loop = ActiveScrewDetector(
        SceneDetector(scene, arm), FakeCamera(scene, arm), arm, ActiveLoopConfig(max_iterations=1), arm.limits
    )
    chosen = loop.run(first_target_base_m=other).iterations[0].target_position_base_m
    assert np.linalg.norm(chosen - other) < 0.01
    assert np.linalg.norm(chosen - nearest) > 0.02


def test_report_labels_every_localised_post_detection_box():
    from activescrew.active.report import post_detection_labels

    scene, arm = oblique_setup(35.0, 40.0)
    result = run_loop(scene, arm)
    labels = post_detection_labels(result)
    assert len(labels) == len(result.post_detections)
    localised = [label for label in labels if label.endswith(" mm")]
    assert len(localised) == len(result.screws) >= 2  # refined boxes still find their 3-D position


@pytest.mark.parametrize(
    "bad",
    [
        {"standoff_m": 0.0},
        {"max_iterations": 0},
        {"target_fallbacks": -1},
        {"head_height_range_m": (0.01, 0.005)},
        {"partial_alignment_fractions": (0.5, 1.0)},
        {"max_plane_incidence_deg": 0.0},
        {"max_plane_incidence_deg": 95.0},
    ],
)
def test_config_rejects_values_that_cannot_work(bad):
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        ActiveLoopConfig(**bad)


def test_a_plane_seen_edge_on_is_refused_as_a_failed_fit():
    from activescrew.active.localize import fit_screw
    from activescrew.geometry.plane import PlaneFitError

    scene, arm = oblique_setup(0.0, 55.0)
    frame = FakeCamera(scene, arm).read()
    box = SceneDetector(scene, arm).detect(frame.rgb).boxes_xyxy[0]
    fit = fit_screw(frame.rgb, frame.depth_m, box, frame.intrinsics)  # default limit 85 deg: kept
    normal_base = frame.T_base_camera[:3, :3] @ fit.plane.normal
    assert np.degrees(angle_between(normal_base, scene.normal)) < 1.0
    # the same plane is about 55 deg from the line of sight: a 45 deg limit refuses it and says why
    with pytest.raises(PlaneFitError, match=r"edge-on: its normal is 5\d\.\d deg from the box-centre ray \(limit 45"):
        fit_screw(frame.rgb, frame.depth_m, box, frame.intrinsics, max_incidence_deg=45.0)


def test_a_target_whose_plane_fit_fails_falls_back_to_the_next_nearest(monkeypatch):
    import activescrew.active.loop as loop_module
    from activescrew.geometry.plane import PlaneFitError

    real_fit = loop_module.fit_screw
    calls: dict = {"n": 0, "failed_box": None}

    def first_fit_fails(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 1:  # the first target's background plane, as if seen edge-on
            calls["failed_box"] = np.asarray(args[2], float)
            raise PlaneFitError("background plane seen edge-on (test)")
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(loop_module, "fit_screw", first_fit_fails)
    scene, arm = oblique_setup(0.0, 35.0)
    result = run_loop(scene, arm)
    assert result.outcome == "converged", result.message
    first = result.iterations[0]
    kept_box = first.detections.boxes_xyxy[first.target_index].astype(float)
    assert not np.allclose(kept_box, calls["failed_box"])  # the next-nearest box became the target
    calls["n"] = 0
    scene, arm = oblique_setup(0.0, 35.0)
    strict = run_loop(scene, arm, config=ActiveLoopConfig(target_fallbacks=0))
    assert strict.outcome == "plane_fit_failed" and "edge-on" in strict.message
    assert arm.commands == []  # refused before any move


def test_the_view_the_last_allowed_move_reached_counts_when_it_is_aligned():
    scene, arm = oblique_setup(0.0, 30.0)
    result = run_loop(scene, arm, config=ActiveLoopConfig(max_iterations=1))
    # one move allowed; the capture after it meets the tolerance, so the run converged there
    assert len(result.iterations) == 2 and result.iterations[0].angle_error_deg > 10
    assert result.iterations[-1].angle_error_deg < 1.0
    assert result.outcome == "converged" and "after 1 moves" in result.message
    assert np.degrees(angle_between(result.post_T_base_camera[:3, 2], -scene.normal)) < 1.0
    # a tolerance no view meets still ends not_converged, post-detected from the last view
    scene, arm = oblique_setup(0.0, 30.0)
    strict = run_loop(scene, arm, config=ActiveLoopConfig(max_iterations=1, angle_tolerance_deg=1e-6))
    assert strict.outcome == "not_converged" and strict.post_detected and len(strict.iterations) == 2


def test_box_depth_of_a_box_partly_or_wholly_outside_the_image():
    from activescrew.active.localize import box_depth_m

    depth = np.full((100, 120), 0.5, dtype=np.float32)
    depth[:, :4] = 0.3  # the columns 0-3 that a box over x in [-20, 4) covers
    # the box's central half lies left of the image: its whole visible part is measured, never a slice
    # counted from the right-hand side of the image
    assert box_depth_m(depth, [-20, 40, 4, 60]) == pytest.approx(0.3)
    assert box_depth_m(depth.T.copy(), [40, -20, 60, 4]) == pytest.approx(0.3)  # the same along v
    assert box_depth_m(depth, [-40, -40, -10, -10]) == float("inf")
    assert box_depth_m(depth, [130, 40, 150, 60]) == float("inf")
