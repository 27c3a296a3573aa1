import math

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from activescrew.geometry import plane as plane_module
from activescrew.geometry.camera import Intrinsics, deproject, depth_to_points
from activescrew.geometry.plane import (
    PlaneFitError,
    fit_plane_inverse_depth,
    fit_plane_ransac,
    fit_plane_tls,
)
from activescrew.geometry.transforms import angle_between


def plane_patch(normal, z0=0.4, size=60, sigma_scale=1.0, rng=None, quantise=True):
    """Camera-frame points of a D435-like depth patch of the plane through (0, 0, z0)."""
    rng = rng or np.random.default_rng(0)
    k = Intrinsics.d435()
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u, v = np.meshgrid(np.arange(size) + k.cx - size / 2, np.arange(size) + k.cy - size / 2)
    rays = deproject(u, v, 1.0, k).reshape(-1, 3)
    z = (n @ [0, 0, z0]) / (rays @ n)
    z = z + rng.normal(0, sigma_scale * z**2 * 0.08 / (430 * 0.05))
    if quantise:
        z = np.round(z * 1000) / 1000
    return rays * z[:, None], n


def oriented(n):
    return n if n[2] < 0 else -n  # toward the camera at the origin, looking along +z


@pytest.mark.parametrize("normal", [[0, 0, -1], [0.3, 0.1, -1], [-0.5, 0.6, -0.8]])
def test_tls_and_ransac_recover_known_normal(normal):
    pts, n = plane_patch(normal, sigma_scale=0.0, quantise=False)
    tls = fit_plane_tls(pts)
    assert angle_between(tls.normal, oriented(n)) < 1e-6
    ransac = fit_plane_ransac(pts, seed=0)
    assert angle_between(ransac.normal, oriented(n)) < 1e-6
    assert ransac.inliers.all() and ransac.rms_m < 1e-9


def test_normal_points_toward_camera_origin():
    pts, _ = plane_patch([0.2, -0.1, 1.0], sigma_scale=0.0)
    for fit in (fit_plane_tls(pts), fit_plane_ransac(pts, seed=1), fit_plane_inverse_depth(pts)):
        assert fit.normal @ (np.zeros(3) - fit.point) > 0
        assert np.linalg.norm(fit.normal) == pytest.approx(1.0)


def test_ransac_rejects_raised_disk_and_spikes():
    rng = np.random.default_rng(3)
    pts, n = plane_patch([0.4, 0.0, -1.0], z0=0.3, size=70, rng=rng)
    # a screw head: the central disk raised 6 mm toward the camera, plus 5 % depth spikes
    centre = pts.mean(axis=0)
    disk = np.linalg.norm(pts[:, :2] - centre[:2], axis=1) < 0.012
    pts[disk] += oriented(n) * 0.006
    spikes = rng.random(len(pts)) < 0.05
    pts[spikes] *= rng.uniform(0.8, 1.2, (spikes.sum(), 1))
    tls_all = fit_plane_tls(pts)
    fit = fit_plane_ransac(pts, seed=0)
    err = np.degrees(angle_between(fit.normal, oriented(n)))
    assert err < 0.5
    assert np.degrees(angle_between(tls_all.normal, oriented(n))) > 2 * err
    assert not fit.inliers[disk & ~spikes].any()  # the raised disk is not on the plane
    assert fit.iterations >= 1


def test_ransac_is_reproducible_with_seed_and_adapts_iterations():
    rng = np.random.default_rng(5)
    pts, _ = plane_patch([0.1, 0.2, -1.0], rng=rng)
    outliers = rng.uniform([-0.05, -0.05, 0.3], [0.05, 0.05, 0.5], (len(pts), 3))
    clean = fit_plane_ransac(pts, seed=7, refine=False)
    mixed_pts = np.vstack([pts, outliers])
    a = fit_plane_ransac(mixed_pts, seed=7)
    b = fit_plane_ransac(mixed_pts, seed=7)
    np.testing.assert_array_equal(a.normal, b.normal)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    assert a.iterations > clean.iterations  # half outliers need more hypotheses (Eq. 3)
    capped = fit_plane_ransac(mixed_pts, seed=7, max_iterations=5)
    assert capped.iterations == 5


@pytest.mark.parametrize(("first", "per_batch"), [(1, 1), (8, 64), (64, 5)])
def test_ransac_batching_does_not_change_the_fit(monkeypatch, first, per_batch):
    # the hypotheses come from one random stream and are replayed in order, so how they are batched
    # for numpy changes nothing; 3 600 points + outliers also take the scoring-subset path
    rng = np.random.default_rng(11)
    pts, _ = plane_patch([0.2, -0.3, -1.0], size=60, rng=rng)
    pts = np.vstack([pts, rng.uniform([-0.05, -0.05, 0.3], [0.05, 0.05, 0.5], (1200, 3))])
    reference = fit_plane_ransac(pts, seed=3)
    monkeypatch.setattr(plane_module, "_FIRST_BATCH", first)
    monkeypatch.setattr(plane_module, "_HYPOTHESES_PER_BATCH", per_batch)
    fit = fit_plane_ransac(pts, seed=3)
    assert fit.iterations == reference.iterations
    np.testing.assert_array_equal(fit.inliers, reference.inliers)
    np.testing.assert_allclose(fit.normal, reference.normal, rtol=0, atol=1e-15)


@pytest.mark.parametrize("use_ray", [True, False])
def test_masked_refit_equals_the_public_fit_on_the_same_points(use_ray):
    rng = np.random.default_rng(2)
    pts, _ = plane_patch([0.5, 0.2, -1.0], z0=0.5, size=40, rng=rng)
    mask = rng.random(len(pts)) < 0.7
    normal, offset = plane_module._MaskedPlaneSolver(np.ascontiguousarray(pts.T), use_ray)(mask)
    expected = (fit_plane_inverse_depth if use_ray else fit_plane_tls)(pts[mask])
    sign = 1.0 if normal @ expected.normal > 0 else -1.0
    np.testing.assert_allclose(sign * normal, expected.normal, atol=1e-12)
    assert sign * offset == pytest.approx(expected.offset_m, abs=1e-12)


@pytest.mark.parametrize("sigma_mm", [0.2, 0.5, 0.9])
def test_noise_estimate_from_gated_residuals(sigma_mm):
    gate = 0.0015
    residuals = np.abs(np.random.default_rng(4).normal(0.0, sigma_mm / 1000, 200_000))
    estimate, within = plane_module._sigma_from_truncated(residuals, gate)
    assert estimate == pytest.approx(sigma_mm / 1000, rel=0.03)
    np.testing.assert_array_equal(within, residuals < gate)
    inside = residuals[residuals < gate]
    ratio = np.sqrt(np.mean(inside**2)) / gate
    table = np.interp(ratio, plane_module._RATIO_TABLE, plane_module._SIGMA_TABLE) * gate
    assert estimate == pytest.approx(table, rel=1e-12)


def test_inlier_limit_stops_early():
    pts, _ = plane_patch([0, 0, -1.0], sigma_scale=0.0)
    fit = fit_plane_ransac(pts, seed=0, inlier_limit=10, probability=0.999999)
    assert fit.iterations == 1


def test_inverse_depth_fit_beats_tls_on_tilted_noisy_plane():
    errors_tls, errors_ray = [], []
    for s in range(20):
        pts, n = plane_patch([0.7, 0.0, -1.0], z0=0.6, size=40, rng=np.random.default_rng(s))
        errors_tls.append(angle_between(fit_plane_tls(pts).normal, oriented(n)))
        errors_ray.append(angle_between(fit_plane_inverse_depth(pts).normal, oriented(n)))
    assert np.median(errors_ray) < np.median(errors_tls)


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((2, 3)), "at least 3"),
        (np.ones((10, 3)), "identical"),
        (np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0]), "collinear"),
        (np.array([[0, 0, 1.0], [1, 0, 1], [0, np.nan, 1], [1, 1, 1]]), "NaN"),
        (np.zeros((5, 2)), r"\[N, 3\]"),
    ],
)
def test_bad_input_raises_plane_fit_error(points, message):
    with pytest.raises(PlaneFitError, match=message):
        fit_plane_ransac(points, seed=0)
    with pytest.raises(PlaneFitError, match=message):
        fit_plane_tls(points)


@pytest.mark.parametrize("width_m", [0.0, 1e-9, 1e-4])
def test_spread_bound_never_passes_what_the_eigenvalue_check_would_reject(width_m):
    # a strip 1 m long and width_m wide, 0.5 m from the camera: collinear below about 1e-7 m of width
    rng = np.random.default_rng(1)
    t = rng.uniform(-0.5, 0.5, 400)
    pts = np.column_stack([t, width_m * rng.uniform(-1, 1, 400), np.full(400, 0.5)])
    centred = (pts - pts.mean(axis=0)).T
    scatter = centred @ centred.T
    eig = np.sqrt(np.clip(np.linalg.eigvalsh(scatter), 0, None))[::-1]
    collinear = eig[1] <= 1e-7 * eig[0]
    assert not (plane_module._spread_clearly_planar(scatter.tolist(), 0.5) and collinear)
    if collinear:
        with pytest.raises(PlaneFitError, match="collinear"):
            fit_plane_ransac(pts, seed=0)
    else:
        assert fit_plane_ransac(pts, threshold=1e-3, seed=0).inliers.all()


def test_spread_bound_passes_an_ordinary_patch():
    pts, _ = plane_patch([0.3, 0.0, -1.0])
    centred = (pts - pts.mean(axis=0)).T
    assert plane_module._spread_clearly_planar((centred @ centred.T).tolist(), float(np.abs(pts).max()))


def test_inlier_counts_reach_the_scoring_maximum():
    # every scoring point an inlier: the count must reach 2048 exactly for the inlier limit to stop at once
    pts, _ = plane_patch([0, 0, -1.0], size=90, sigma_scale=0.0)
    assert len(pts) > plane_module._SCORING_POINTS
    fit = fit_plane_ransac(pts, seed=0, inlier_limit=plane_module._SCORING_POINTS)
    assert fit.iterations == 1 and fit.inliers.all()


def test_threshold_too_tight_raises_instead_of_nan():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (50, 3))
    with pytest.raises(PlaneFitError, match="no plane"):
        fit_plane_ransac(pts, threshold=1e-12, seed=0, sample_size=4)


def load_real(shared_data, index):
    root = shared_data / "realsense-d435-planes"
    k = Intrinsics.from_json(root / "cam_params_realsense.json")
    depth = cv2.imread(str(root / "depth" / f"{index:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000
    return depth, k


@pytest.mark.parametrize("index", [0, 3, 4])
def test_real_d435_floor_windows_give_consistent_normals(shared_data, index):
    depth, k = load_real(shared_data, index)
    normals = []
    for u0 in range(120, 520, 60):
        mask = np.zeros(depth.shape, bool)
        mask[400:460, u0 : u0 + 60] = True
        pts = depth_to_points(depth, k, mask=mask)
        fit = fit_plane_ransac(pts, threshold=0.005, seed=0)
        assert fit.inliers.mean() > 0.5
        normals.append(fit.normal)
    for a, b in zip(normals, normals[1:], strict=False):
        assert np.degrees(angle_between(a, b)) < 4.0  # neighbouring floor windows agree
    mean = np.mean(normals, axis=0)
    spread = [np.degrees(angle_between(n, mean)) for n in normals]
    assert max(spread) < 4.0
    # the floor faces the camera and is seen from above: normal has a component toward -y (image up)
    assert mean[1] < -0.3


def test_few_inliers_with_a_large_subset_keeps_the_iteration_count_finite():
    # t^n below ~1e-16 (here t ~ 0.01, n = 10): 1 - t^n rounds to 1 and log(1 - t^n) to 0
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-0.05, 0.05, (3000, 2)), 0.3 + rng.normal(0, 0.01, 3000)])
    fit = fit_plane_ransac(pts, threshold=1e-4, sample_size=10, seed=0)
    assert angle_between(fit.normal, [0, 0, -1.0]) < np.radians(5)
    assert fit.iterations == 1000  # k stays far above the cap


@given(
    ratio=st.floats(min_value=1e-12, max_value=1 - 1e-6),
    probability=st.floats(min_value=0.5, max_value=0.999999),
    sample_size=st.integers(min_value=3, max_value=12),
)
def test_required_iterations_is_finite_and_positive_for_any_inlier_ratio(ratio, probability, sample_size):
    k = plane_module._required_iterations(ratio, probability, sample_size)
    good = ratio**sample_size
    assert k == 1.0 if good >= 1 - 1e-12 else np.isfinite(k) and k > 0
    # the first k hypotheses fail together with probability (1 - t^n)^k = 1 - P
    if good > 0 and np.isfinite(k) and k > 1.0:
        assert k * math.log1p(-good) == pytest.approx(math.log(1 - probability), rel=1e-6)
