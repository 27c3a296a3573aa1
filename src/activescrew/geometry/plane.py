"""Plane fitting for surface normals: total least squares (paper Eq. 4-26) and RANSAC (Algorithm 1).

A plane is ``normal . p = d`` with a unit normal oriented toward the observing camera's origin
(CONVENTIONS.md). Points are [N, 3] in metres, usually in the camera frame.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# Hypotheses scored per numpy call in RANSAC: big enough to amortise Python overhead, small enough
# that the [batch, N] distance matrix stays in cache for the usual 1-10k background points.
_HYPOTHESES_PER_BATCH = 64
# The first batch: k is 7-20 at 20-40 % outliers, so one batch of 32 usually ends the search (a
# second call costs more than the surplus hypotheses). Batching does not change the result: the
# hypotheses are drawn from one stream and replayed in order.
_FIRST_BATCH = 32
_SCORING_POINTS = 2048  # at most 65535: RANSAC counts a hypothesis's inliers in a uint16
_MAX_REFINE_ROUNDS = 20


class PlaneFitError(ValueError):
    """The points do not determine a plane; the message says why."""


@dataclass(frozen=True)
class PlaneFit:
    """A fitted plane ``normal . p = d``."""

    normal: FloatArray  # [3] unit normal, oriented toward the camera origin (0, 0, 0) of the points' frame
    point: FloatArray  # [3] a point on the plane (the inliers' centroid projected onto it), m
    inliers: BoolArray  # [N] True for the points within the threshold of the final plane
    iterations: int  # RANSAC hypotheses evaluated (0 for a plain TLS fit)
    rms_m: float  # RMS point-to-plane distance of the inliers, m

    @property
    def offset_m(self) -> float:
        """d in ``normal . p = d``, m (positive: the origin lies on the normal's side)."""
        return float(self.normal @ self.point)

    def distances(self, points: ArrayLike) -> FloatArray:
        """Signed point-to-plane distances [N], m (positive toward the camera)."""
        return np.asarray(points, dtype=float) @ self.normal - self.offset_m


def _validate_points(points: ArrayLike, minimum: int) -> FloatArray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise PlaneFitError(f"points must have shape [N, 3], got {p.shape}")
    # the sum is finite for finite points (unless they are near 1e308), and is cheaper than isfinite
    if not np.isfinite(p.sum()) and not np.all(np.isfinite(p)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(p), axis=1)))
        raise PlaneFitError(f"{bad} of {len(p)} points contain NaN or inf; drop invalid depth first")
    if len(p) < minimum:
        raise PlaneFitError(f"need at least {minimum} points to fit a plane, got {len(p)}")
    return p


def _orient_toward_origin(normal: FloatArray, point: FloatArray) -> FloatArray:
    # The origin is the camera centre for camera-frame points: n . (0 - p) > 0.
    return -normal if float(normal @ point) > 0 else normal


def _tls_normal(p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Smallest right-singular vector of the centred points; returns (normal, centroid, singular values)."""
    centroid = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - centroid, full_matrices=False)
    return vt[-1], centroid, s


def _check_spread(s: FloatArray | list[float], scale: float, n_points: int) -> None:
    if s[0] <= 1e-12 * max(scale, 1.0):
        raise PlaneFitError(f"all {n_points} points are identical; a plane needs spread in two directions")
    if s[1] <= 1e-7 * s[0]:
        raise PlaneFitError(f"the {n_points} points are collinear; a plane needs spread in two directions")


def _spread_clearly_planar(scatter: list[list[float]], scale: float) -> bool:
    """True when the scatter matrix's eigenvalues are sure to pass ``_check_spread`` by a wide margin.

    Bounds from the trace and the sum of the 2x2 principal minors, without an eigen-solve (~15 us):
    with eigenvalues l0 >= l1 >= l2 >= 0, l0 <= trace <= 3 l0 and l1 / l0 >= minors / (3 trace^2).
    """
    (a, b, c), (_, d, e), (_, _, f) = scatter
    trace = a + d + f
    minors = (a * d - b * b) + (a * f - c * c) + (d * f - e * e)
    # margins of 1e4 and 1e2 over _check_spread's limits (1e-14 and 1e-24 on the eigenvalues) cover the minors' rounding
    return trace > 3e-22 * max(scale, 1.0) ** 2 and minors > 3e-10 * trace * trace


def fit_plane_tls(points: ArrayLike) -> PlaneFit:
    """Total-least-squares plane through all points (SVD of the centred points, paper Eq. 4-26).

    Minimises the sum of squared orthogonal distances. Raises PlaneFitError on fewer than 3 points,
    identical or collinear points, NaN or inf.
    """
    p = _validate_points(points, 3)
    normal, centroid, s = _tls_normal(p)
    _check_spread(s, float(np.abs(p).max()), len(p))
    normal = _orient_toward_origin(normal, centroid)
    residuals = (p - centroid) @ normal
    return PlaneFit(
        normal=normal,
        point=centroid,
        inliers=np.ones(len(p), dtype=bool),
        iterations=0,
        rms_m=float(np.sqrt(np.mean(residuals**2))),
    )


def fit_plane_inverse_depth(points: ArrayLike) -> PlaneFit:
    """Plane fit that models depth-camera noise along the viewing ray.

    For a plane ``n . p = d`` seen from the origin, inverse depth is linear in the ray direction:
    ``1/z = (n_x x/z + n_y y/z + n_z) / d``. The ray (x/z, y/z) of a pixel is noise-free and stereo
    depth noise grows as z^2, so the noise of 1/z is nearly constant: ordinary least squares on 1/z
    is the maximum-likelihood fit, which reaches the noise floor where orthogonal (TLS) fitting
    does not. Needs camera-frame points with z > 0.
    """
    p = _validate_points(points, 3)
    z = p[:, 2]
    if np.any(z <= 0):
        raise PlaneFitError("inverse-depth fit needs camera-frame points in front of the camera (z > 0)")
    design = np.column_stack([p[:, 0] / z, p[:, 1] / z, np.ones(len(p))])  # [N, 3]
    gram = design.T @ design  # [3, 3]
    if np.linalg.cond(gram) > 1e14:
        raise PlaneFitError(f"the {len(p)} points are collinear along their viewing rays")
    coeffs = np.linalg.solve(gram, design.T @ (1.0 / z))
    scale = float(np.linalg.norm(coeffs))
    if not np.isfinite(scale) or scale < 1e-12:
        raise PlaneFitError("inverse-depth fit passes through the camera centre")
    normal = coeffs / scale
    offset = 1.0 / scale
    centroid = p.mean(axis=0)
    point = centroid - (centroid @ normal - offset) * normal
    normal_oriented = _orient_toward_origin(normal, point)
    residuals = (p - point) @ normal_oriented
    return PlaneFit(normal_oriented, point, np.ones(len(p), dtype=bool), 0, float(np.sqrt(np.mean(residuals**2))))


def _sample_planes(
    p: FloatArray, rng: np.random.Generator, count: int, sample_size: int, scale: float
) -> tuple[FloatArray, BoolArray]:
    """Fit ``count`` planes to random subsets of ``sample_size`` points; returns planes [H, 4] (unit normal,
    offset) and which subsets gave a plane [H].

    Degenerate subsets (repeated or collinear points) get a zero normal and are never chosen; ``scale``
    is the points' magnitude (m) that the degeneracy test is relative to.
    """
    idx = rng.integers(0, len(p), size=(count, sample_size))
    subsets = p.take(idx, axis=0)  # [H, n, 3]
    planes = np.empty((count, 4))  # [H, 4]: normal, offset
    normals = planes[:, :3]
    if sample_size == 3:
        edges = subsets[:, 1:] - subsets[:, :1]  # [H, 2, 3]: p1 - p0, p2 - p0
        # a x b without np.cross's overhead: with the coordinates repeated (x y z x y), the slices 1:4
        # and 2:5 are (y z x) and (z x y), so one product difference gives all three components
        rolled = np.concatenate((edges, edges[:, :, :2]), axis=2)  # [H, 2, 5]
        a, b = rolled[:, 0], rolled[:, 1]
        np.subtract(a[:, 1:4] * b[:, 2:5], a[:, 2:5] * b[:, 1:4], out=normals)
        centroids = subsets.sum(axis=1) / 3.0
    else:
        centroids = subsets.mean(axis=1)
        centred = subsets - centroids[:, None, :]
        cov = np.einsum("hni,hnj->hij", centred, centred)  # [H, 3, 3]
        eigvals, eigvecs = np.linalg.eigh(cov)
        # second eigenvalue ~0 means the subset is collinear
        normals[:] = eigvecs[:, :, 0] * (eigvals[:, 1:2] > 1e-12 * np.maximum(eigvals[:, 2:3], 1e-300))
    norms = np.sqrt((normals * normals).sum(axis=1))  # [H]: np.linalg.norm's sum, without its overhead
    valid = norms > 1e-10 * scale**2
    # divided, not multiplied by the reciprocal: the planes are those of the sequential algorithm to the bit
    if valid.all():
        np.divide(normals, norms[:, None], out=normals)
    else:
        np.divide(normals, np.where(valid, norms, 1.0)[:, None], out=normals)
        normals[~valid] = 0.0  # degenerate subsets get a zero normal
    np.einsum("hi,hi->h", normals, centroids, out=planes[:, 3])
    return planes, valid


def _required_iterations(inlier_ratio: float, probability: float, sample_size: int) -> float:
    """k = log(1 - P) / log(1 - t^n) (paper Eq. 3)."""
    good = inlier_ratio**sample_size
    if good >= 1.0 - 1e-12:
        return 1.0
    if good <= 0.0:
        return np.inf
    # 1 - t^n rounds to 1 when t^n < ~1e-16 (few inliers, n > 3): log1p keeps k finite there
    log_miss = math.log(1.0 - good) if good > 1e-9 else math.log1p(-good)
    return math.log(1.0 - probability) / log_miss


def fit_plane_ransac(
    points: ArrayLike,
    threshold: float = 0.001,
    probability: float = 0.99,
    sample_size: int = 3,
    inlier_limit: int | None = None,
    max_iterations: int = 1000,
    refine: bool = True,
    seed: int | np.random.Generator | None = None,
    ray_fit: bool | None = None,
) -> PlaneFit:
    """RANSAC plane fit (paper Algorithm 1) with TLS per subset and an adaptive iteration count.

    threshold: inlier distance to the plane, m (1 mm, the D435's quantisation step at 0.3-1 m).
    probability: P, the wanted probability that one subset is all inliers (Eq. 2-3).
    sample_size: n points per subset (3 = exact plane; more = TLS per subset).
    inlier_limit: stop as soon as a hypothesis has this many inliers (n_limit); None = never.
    max_iterations: hard cap on hypotheses evaluated, whatever k says.
    refine: after RANSAC, refit on the inliers and re-select them until the inlier set stops changing.
    seed: seed or Generator; the same seed gives the same fit.
    ray_fit: final fit on inverse depth (see fit_plane_inverse_depth); None = when all z > 0.
    """
    if threshold <= 0 or not np.isfinite(threshold):
        raise ValueError(f"threshold must be a positive distance in m, got {threshold!r}")
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability!r}")
    if sample_size < 3:
        raise ValueError(f"sample_size must be at least 3, got {sample_size}")
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be at least 1, got {max_iterations}")
    p = _validate_points(points, sample_size)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    # Hypotheses are scored on a fixed random subset of at most _SCORING_POINTS points: the inlier
    # ratio that drives k is estimated as well from 2k points as from 6k, and the refinement below
    # uses every point.
    scoring = p if len(p) <= _SCORING_POINTS else p.take(rng.choice(len(p), _SCORING_POINTS, replace=False), axis=0)
    n_points = len(scoring)
    # [3, N] columns: reductions over a row of an [N, 3] array are several times slower
    scoring_cols = np.ascontiguousarray(scoring.T)
    # [4, N] float32: the coordinates and a row of -1, so that one product gives n . p - d
    scoring32 = np.empty((4, n_points), dtype=np.float32)
    scoring32[:3] = scoring_cols
    scoring32[3] = -1.0
    scale = max(float(np.abs(scoring_cols).max()), 1e-9)
    centred = scoring_cols - (scoring_cols.sum(axis=1) / n_points)[:, None]
    scatter = centred @ centred.T  # [3, 3]
    if not _spread_clearly_planar(scatter.tolist(), scale):
        spread = [math.sqrt(max(e, 0.0)) for e in reversed(np.linalg.eigvalsh(scatter).tolist())]
        _check_spread(spread, scale, len(p))
    best_count = -1
    best_normal = np.zeros(3)
    best_offset = 0.0
    required = np.inf
    iterations = 0
    while iterations < max_iterations and iterations < required:
        wanted = _FIRST_BATCH if iterations == 0 else required - iterations
        batch = int(min(_HYPOTHESES_PER_BATCH, max_iterations - iterations, max(wanted, 1)))
        planes, valid = _sample_planes(scoring, rng, batch, sample_size, scale)
        # float32 scoring halves memory traffic; distances of 1e-4 m at 1 m keep 3 significant digits
        offsets32 = planes.astype(np.float32) @ scoring32  # [H, N]: n . p - d
        close = np.abs(offsets32, out=offsets32) < threshold
        # a uint16 sum is 3x faster than count_nonzero along rows, and exact: at most _SCORING_POINTS (2048)
        counts_array = close.view(np.uint8).sum(axis=1, dtype=np.uint16).astype(np.intp)
        counts_array[~valid] = -1
        counts = counts_array.tolist()  # Python ints: the replay below indexes them one by one
        # Algorithm 1 evaluates one hypothesis per iteration: replay the batch in order so that
        # the iteration count and the stopping rule are those of the sequential algorithm.
        for h in range(batch):
            iterations += 1
            if counts[h] > best_count:
                best_count = counts[h]
                best_normal, best_offset = planes[h, :3], float(planes[h, 3])
                required = _required_iterations(best_count / n_points, probability, sample_size)
            if (inlier_limit is not None and best_count >= inlier_limit) or iterations >= required:
                break
        if inlier_limit is not None and best_count >= inlier_limit:
            break
    if best_count < sample_size:
        raise PlaneFitError(
            f"no plane with at least {sample_size} inliers within {threshold * 1000:.2f} mm "
            f"among {n_points} points after {iterations} iterations"
        )

    cols = scoring_cols if scoring is p else np.ascontiguousarray(p.T)
    use_ray = bool(cols[2].min() > 0) if ray_fit is None else ray_fit
    # Sets gated at the threshold are computed as p @ n on the [N, 3] rows: with a threshold equal to
    # the depth quantisation step, points one step off the plane fall in or out by rounding, and this
    # product rounds as it always did here.
    if not refine:
        inliers = np.abs(p @ best_normal - best_offset) < threshold
        point = best_normal * best_offset
        normal = _orient_toward_origin(best_normal, point)
        residuals = p[inliers] @ best_normal - best_offset
        return PlaneFit(normal, point, inliers, iterations, float(np.sqrt(np.mean(residuals**2))))

    # Inlier gate and plane settle on the scoring subset first; a few rounds on every point follow.
    subset_inliers = np.abs(scoring @ best_normal - best_offset) < threshold
    solve_subset = _MaskedPlaneSolver(scoring_cols, use_ray)
    normal, offset = solve_subset(subset_inliers)
    # The refinement gate starts above the threshold: a threshold equal to the depth quantisation step
    # (1 mm) would otherwise cut through a quantisation level and let the fit tilt itself.
    gate = _REFINE_GATE_FACTOR * threshold
    signed: FloatArray | None = None  # signed distances to the present plane, kept while it is current
    settled: BoolArray | None = None  # the inliers of every point within the gate, once the set stops changing
    for _ in range(_MAX_REFINE_ROUNDS):
        signed = _signed_distances(scoring_cols, normal, offset)
        distances = np.abs(signed)
        # When the sensor noise is wider than the threshold, the inliers' residuals are a truncated
        # Gaussian; widen the gate to 2.5 sigma of the estimated noise so the fit is not starved.
        sigma, within = _sigma_from_truncated(distances, gate)
        new_gate = max(_REFINE_GATE_FACTOR * threshold, _GATE_SIGMAS * sigma)
        new_inliers = within if new_gate == gate else distances < new_gate
        gate = new_gate
        if _settled(new_inliers, subset_inliers):
            settled = new_inliers if scoring is p else None
            break
        subset_inliers = new_inliers
        normal, offset = solve_subset(subset_inliers)
        signed = None
    if scoring is not p:
        inliers = np.abs(p @ best_normal - best_offset) < threshold
        solve = _MaskedPlaneSolver(cols, use_ray)
        for _ in range(_MAX_REFINE_ROUNDS):
            signed = _signed_distances(cols, normal, offset)
            new_inliers = np.abs(signed) < gate
            if _settled(new_inliers, inliers):
                settled = new_inliers
                break
            inliers = new_inliers
            normal, offset = solve(inliers)
            signed = None
    if signed is None:
        signed = _signed_distances(cols, normal, offset)
    final_inliers = np.abs(signed) < gate if settled is None else settled
    count = int(np.count_nonzero(final_inliers))
    weights = final_inliers.astype(np.float64) if count else np.ones(cols.shape[1])
    centroid = (cols @ weights) / float(count or cols.shape[1])
    point = centroid - (float(centroid @ normal) - offset) * normal
    residuals = signed[final_inliers] if count else np.zeros(1)
    return PlaneFit(
        normal=_orient_toward_origin(normal, point),
        point=point,
        inliers=final_inliers,
        iterations=iterations,
        rms_m=math.sqrt(float(residuals @ residuals) / len(residuals)),
    )


def _settled(new_inliers: BoolArray, inliers: BoolArray) -> bool:
    """The refinement stops: fewer than 3 inliers left, or the same inlier set as before."""
    return int(np.count_nonzero(new_inliers)) < 3 or not bool((new_inliers ^ inliers).any())


def _signed_distances(cols: FloatArray, normal: FloatArray, offset: float) -> FloatArray:
    """[N] signed distances of the points ``cols`` ([3, N], m) to ``normal . p = offset``, m."""
    return normal @ cols - offset


class _MaskedPlaneSolver:
    """Refits (normal, offset) on a subset of fixed points cheaply, by inverse depth or by TLS.

    For the inverse-depth fit the terms of every point's normal equations are computed once
    ([9, N]), so a refit on an inlier mask is one product with the mask.
    """

    def __init__(self, cols: FloatArray, use_ray: bool) -> None:
        self.cols = cols  # [3, N], m
        self.use_ray = use_ray
        if use_ray:
            # [9, N]: for the rows (u, v, 1) = (x/z, y/z, 1) and the target 1/z of 1/z = a u + b v + c,
            # the terms u u, u v, u, v v, v, u/z, v/z, 1/z and 1 of the Gram matrix and right-hand side
            terms = np.empty((9, cols.shape[1]))
            inv_z = np.divide(1.0, cols[2], out=terms[7])
            u = np.multiply(cols[0], inv_z, out=terms[2])
            v = np.multiply(cols[1], inv_z, out=terms[4])
            np.multiply(u, u, out=terms[0])
            np.multiply(u, v, out=terms[1])
            np.multiply(v, v, out=terms[3])
            np.multiply(u, inv_z, out=terms[5])
            np.multiply(v, inv_z, out=terms[6])
            terms[8] = 1.0
            self.terms = terms

    def __call__(self, mask: BoolArray) -> tuple[FloatArray, float]:
        # a product with the 0/1 mask: indexing with a boolean mask copies, and is 10x slower here
        weights = mask.astype(np.float64)
        if self.use_ray:
            solved = _solve_inverse_depth(self.terms @ weights)
            if solved is not None:
                return solved
        count = float(weights.sum())
        centroid = (self.cols @ weights) / count
        centred = (self.cols - centroid[:, None]) * weights
        normal = np.linalg.eigh(centred @ centred.T)[1][:, 0]
        return normal, float(normal @ centroid)


def _solve_inverse_depth(sums: FloatArray) -> tuple[FloatArray, float] | None:
    """(normal, offset) of 1/z = a u + b v + c from the summed terms of ``_MaskedPlaneSolver`` ([9]);
    None if singular.

    A 3x3 solve by Cramer's rule in Python floats: numpy's linalg costs ~40 us a call on a 3x3.
    """
    suu, suv, su, svv, sv, sui, svi, si, n = sums.tolist()
    # cofactors of the symmetric Gram matrix [[suu, suv, su], [suv, svv, sv], [su, sv, n]]
    c00, c01, c02 = svv * n - sv * sv, sv * su - suv * n, suv * sv - svv * su
    c11, c12, c22 = suu * n - su * su, suv * su - suu * sv, suu * svv - suv * suv
    det = suu * c00 + suv * c01 + su * c02
    if not det > 1e-12 * (suu + svv + n) ** 3:
        return None
    a = (c00 * sui + c01 * svi + c02 * si) / det
    b = (c01 * sui + c11 * svi + c12 * si) / det
    c = (c02 * sui + c12 * svi + c22 * si) / det
    scale = math.sqrt(a * a + b * b + c * c)
    if not math.isfinite(scale) or scale <= 1e-12:
        return None
    return np.array([a / scale, b / scale, c / scale]), 1.0 / scale


_GATE_SIGMAS = 2.5
_REFINE_GATE_FACTOR = 1.5
_MAX_GATE_FACTOR = 4.0  # the gate never widens beyond this many thresholds


def _sigma_from_truncated(abs_residuals: FloatArray, gate: float) -> tuple[float, BoolArray]:
    """Noise sigma of a zero-mean Gaussian from the residuals within +-gate of ``abs_residuals`` (moment
    inversion), and which residuals those are.

    The RMS of a Gaussian truncated at +-g grows with sigma toward g / sqrt(3) (uniform); the ratio
    RMS / g is inverted through a table. The sigma is at most _MAX_GATE_FACTOR * gate / _GATE_SIGMAS.
    """
    inside = abs_residuals < gate
    count = float(np.count_nonzero(inside))
    if count < 10:
        return 0.0, inside
    ratio = math.sqrt(float((abs_residuals * abs_residuals) @ inside.astype(np.float64)) / count) / gate
    # _RATIO_TABLE is increasing in sigma / gate, so interpolation inverts it (np.interp's, by hand:
    # np.interp costs more than the rest of this function on one value)
    i = bisect.bisect_left(_RATIO_LIST, ratio)
    if i == 0:
        return _SIGMA_LIST[0] * gate, inside
    if i == len(_RATIO_LIST):
        return _SIGMA_LIST[-1] * gate, inside
    r0, r1, s0, s1 = _RATIO_LIST[i - 1], _RATIO_LIST[i], _SIGMA_LIST[i - 1], _SIGMA_LIST[i]
    return (s0 + (s1 - s0) * (ratio - r0) / (r1 - r0)) * gate, inside


def _truncated_rms_ratio(sigma_over_gate: float) -> float:
    """RMS / gate of N(0, sigma^2) truncated to [-gate, gate], as a function of sigma / gate."""
    a = 1.0 / sigma_over_gate  # gate in sigmas
    pdf = np.exp(-0.5 * a * a) / np.sqrt(2 * np.pi)
    mass = math.erf(a / np.sqrt(2))
    var = 1.0 - 2 * a * pdf / mass  # variance in units of sigma^2
    return float(np.sqrt(max(var, 0.0)) * sigma_over_gate)


_SIGMA_TABLE = np.linspace(0.02, _MAX_GATE_FACTOR / _GATE_SIGMAS, 400)
_RATIO_TABLE = np.array([_truncated_rms_ratio(s) for s in _SIGMA_TABLE])
_RATIO_LIST: list[float] = _RATIO_TABLE.tolist()
_SIGMA_LIST: list[float] = _SIGMA_TABLE.tolist()
