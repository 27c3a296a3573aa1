"""Eye-in-hand calibration: solve ``T_tcp_camera`` from arm poses and ChArUco board poses.

For view i the arm reports ``T_base_tcp[i]`` and the camera sees the board at ``T_camera_board[i]``;
the board is fixed, so ``T_base_tcp[i] @ X @ T_camera_board[i]`` is the same for every i. X is
solved with ``cv2.calibrateHandEye`` by several methods; the one whose prediction reprojects the
board corners best is kept, and the spread between methods is reported as their agreement.
Lengths in m (mm in reports), angles in rad (deg in reports), pixels in px.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.calibration.charuco import BoardDetector, BoardObservation, CharucoBoardSpec
from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import (
    invert,
    look_along,
    make_transform,
    rotation_angle,
    rotation_from_rotvec,
    rotvec_from_rotation,
    transform_points,
)
from activescrew.hardware.interfaces import (
    Arm,
    Camera,
    CollisionError,
    DeviceError,
    MoveResult,
    UnreachablePose,
)
from activescrew.hardware.safety import SafetyLimits, UnsafeMotion, check_standoff

FloatArray = NDArray[np.float64]

METHODS: dict[str, int] = {
    "TSAI": cv2.CALIB_HAND_EYE_TSAI,
    "PARK": cv2.CALIB_HAND_EYE_PARK,
    "HORAUD": cv2.CALIB_HAND_EYE_HORAUD,
    "ANDREFF": cv2.CALIB_HAND_EYE_ANDREFF,
    "DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS,
}


@dataclass(frozen=True)
class PoseGenConfig:
    """Where calibration views are taken: camera on a sphere cap around the board centre."""

    n_poses: int = 15  # number of views
    distance_range_m: tuple[float, float] = (0.35, 0.55)  # camera to board centre, m
    max_tilt_rad: float = math.radians(35.0)  # largest angle between view axis and board normal, rad
    max_roll_rad: float = math.radians(40.0)  # largest rotation about the view axis, rad
    aim_jitter_m: float = 0.03  # the aim point wanders this far from the board centre, m
    max_attempts: int = 2000  # candidate poses tried before giving up

    def __post_init__(self) -> None:
        lo, hi = self.distance_range_m
        if self.n_poses < 3:
            raise ValueError(f"PoseGenConfig.n_poses must be >= 3 (hand-eye needs 3 views), got {self.n_poses}")
        if not 0 < lo <= hi:
            raise ValueError(f"PoseGenConfig.distance_range_m must be 0 < min <= max, got {self.distance_range_m}")
        if not 0 <= self.max_tilt_rad < math.pi / 2:
            raise ValueError(f"PoseGenConfig.max_tilt_rad must be in [0, pi/2), got {self.max_tilt_rad}")


def generate_views(
    T_base_board: ArrayLike,
    spec: CharucoBoardSpec,
    T_tcp_camera_nominal: ArrayLike,
    rng: np.random.Generator,
    config: PoseGenConfig | None = None,
    limits: SafetyLimits | None = None,
    up_hint_base: ArrayLike | None = None,
) -> list[FloatArray]:
    """TCP targets (T_base_tcp) whose camera looks at the board from a sphere cap; each passes the limits.

    ``T_tcp_camera_nominal`` only aims the camera (a rough mount drawing is enough). The views spread
    in tilt direction and roll so that the hand-eye problem is well conditioned. ``up_hint_base`` is
    the direction (base frame) image-up should roughly keep, e.g. the start pose's; rolls are about it.
    """
    cfg = config or PoseGenConfig()
    lim = limits or SafetyLimits()
    T_b = np.asarray(T_base_board, dtype=float)
    T_cam_tcp = invert(np.asarray(T_tcp_camera_nominal, dtype=float))
    centre = transform_points(T_b, spec.center_board)
    normal = -T_b[:3, 2]  # the printed side faces the board's -z
    plane_point = T_b[:3, 3]
    x_b, y_b = T_b[:3, 0], T_b[:3, 1]
    up = -y_b if up_hint_base is None else np.asarray(up_hint_base, dtype=float).reshape(3)
    targets: list[FloatArray] = []
    for _attempt in range(cfg.max_attempts):
        if len(targets) == cfg.n_poses:
            break
        k = len(targets)
        # spread tilt directions evenly (golden angle) and tilt magnitudes over the cap
        azimuth = k * 2.399963229728653 + rng.uniform(-0.3, 0.3)
        tilt = cfg.max_tilt_rad * math.sqrt(rng.uniform(0.15, 1.0))
        axis = math.cos(azimuth) * x_b + math.sin(azimuth) * y_b
        direction = rotation_from_rotvec(axis * tilt) @ normal
        distance = rng.uniform(*cfg.distance_range_m)
        aim = centre + rng.uniform(-cfg.aim_jitter_m, cfg.aim_jitter_m, 3) * np.array([1.0, 1.0, 0.0])
        T_base_camera = look_along(direction, aim, distance, up_hint=up)
        roll = rng.uniform(-cfg.max_roll_rad, cfg.max_roll_rad)
        T_base_camera = T_base_camera @ make_transform(rotation_from_rotvec([0.0, 0.0, roll]))
        T_base_tcp = T_base_camera @ T_cam_tcp
        try:
            lim.check_position(T_base_tcp[:3, 3], "calibration view TCP")
            check_standoff(T_base_camera, plane_point, normal, lim)
        except UnsafeMotion:
            continue
        targets.append(T_base_tcp)
    if len(targets) < cfg.n_poses:
        raise UnsafeMotion(
            f"only {len(targets)} of {cfg.n_poses} calibration views fit the safety limits; "
            "move the board or widen PoseGenConfig"
        )
    return targets


@dataclass
class CalibrationView:
    """One captured view: where the arm was and what the camera saw."""

    T_base_tcp: FloatArray  # TCP pose reported by the arm at capture
    observation: BoardObservation  # the detected board


def capture_views(
    arm: Arm,
    camera: Camera,
    targets: Sequence[ArrayLike],
    detector: BoardDetector,
    settle_frames: int = 1,
    log: Callable[[str], None] | None = None,
) -> list[CalibrationView]:
    """Move to each target (through the arm's safety envelope), grab a frame and detect the board.

    Views where the board is not found, or a target the arm refuses as unsafe, are skipped and logged.
    """
    say = log or (lambda _msg: None)
    views: list[CalibrationView] = []
    for i, target in enumerate(targets):
        try:
            move_fully(arm, np.asarray(target, dtype=float))
        except UnsafeMotion as exc:
            say(f"view {i}: skipped, unsafe: {exc.reason}")
            continue
        except (UnreachablePose, CollisionError) as exc:
            say(f"view {i}: skipped: {exc}")
            continue
        for _ in range(settle_frames):
            camera.read()  # frames queued during the motion
        frame = camera.read()
        T_base_tcp = arm.tcp_pose()
        obs = detector.detect(frame.rgb, frame.intrinsics)
        if obs is None:
            say(f"view {i}: board not found")
            continue
        say(f"view {i}: {len(obs.corner_ids)} corners, PnP RMS {obs.reprojection_rms_px:.3f} px")
        views.append(CalibrationView(T_base_tcp=T_base_tcp, observation=obs))
    return views


def move_fully(arm: Arm, T_base_tcp: FloatArray, max_calls: int = 10_000) -> MoveResult:
    """Call ``arm.move_to`` until it reports an unclamped move (adapters that take one capped step per call)."""
    result = arm.move_to(T_base_tcp)
    for _ in range(max_calls):
        if not result.clamped:
            break
        result = arm.move_to(T_base_tcp)
    return result


@dataclass
class HandEyeSolution:
    """Result of :func:`solve_hand_eye`."""

    T_tcp_camera: FloatArray  # chosen solution
    method: str  # its cv2 method name
    per_method: dict[str, FloatArray]  # every method's T_tcp_camera
    reprojection_rms_px: dict[str, float]  # per method: board corners predicted through the arm, px
    agreement_mm: float  # largest translation difference between any method and the chosen one, mm
    agreement_deg: float  # largest rotation difference between any method and the chosen one, deg
    board_spread_mm: float  # RMS scatter of the implied fixed board position (chosen method), mm
    board_spread_deg: float  # RMS scatter of the implied board orientation, deg
    n_views: int
    T_base_board: FloatArray = field(default_factory=lambda: np.eye(4))  # board pose implied by the solution


def _mean_pose(Ts: Sequence[FloatArray]) -> FloatArray:
    t = np.mean([T[:3, 3] for T in Ts], axis=0)
    R0 = Ts[0][:3, :3]
    w = np.mean([rotvec_from_rotation(R0.T @ T[:3, :3]) for T in Ts], axis=0)
    return make_transform(R0 @ rotation_from_rotvec(w), t)


def _board_consistency(
    views: Sequence[CalibrationView], X: FloatArray, K: FloatArray
) -> tuple[FloatArray, float, float, float]:
    """Implied board pose, its RMS scatter (m, rad) and the corners reprojected through the arm (px)."""
    boards = [v.T_base_tcp @ X @ v.observation.T_camera_board for v in views]
    T_mean = _mean_pose(boards)
    dt = [np.linalg.norm(B[:3, 3] - T_mean[:3, 3]) for B in boards]
    dr = [rotation_angle(B, T_mean) for B in boards]
    sq_err, count = 0.0, 0
    for v in views:
        pts = transform_points(invert(X) @ invert(v.T_base_tcp) @ T_mean, v.observation.object_points_m)
        if np.any(pts[:, 2] <= 1e-6):
            return T_mean, float("inf"), float("inf"), float("inf")
        proj = pts[:, :2] / pts[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
        sq_err += float(np.sum((proj - v.observation.corners_px) ** 2))
        count += len(pts)
    rms_px = math.sqrt(sq_err / max(count, 1))
    return T_mean, float(np.sqrt(np.mean(np.square(dt)))), float(np.sqrt(np.mean(np.square(dr)))), rms_px


def solve_hand_eye(
    views: Sequence[CalibrationView],
    intrinsics: Intrinsics,
    methods: Sequence[str] = tuple(METHODS),
) -> HandEyeSolution:
    """``T_tcp_camera`` from at least 3 views (use 10+ with varied rotations)."""
    if len(views) < 3:
        raise ValueError(f"hand-eye calibration needs at least 3 views with the board, got {len(views)}")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown hand-eye method {unknown[0]!r}; choose from {', '.join(METHODS)}")
    R_g2b = [v.T_base_tcp[:3, :3] for v in views]
    t_g2b = [v.T_base_tcp[:3, 3].reshape(3, 1) for v in views]
    R_t2c = [v.observation.T_camera_board[:3, :3] for v in views]
    t_t2c = [v.observation.T_camera_board[:3, 3].reshape(3, 1) for v in views]
    per_method: dict[str, FloatArray] = {}
    rms: dict[str, float] = {}
    stats: dict[str, tuple[FloatArray, float, float]] = {}
    for name in methods:
        R, t = cv2.calibrateHandEye(R_g2b, t_g2b, R_t2c, t_t2c, method=METHODS[name])
        X = make_transform(R, np.asarray(t).reshape(3))
        if not np.all(np.isfinite(X)):
            continue
        per_method[name] = X
        T_board, spread_t, spread_r, rms_px = _board_consistency(views, X, intrinsics.matrix)
        rms[name] = rms_px
        stats[name] = (T_board, spread_t, spread_r)
    if not per_method:
        raise ValueError("every hand-eye method failed; check that the views differ in rotation")
    best = min(rms, key=lambda k: rms[k])
    X_best = per_method[best]
    agree_t = max(float(np.linalg.norm(X[:3, 3] - X_best[:3, 3])) for X in per_method.values())
    agree_r = max(rotation_angle(X, X_best) for X in per_method.values())
    T_board, spread_t, spread_r = stats[best]
    return HandEyeSolution(
        T_tcp_camera=X_best,
        method=best,
        per_method=per_method,
        reprojection_rms_px=rms,
        agreement_mm=agree_t * 1000.0,
        agreement_deg=math.degrees(agree_r),
        board_spread_mm=spread_t * 1000.0,
        board_spread_deg=math.degrees(spread_r),
        n_views=len(views),
        T_base_board=T_board,
    )


def check_intrinsics(
    views: Sequence[CalibrationView], stream: Intrinsics, fix_distortion: bool = True
) -> dict[str, float]:
    """Calibrate the camera from the board views (cv2.calibrateCamera) and compare with the stream's.

    Returns fx, fy, cx, cy as estimated, their differences from the stream's intrinsics (px) and the
    RMS reprojection error (px). Starts from the stream intrinsics; distortion is held at zero by
    default (the D435 colour stream reports none).
    """
    if len(views) < 3:
        raise ValueError(f"intrinsics check needs at least 3 views, got {len(views)}")
    obj = [v.observation.object_points_m.astype(np.float32) for v in views]
    img = [v.observation.corners_px.astype(np.float32) for v in views]
    flags = cv2.CALIB_USE_INTRINSIC_GUESS
    if fix_distortion:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
    rms, K, dist, _, _ = cv2.calibrateCamera(
        obj, img, (stream.width, stream.height), stream.matrix.copy(), np.zeros(5), flags=flags
    )
    out: dict[str, Any] = {
        "rms_px": float(rms),
        "fx": float(K[0, 0]),
        "fy": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "d_fx_px": float(K[0, 0] - stream.fx),
        "d_fy_px": float(K[1, 1] - stream.fy),
        "d_cx_px": float(K[0, 2] - stream.cx),
        "d_cy_px": float(K[1, 2] - stream.cy),
    }
    if not fix_distortion:
        out["distortion"] = [float(d) for d in np.asarray(dist).reshape(-1)]
    return out


def pose_error(T_est: ArrayLike, T_true: ArrayLike) -> tuple[float, float]:
    """Translation (mm) and rotation (deg) difference between two transforms."""
    A, B = np.asarray(T_est, dtype=float), np.asarray(T_true, dtype=float)
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3]) * 1000.0), math.degrees(rotation_angle(A, B))


def T_flange_tcp_of(arm: Arm) -> FloatArray:
    """The arm's TCP in its flange frame when it says (URArm, the simulator), else identity."""
    T = getattr(arm, "T_flange_tcp", None)
    if T is None:
        return np.eye(4)
    if callable(T):
        T = T()
    return np.asarray(T, dtype=float)


def board_pose_from_first_view(arm: Arm, camera: Camera, detector: BoardDetector,
                               T_tcp_camera_nominal: ArrayLike) -> FloatArray:  # fmt: skip
    """Rough T_base_board from the current view (to aim the generated views); raises if not seen."""
    frame = camera.read()
    obs = detector.detect(frame.rgb, frame.intrinsics)
    if obs is None:
        raise DeviceError("the ChArUco board is not visible from the start pose; jog the arm so it is")
    return arm.tcp_pose() @ np.asarray(T_tcp_camera_nominal, dtype=float) @ obs.T_camera_board
