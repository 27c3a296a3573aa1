"""Simulated cell: determinism, ground-truth boxes against geometry, depth, noise model, arm motion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from activescrew.geometry.transforms import invert, make_transform
from activescrew.hardware.interfaces import CameraDisconnected, CollisionError, UnreachablePose
from activescrew.hardware.safety import UnsafeMotion

pytest.importorskip("mujoco")

from activescrew.sim import (  # noqa: E402
    ColourConfig,
    DepthNoiseConfig,
    RenderConfig,
    SimCell,
    SimConfig,
    TexturedPlane,
)
from activescrew.sim.cell import silhouette_area_px  # noqa: E402

SMALL = SimConfig(width=320, height=240, render=RenderConfig(shadows=False))
DOWN = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # camera x = +x, looking along -z


@pytest.fixture(scope="module")
def cell() -> SimCell:
    c = SimCell(11, SMALL)
    yield c
    c.close()


def test_same_seed_same_frames_different_seed_differs() -> None:
    frames = []
    for seed in (5, 5, 6):
        with SimCell(seed, SMALL) as c:
            c.reset_view("oblique", np.random.default_rng(3))
            frames.append((c.capture(), [t.box_xyxy for t in c.ground_truth()]))
    (a, boxes_a), (b, boxes_b), (other, _) = frames
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    np.testing.assert_array_equal(a.T_base_camera, b.T_base_camera)
    assert boxes_a == boxes_b
    assert not np.array_equal(a.rgb, other.rgb)


def test_boxes_inside_image_and_tight_around_visible_pixels(cell: SimCell) -> None:
    rng = np.random.default_rng(0)
    seen = 0
    for kind in ("top", "oblique", "oblique"):
        cell.reset_view(kind, rng)
        frame = cell.capture()
        ids = frame.meta["screw_id_map"]
        h, w = frame.depth_m.shape
        for t in cell.ground_truth():
            mask = ids == t.screw_id
            if t.box_xyxy is None:
                assert not mask.any()
                continue
            seen += 1
            x1, y1, x2, y2 = t.box_xyxy
            assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h
            ys, xs = np.nonzero(mask)
            # edge coordinates: the box covers exactly the pixel columns/rows of the screw's pixels
            assert (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) == (x1, y1, x2, y2)
            assert t.visible_pixels == mask.sum()
            assert 0.0 < t.visible_fraction <= 1.0
    assert seen >= 5


def test_box_matches_projected_geometry_for_unoccluded_screws(cell: SimCell) -> None:
    """Independent check of the camera convention: projected screw geometry vs the segmentation box."""
    rng = np.random.default_rng(1)
    intr = cell.intrinsics
    checked = 0
    for _ in range(3):
        cell.reset_view("top", rng)
        cell.capture(noiseless=True)
        T_cb = invert(cell.T_base_camera)
        for t in cell.ground_truth():
            if t.box_xyxy is None or t.visible_fraction < 0.9:
                continue
            spec = cell.spec(t.screw_id)
            pts = np.concatenate(spec.convex_parts_base) @ T_cb[:3, :3].T + T_cb[:3, 3]
            u = intr.fx * pts[:, 0] / pts[:, 2] + intr.cx + 0.5  # pixel centre -> edge coordinates
            v = intr.fy * pts[:, 1] / pts[:, 2] + intr.cy + 0.5
            proj = (u.min(), v.min(), u.max(), v.max())
            if proj[0] < 1 or proj[1] < 1 or proj[2] > intr.width - 1 or proj[3] > intr.height - 1:
                continue
            np.testing.assert_allclose(t.box_xyxy, proj, atol=1.0)
            assert silhouette_area_px(spec, T_cb, intr) == pytest.approx(t.visible_pixels, rel=0.2, abs=6)
            checked += 1
    assert checked >= 3


def test_noiseless_depth_matches_screw_tops(cell: SimCell) -> None:
    cell.reset_view("top", np.random.default_rng(2))
    frame = cell.capture()
    depth = cell.noiseless_depth()
    np.testing.assert_array_equal(depth, frame.meta["noiseless_depth_m"])
    T_cb = invert(frame.T_base_camera)
    intr = frame.intrinsics
    checked = 0
    for t in cell.ground_truth():
        if t.box_xyxy is None or t.visible_fraction < 0.9:
            continue
        p = T_cb[:3, :3] @ t.position_base_m + T_cb[:3, 3]
        u, v = intr.fx * p[0] / p[2] + intr.cx, intr.fy * p[1] / p[2] + intr.cy
        assert depth[int(round(v)), int(round(u))] == pytest.approx(p[2], abs=0.0015)
        checked += 1
    assert checked >= 2


def _plane_residual_std(z_m: float, noise: DepthNoiseConfig) -> tuple[float, float, float]:
    """Measured and modelled residual std (m) on the table seen 15 deg off its normal from range z_m."""
    cfg = SimConfig(width=320, height=240, with_pack=False, depth_noise=noise,
                    colour=ColourConfig(enabled=False), render=RenderConfig(shadows=False))
    tilt = math.radians(15.0)
    R = DOWN @ np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    eye = np.array([0.62, 0.0, 0.0]) - R[:, 2] * z_m  # optical axis meets the table at range z_m
    with SimCell(0, cfg) as c:
        c.teleport_camera(make_transform(R, eye))
        frame = c.capture()
        truth = c.noiseless_depth()
    ok = (frame.depth_m > 0) & (truth > 0)
    residual = frame.depth_m[ok].astype(np.float64) - truth[ok]
    # the tilt spreads the true depths over many quantisation steps, so the rounding error is uniform
    sigma = noise.sigma_m(truth[ok].astype(np.float64))
    model = math.sqrt(float(np.mean(np.square(sigma))) + noise.depth_unit_m**2 / 12)
    return float(np.std(residual)), model, float(ok.mean())


@pytest.mark.parametrize("z_m", [0.3, 0.5])
def test_depth_noise_matches_stereo_model(z_m: float) -> None:
    noise = DepthNoiseConfig()
    std, model, valid = _plane_residual_std(z_m, noise)
    assert std == pytest.approx(model, rel=0.1)
    assert model == pytest.approx(noise.residual_std_m(z_m), rel=0.1)
    assert valid > 0.95  # a flat, textured, lit table has few holes


def test_depth_noise_scales_with_baseline() -> None:
    wide, _, _ = _plane_residual_std(0.5, DepthNoiseConfig(baseline_m=0.1, depth_unit_m=0.0001))
    narrow, _, _ = _plane_residual_std(0.5, DepthNoiseConfig(baseline_m=0.05, depth_unit_m=0.0001))
    assert narrow / wide == pytest.approx(2.0, rel=0.1)


def test_depth_quantisation_and_min_range() -> None:
    noise = DepthNoiseConfig(depth_unit_m=0.002, min_range_m=0.35)
    cfg = SimConfig(width=320, height=240, with_pack=False, depth_noise=noise, render=RenderConfig(shadows=False))
    with SimCell(0, cfg) as c:
        c.teleport_camera(make_transform(DOWN, [0.62, 0.0, 0.45]))
        d = c.capture().depth_m
        valid = d[d > 0]
        np.testing.assert_allclose(valid / 0.002, np.round(valid / 0.002), atol=1e-3)
        c.teleport_camera(make_transform(DOWN, [0.62, 0.0, 0.3]))
        assert not np.any(c.capture().depth_m > 0)  # the whole table is nearer than the minimum range


def test_textured_plane_appears_unmirrored() -> None:
    img = np.zeros((150, 200, 3), np.uint8)
    img[:, :100] = (255, 0, 0)
    img[:, 100:] = (0, 0, 255)
    img[:40] = (0, 255, 0)
    board = TexturedPlane(img, (0.2, 0.15), make_transform(np.eye(3), [0.62, 0.0, 0.001]))
    cfg = SimConfig(width=320, height=240, with_pack=False, render=RenderConfig(shadows=False))
    with SimCell(0, cfg, extra_planes=[board]) as c:
        c.teleport_camera(make_transform(DOWN, [0.62, 0.0, 0.4]))
        rgb = c.capture(noiseless=True).rgb.astype(int)
    # board spans rows 62..178 at this range (0.15 m / 0.4 m * 307.5 px); top 40/150 is the green band
    assert rgb[140, 120, 0] > 2 * rgb[140, 120, 2]  # left half red
    assert rgb[140, 200, 2] > 2 * rgb[140, 200, 0]  # right half blue
    assert rgb[75, 160, 1] > 2 * max(rgb[75, 160, 0], rgb[75, 160, 2])  # top band green


def test_long_move_is_capped_by_the_envelope(cell: SimCell) -> None:
    cell.reset_view("top", np.random.default_rng(4))
    start = cell.arm.tcp_pose()
    target = start.copy()
    target[:3, 3] += [0.0, 0.12, 0.05]
    step = cell.arm.move_to(target)
    moved = np.linalg.norm(step.T_base_tcp[:3, 3] - start[:3, 3])
    assert step.clamped and moved == pytest.approx(cell.config.limits.max_step_translation_m, rel=1e-6)
    assert step.duration_s > 0
    full = cell.move_camera_to(target @ cell.arm.T_tcp_camera)
    assert not full.clamped
    np.testing.assert_allclose(cell.arm.tcp_pose(), target, atol=1e-6)
    np.testing.assert_allclose(cell.T_base_camera, target @ cell.arm.T_tcp_camera, atol=1e-9)


def _tool_rotated(T: np.ndarray, axis: list[float], deg: float) -> np.ndarray:
    from activescrew.geometry.transforms import rotation_from_rotvec

    out = T.copy()
    out[:3, :3] = T[:3, :3] @ rotation_from_rotvec(np.radians(deg) * np.asarray(axis, dtype=float))
    return out


def test_a_step_through_a_wrist_singularity_is_refused_and_others_stay_on_their_branch(cell: SimCell) -> None:
    from activescrew.sim import ur10e

    # q5 = 0: joints 4 and 6 are aligned. Tilting the tool about its x axis from there needs joint 4
    # to turn about 100 deg at once, which a moveL cannot; the closest IK solution at the end of the
    # step is such a jump, and the arm used to take it as a joint move whose tool left the line
    singular = np.array([0.0, -1.6, 1.6, -1.6, 0.0, 0.0])
    cell.arm.set_joints(singular)
    start = cell.arm.tcp_pose()
    tilted = _tool_rotated(start, [1.0, 0.0, 0.0], 5.0)
    assert np.max(np.abs(ur10e.ik_closest(tilted, singular) - singular)) > 1.5
    with pytest.raises(UnreachablePose, match="singularity"):
        cell.arm.move_to(tilted)
    np.testing.assert_array_equal(cell.arm.joint_positions(), singular)  # nothing moved
    # about the tool's y axis the same wrist follows smoothly, and ends where the closest solution is
    turned = _tool_rotated(start, [0.0, 1.0, 0.0], 5.0)
    step = cell.arm.move_to(turned)
    assert not step.clamped
    np.testing.assert_allclose(cell.arm.joint_positions(), ur10e.ik_closest(turned, singular), atol=1e-9)
    np.testing.assert_allclose(cell.arm.tcp_pose(), turned, atol=1e-9)
    # away from the singularity (q5 = -90 deg) the tilt that was refused above is an ordinary step
    regular = np.array([0.0, -1.6, 1.6, -1.6, -np.pi / 2, 0.0])
    cell.arm.set_joints(regular)
    tilted = _tool_rotated(cell.arm.tcp_pose(), [1.0, 0.0, 0.0], 5.0)
    cell.arm.move_to(tilted)
    assert np.max(np.abs(cell.arm.joint_positions() - regular)) < 0.15


def test_a_move_whose_later_step_passes_a_singularity_is_refused_before_its_first(cell: SimCell) -> None:
    # from q5 = 0.2 rad a 30 deg turn about the tool's y axis takes q5 through 0 in its second 10 deg
    # step; as the UR adapter, the simulated arm refuses the whole move before moving
    q0 = np.array([0.0, -1.6, 1.6, -1.6, 0.2, 0.0])
    cell.arm.set_joints(q0)
    target = _tool_rotated(cell.arm.tcp_pose(), [0.0, 1.0, 0.0], 30.0)
    with pytest.raises(UnreachablePose, match="singularity.*nothing was moved"):
        cell.arm.move_to(target)
    np.testing.assert_array_equal(cell.arm.joint_positions(), q0)
    # its first 10 deg alone is a move of its own, and is made
    cell.arm.move_to(_tool_rotated(cell.arm.tcp_pose(), [0.0, 1.0, 0.0], 10.0))
    assert not np.array_equal(cell.arm.joint_positions(), q0)


def test_move_outside_workspace_is_unsafe(cell: SimCell) -> None:
    target = cell.arm.tcp_pose()
    target[0, 3] = 1.2
    with pytest.raises(UnsafeMotion):
        cell.arm.move_to(target)


def test_unreachable_camera_pose_is_reported(cell: SimCell) -> None:
    with pytest.raises(UnreachablePose):
        cell.teleport_camera(make_transform(DOWN, [1.6, 0.0, 0.4]))


def test_colliding_move_is_refused_and_arm_stays(cell: SimCell) -> None:
    top = max((s for s in cell.pack.surfaces if s.kind == "horizontal" and s.name.startswith("module")),
              key=lambda s: s.T_base_surface[2, 3])
    p = top.T_base_surface[:3, 3]
    cell.teleport_camera(make_transform(DOWN, p + [0.0, 0.0, 0.2]))
    with pytest.raises(CollisionError, match="camera|link"):
        cell.move_camera_to(make_transform(DOWN, p + [0.0, 0.0, -0.01]))
    after = cell.arm.joint_positions()
    # the arm stopped at the last safe step above the surface, never inside it
    assert not cell.collisions(after)
    assert cell.T_base_camera[2, 3] > p[2]
    assert cell.T_base_camera[2, 3] < p[2] + 0.2  # it did descend before the refused step


def test_oblique_start_pose_angle_and_reach(cell: SimCell) -> None:
    rng = np.random.default_rng(5)
    sid = cell.target_screws()[0]
    spec = cell.spec(sid)
    for _ in range(3):
        T = cell.oblique_start_pose(sid, rng)
        off = math.degrees(math.acos(np.clip(-T[:3, 2] @ spec.axis_base, -1, 1)))
        assert 25.0 - 1e-6 <= off <= 65.0 + 1e-6
        ray = spec.position_base_m - T[:3, 3]
        assert np.linalg.norm(np.cross(ray / np.linalg.norm(ray), T[:3, 2])) < 1e-6  # looks at the screw
        cell.teleport_camera(T)


def test_oblique_start_views_hold_the_arm_elbow_up() -> None:
    # pack 11032's sampled start once lay in an IK branch with the upper arm level over the pack
    # (elbow 6 mm above the shoulder), from where every move toward the pack collided
    from activescrew.sim import ur10e

    with SimCell(11032) as c:
        c.reset_view("oblique", rng=11032)
        shoulder, elbow, _ = ur10e.link_segments(c.arm.joint_positions())[1]
        assert elbow[2] - shoulder[2] >= 0.10
        assert not c.collisions(c.arm.joint_positions())


def test_a_move_that_cannot_end_is_refused_before_the_first_step(cell: SimCell) -> None:
    from activescrew.sim import ur10e

    cell.reset_view("top", np.random.default_rng(1))
    q0 = cell.arm.joint_positions()
    T = cell.arm.tcp_pose()
    target = make_transform(T[:3, :3], [0.02, 0.02, 0.5])  # the wrist centre inside the base's blind cylinder
    assert not ur10e.inverse(target, q0)
    first_step = cell.config.limits.limit_step(T, target)
    assert ur10e.inverse(first_step, q0)  # the first capped step alone could be taken
    with pytest.raises(UnreachablePose, match="target"):
        cell.arm.move_to(target)
    np.testing.assert_array_equal(cell.arm.joint_positions(), q0)
    # a reachable target whose straight path crosses the blind cylinder around the base axis
    across = make_transform(T[:3, :3], [-T[0, 3], -T[1, 3], T[2, 3]])
    assert ur10e.inverse(across, q0)
    with pytest.raises(UnreachablePose, match="on the way"):
        cell.arm.move_to(across)
    np.testing.assert_array_equal(cell.arm.joint_positions(), q0)


def test_disconnected_camera_raises(cell: SimCell) -> None:
    cell.camera.disconnect()
    with pytest.raises(CameraDisconnected):
        cell.camera.read()
    cell.camera.connect()
    assert cell.camera.read().rgb.shape == (240, 320, 3)


def test_arm_and_camera_interfaces(cell: SimCell) -> None:
    frame = cell.camera.read()
    assert frame.rgb.shape == (240, 320, 3) and frame.depth_m.dtype == np.float32
    assert frame.intrinsics == cell.camera.intrinsics
    np.testing.assert_allclose(cell.arm.camera_pose(), frame.T_base_camera, atol=1e-12)
    assert len(cell.screws) == len(cell.target_screws()) > 10
    classes = {s.class_name: s.class_id for s in cell.screws}
    assert classes.get("hex_screw", 0) == 0 and classes.get("hex_nut", 1) == 1


def test_torchvision_imports_after_a_rendered_frame():
    # Mesa's llvmpipe and triton both bundle LLVM: triton loaded after a render used to segfault
    import subprocess
    import sys

    code = (
        "from activescrew.sim import SimCell\n"
        "with SimCell(3) as cell:\n"
        "    cell.capture()\n"
        "import torchvision\n"
        "print('imported')\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "imported" in run.stdout


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: DepthNoiseConfig(depth_unit_m=0.0), "depth_unit_m"),  # used to give NaN depth
        (lambda: DepthNoiseConfig(focal_px=0.0), "focal_px"),  # used to divide by zero
        (lambda: DepthNoiseConfig(baseline_m=-0.05), "baseline_m"),
        (lambda: DepthNoiseConfig(subpixel=float("nan")), "subpixel"),
        (lambda: DepthNoiseConfig(min_range_m=5.0), "min_range_m"),
        (lambda: DepthNoiseConfig(random_drop_prob=1.5), "random_drop_prob"),
        (lambda: ColourConfig(exposure_range=(1.2, 0.8)), "exposure_range"),
        (lambda: ColourConfig(blur_sigma_px=(-1.0, 0.5)), "blur_sigma_px"),
        (lambda: ColourConfig(read_noise=-2.0), "read_noise"),
        (lambda: RenderConfig(shadow_size=0), "shadow_size"),
        (lambda: RenderConfig(antialias_samples=-1), "antialias_samples"),
        (lambda: SimConfig(collision_margin_m=float("nan")), "collision_margin_m"),  # used to disable collisions
        (lambda: SimConfig(T_flange_camera=2.0 * np.eye(4)), "T_flange_camera"),
        (lambda: SimConfig(pack_centre_m=(float("nan"), 0.0)), "pack_centre_m"),
        (lambda: TexturedPlane(np.zeros((8, 8, 3), np.uint8), (0.0, 0.1), np.eye(4)), "size_m"),  # 0 = infinite
        (lambda: TexturedPlane(np.zeros((0, 8, 3), np.uint8), (0.1, 0.1), np.eye(4)), "image_rgb"),
        (lambda: TexturedPlane(np.full((8, 8, 3), 0.5), (0.1, 0.1), np.eye(4)), "image_rgb"),  # floats: black
        (lambda: TexturedPlane(np.zeros((8, 8, 3), np.uint8), (0.1, 0.1), np.full((4, 4), np.nan)), "T_base_plane"),
    ],
)
def test_bad_config_values_are_refused_by_name(make: object, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        make()  # type: ignore[operator]


def test_default_configs_are_accepted() -> None:
    DepthNoiseConfig()
    ColourConfig()
    RenderConfig(shadows=True, antialias_samples=4)
    SimConfig()
    TexturedPlane(np.zeros((8, 8), np.uint8), (0.1, 0.1), np.eye(4))


def test_sensor_models_refuse_empty_or_mismatched_images() -> None:
    from activescrew.sim.noise import apply_colour_model, apply_depth_noise

    rng = np.random.default_rng(0)
    for shape in ((0, 0), (0, 4), (4, 0)):
        with pytest.raises(ValueError, match="depth"):
            apply_depth_noise(np.zeros(shape, np.float32), np.zeros(shape, np.uint8), np.zeros(shape, bool),
                              DepthNoiseConfig(), rng)
        with pytest.raises(ValueError, match="HxWx3"):
            apply_colour_model(np.zeros((*shape, 3), np.uint8), ColourConfig(), rng)
    with pytest.raises(ValueError, match="luma"):
        apply_depth_noise(np.zeros((4, 4), np.float32), np.zeros((4, 5), np.uint8), np.zeros((4, 4), bool),
                          DepthNoiseConfig(), rng)


@pytest.mark.parametrize("level", [0, 100, 196])
def test_colour_noise_std_is_read_plus_shot_noise(level: int) -> None:
    from activescrew.sim.noise import apply_colour_model

    # no gain or blur: only the noise, whose std is read_noise + shot_noise * sqrt(level) (docs/sim.md)
    cfg = ColourConfig(exposure_range=(1.0, 1.0), blur_sigma_px=(0.0, 0.0))
    out = apply_colour_model(np.full((200, 200, 3), level, np.uint8), cfg, np.random.default_rng(1))
    diff = out.astype(np.float64) - level
    expected = cfg.read_noise + cfg.shot_noise * math.sqrt(level)
    if level == 0:  # clipped at black: a half-normal, whose rms is half the std's square
        assert np.sqrt(np.mean(diff**2)) == pytest.approx(expected / math.sqrt(2), rel=0.05)
    else:
        assert diff.std() == pytest.approx(expected, rel=0.03)


@pytest.mark.parametrize("seed", [-1, 2.5, "x", None])
def test_bad_seed_is_refused_by_name(seed: object) -> None:
    with pytest.raises(ValueError, match="seed"):
        SimCell(seed, SMALL)  # type: ignore[arg-type]


def test_a_renderer_that_fails_to_start_frees_its_gl_context() -> None:
    from types import SimpleNamespace

    from activescrew.sim.cell import _Renderer

    freed: list[str] = []

    class Ctx:
        def make_current(self) -> None:
            pass

        def free(self) -> None:
            freed.append("ctx")

    def no_context(*_: object) -> None:
        raise RuntimeError("no framebuffer")

    mj = SimpleNamespace(GLContext=lambda w, h: Ctx(), MjrContext=no_context,
                         mjtFontScale=SimpleNamespace(mjFONTSCALE_100=100))
    with pytest.raises(RuntimeError, match="framebuffer"):
        _Renderer(mj, object(), 32, 24, False)
    assert freed == ["ctx"]


def test_arm_refuses_non_rigid_targets_and_bad_joints_as_the_interface_says(cell: SimCell) -> None:
    q0 = cell.arm.joint_positions()
    bad = cell.arm.tcp_pose()
    bad[0, 3] = np.nan
    with pytest.raises(UnsafeMotion, match="NaN"):  # as the UR adapter; the loop catches UnsafeMotion
        cell.arm.move_to(bad)
    for q in ([np.nan, 0, 0, 0, 0, 0], [7.0, 0, 0, 0, 0, 0], [0.0, 1.0]):
        with pytest.raises(ValueError, match="set_joints"):
            cell.arm.set_joints(np.array(q))
    np.testing.assert_array_equal(cell.arm.joint_positions(), q0)
