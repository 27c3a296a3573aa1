"""Rigid transforms as 4x4 float64 arrays: ``T_a_b`` maps points in frame ``b`` into frame ``a``.

Compose as ``T_a_c = T_a_b @ T_b_c``. Rotation vectors (axis * angle, rad) are what UR controllers use.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def make_transform(rotation: ArrayLike | None = None, translation: ArrayLike | None = None) -> FloatArray:
    """4x4 transform from a 3x3 rotation and a translation (m)."""
    T = np.eye(4)
    if rotation is not None:
        R = np.asarray(rotation, dtype=float)
        if R.shape != (3, 3):
            raise ValueError(f"rotation must be 3x3, got {R.shape}")
        T[:3, :3] = R
    if translation is not None:
        t = np.asarray(translation, dtype=float).reshape(-1)
        if t.shape != (3,):
            raise ValueError(f"translation must have 3 elements, got {t.shape}")
        T[:3, 3] = t
    return T


def check_transform(T: ArrayLike, name: str = "T", atol: float = 1e-6) -> FloatArray:
    """Return T as a float64 4x4 array, or raise ValueError naming ``name`` if it is not rigid."""
    M = np.asarray(T, dtype=float)
    if M.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} contains NaN or inf")
    R = M[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=atol) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation is not orthonormal with det +1")
    if not np.allclose(M[3], [0, 0, 0, 1], atol=atol):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {M[3]}")
    return M


def invert(T: ArrayLike) -> FloatArray:
    """Inverse of a rigid transform (T_b_a from T_a_b)."""
    M = np.asarray(T, dtype=float)
    R, t = M[:3, :3], M[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def compose(*transforms: ArrayLike) -> FloatArray:
    """Left-to-right product: compose(T_a_b, T_b_c) == T_a_c."""
    out = np.eye(4)
    for T in transforms:
        out = out @ np.asarray(T, dtype=float)
    return out


def transform_points(T_a_b: ArrayLike, points_b: ArrayLike) -> FloatArray:
    """Map points [N, 3] (or [3]) from frame b to frame a."""
    T = np.asarray(T_a_b, dtype=float)
    p = np.asarray(points_b, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def rotate_vectors(T_a_b: ArrayLike, vectors_b: ArrayLike) -> FloatArray:
    """Rotate direction vectors [N, 3] (or [3]) from frame b to frame a (no translation)."""
    return np.asarray(vectors_b, dtype=float) @ np.asarray(T_a_b, dtype=float)[:3, :3].T


def rotation_from_rotvec(rotvec: ArrayLike) -> FloatArray:
    """Rodrigues: rotation vector (axis * angle, rad) to a 3x3 rotation matrix."""
    r = np.asarray(rotvec, dtype=float).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        K = _skew(r)
        return np.eye(3) + K  # first order; exact to machine precision at this angle
    k = r / theta
    K = _skew(k)
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def rotvec_from_rotation(R: ArrayLike) -> FloatArray:
    """3x3 rotation matrix to rotation vector (rad), angle in [0, pi]; stable near 0 and pi."""
    M = np.asarray(R, dtype=float)
    w = np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])  # 2 sin(theta) axis
    cos_theta = float(np.clip((np.trace(M) - 1.0) / 2.0, -1.0, 1.0))
    # atan2, not arccos: near pi, sin(theta) from an arccos angle is off by ~1e-8 relative
    theta = float(np.arctan2(np.linalg.norm(w) / 2.0, cos_theta))
    if theta < 1e-7:
        return w / 2.0
    if np.pi - theta < 1e-4:
        # Near pi the antisymmetric part vanishes: the axis comes from the symmetric part,
        # (M + M^T) / 2 = cos(theta) I + (1 - cos(theta)) k k^T, and only its sign from w.
        kk = ((M + M.T) / 2.0 - cos_theta * np.eye(3)) / (1.0 - cos_theta)
        i = int(np.argmax(np.diag(kk)))
        axis = kk[:, i] / np.linalg.norm(kk[:, i])
        if float(axis @ w) < 0.0:
            axis = -axis
        return axis * theta
    return w / np.linalg.norm(w) * theta


def pose_from_ur(pose_vector: ArrayLike) -> FloatArray:
    """UR pose vector ``[x, y, z, rx, ry, rz]`` (m, rotation vector in rad) to a 4x4 transform."""
    v = np.asarray(pose_vector, dtype=float).reshape(-1)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise ValueError(f"UR pose vector must be 6 finite numbers, got {pose_vector!r}")
    return make_transform(rotation_from_rotvec(v[3:]), v[:3])


def pose_to_ur(T: ArrayLike) -> FloatArray:
    """4x4 transform to a UR pose vector ``[x, y, z, rx, ry, rz]``."""
    M = np.asarray(T, dtype=float)
    return np.concatenate([M[:3, 3], rotvec_from_rotation(M[:3, :3])])


def rotation_angle(R_a: ArrayLike, R_b: ArrayLike | None = None) -> float:
    """Angle (rad) of the relative rotation R_a^T R_b (or of R_a itself when R_b is None)."""
    A = np.asarray(R_a, dtype=float)[:3, :3]
    rel = A if R_b is None else A.T @ np.asarray(R_b, dtype=float)[:3, :3]
    return float(np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0)))


def angle_between(a: ArrayLike, b: ArrayLike) -> float:
    """Angle (rad) between two vectors, robust near 0 and pi."""
    u = np.asarray(a, dtype=float)
    w = np.asarray(b, dtype=float)
    return float(np.arctan2(np.linalg.norm(np.cross(u, w)), np.dot(u, w)))


def look_along(
    normal: ArrayLike,
    target_point: ArrayLike,
    standoff_m: float,
    up_hint: ArrayLike | None = None,
) -> FloatArray:
    """Camera pose (T_frame_camera) looking straight at ``target_point`` on a surface with ``normal``.

    The camera sits ``standoff_m`` along ``normal`` from the target and its optical axis (+z) points
    along ``-normal``. ``up_hint`` picks the roll: the camera's -y (image up) is as close to it as
    possible (default: the frame's +z; +x or +y when that is parallel to the axis). All vectors
    are expressed in the same frame as the result (for example the robot base).
    """
    n = np.asarray(normal, dtype=float).reshape(3)
    norm = np.linalg.norm(n)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"look_along: normal must be a non-zero finite vector, got {normal!r}")
    if not np.isfinite(standoff_m) or standoff_m <= 0:
        raise ValueError(f"look_along: standoff_m must be positive, got {standoff_m!r}")
    n = n / norm
    z_axis = -n
    hint = np.array([0.0, 0.0, 1.0]) if up_hint is None else np.asarray(up_hint, dtype=float).reshape(3)
    if float(np.linalg.norm(np.cross(hint, z_axis))) < 1e-6 * max(float(np.linalg.norm(hint)), 1e-12):
        hint = np.array([1.0, 0.0, 0.0]) if abs(z_axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    # image up (-y) toward the hint, projected onto the image plane
    up = hint - np.dot(hint, z_axis) * z_axis
    y_axis = -up / np.linalg.norm(up)
    x_axis = np.cross(y_axis, z_axis)
    R = np.stack([x_axis, y_axis, z_axis], axis=1)
    position = np.asarray(target_point, dtype=float).reshape(3) + standoff_m * n
    return make_transform(R, position)


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
