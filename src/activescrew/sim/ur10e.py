"""UR10e kinematics in pure numpy: official DH parameters, forward and analytic inverse kinematics.

Frames: ``base`` is the robot base (DH frame 0), the flange is DH frame 6 (UR's ``tool0``).
Angles in rad, lengths in m. Usable by the simulator and by the hardware adapter alike.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# Universal Robots' published DH parameters for the UR10e (standard DH convention).
D = np.array([0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655])  # link offsets d_i, m
A = np.array([0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0])  # link lengths a_i, m
ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])  # link twists, rad
JOINT_LIMIT_RAD = 2.0 * math.pi  # every joint: +-360 deg
# Max joint speeds: base and shoulder 120 deg/s, elbow and wrists 180 deg/s.
MAX_JOINT_SPEED_RAD_S = np.radians([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
REACH_M = 1.3  # rated reach, m
# Radii of the capsules that stand in for the links (base, upper arm, forearm, wrist 1-3), m.
LINK_RADII_M = (0.095, 0.075, 0.06, 0.05, 0.05, 0.045)
# Below this |sin q5| (read from the pose) the wrist is singular: q4 and q6 only matter as their sum, and
# q6 is kept from the hint. Rounding leaves about 1e-16 in the entries it is read from.
_WRIST_SINGULAR_SIN = 1e-12


def _dh(theta: float, d: float, a: float, alpha: float) -> FloatArray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _joints(q: ArrayLike) -> FloatArray:
    arr = np.asarray(q, dtype=float).reshape(-1)
    if arr.shape != (6,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"UR10e joint vector must be 6 finite angles (rad), got {q!r}")
    return arr


def joint_frames(q: ArrayLike) -> list[FloatArray]:
    """T_base_i for DH frames i = 0..6 (frame 6 is the flange)."""
    qs = _joints(q)
    frames = [np.eye(4)]
    for i in range(6):
        frames.append(frames[-1] @ _dh(qs[i], D[i], A[i], ALPHA[i]))
    return frames


def forward(q: ArrayLike) -> FloatArray:
    """T_base_flange (4x4) for joint angles q [6] (rad)."""
    return joint_frames(q)[-1]


def link_segments(q: ArrayLike) -> list[tuple[FloatArray, FloatArray, float]]:
    """Capsules (start m, end m, radius m) in the base frame that enclose the arm's links.

    The real UR10e carries its upper arm and forearm on a 176 mm shoulder offset along the joint
    axes; the DH frames fold that offset into d4, so the capsules follow the joint axes explicitly.
    """
    f = joint_frames(q)
    o = [T[:3, 3] for T in f]
    z = [T[:3, 2] for T in f]
    shoulder = o[1] + 0.176 * z[1]  # upper arm runs beside the shoulder joint
    elbow = o[2] + 0.176 * z[1]
    wrist1 = o[3] + 0.176 * z[1]
    return [
        (np.array([0.0, 0.0, 0.0]), o[1], LINK_RADII_M[0]),
        (shoulder, elbow, LINK_RADII_M[1]),
        (elbow, wrist1, LINK_RADII_M[2]),
        (wrist1, o[4], LINK_RADII_M[3]),
        (o[4], o[5], LINK_RADII_M[4]),
        (o[5], o[6] - 0.02 * z[6], LINK_RADII_M[5]),
    ]


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def inverse(T_base_flange: ArrayLike, q_hint: ArrayLike | None = None, tol: float = 1e-9) -> list[FloatArray]:
    """All analytic IK solutions (up to 8) for a flange pose, each within the joint limits.

    Each joint is shifted by multiples of 2 pi to lie as close as possible to ``q_hint`` (default 0).
    Solutions are sorted by their largest joint move from ``q_hint``. Singular wrists (sin q5 = 0)
    keep q6 from the hint. An empty list means the pose is out of reach.
    """
    T = np.asarray(T_base_flange, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"inverse: T_base_flange must be a finite 4x4 transform, got shape {T.shape}")
    hint = np.zeros(6) if q_hint is None else _joints(q_hint)
    d1, d4, d5, d6 = D[0], D[3], D[4], D[5]
    a2, a3 = A[1], A[2]
    p05 = T[:3, 3] - d6 * T[:3, 2]  # wrist centre (origin of DH frame 5)
    r = math.hypot(p05[0], p05[1])
    if r < d4 - tol:
        return []
    phi = math.atan2(p05[1], p05[0])
    s = math.asin(min(1.0, d4 / r))
    solutions: list[FloatArray] = []
    for q1 in (phi + s, phi + math.pi - s):
        T01 = _dh(q1, d1, 0.0, ALPHA[0])
        T16 = np.linalg.inv(T01) @ T
        c5 = float(np.clip(T16[2, 2], -1.0, 1.0))
        if abs(T16[2, 2]) > 1.0 + 1e-6:
            continue
        # |sin q5| read off the rotation itself: acos of a cosine rounded to 1 - 1 ulp gives q5 = 1.5e-8,
        # whose sine alone would not mark the wrist singular, and q6 would come from rounding noise
        wrist_singular = math.hypot(T16[2, 0], T16[2, 1]) < _WRIST_SINGULAR_SIN
        for sign5 in (1.0, -1.0):
            q5 = sign5 * math.acos(c5)
            s5 = math.sin(q5)
            singular = abs(s5) < 1e-9 or wrist_singular
            q6 = float(hint[5]) if singular else math.atan2(-T16[2, 1] / s5, T16[2, 0] / s5)
            T45 = _dh(q5, d5, 0.0, ALPHA[4])
            T56 = _dh(q6, d6, 0.0, ALPHA[5])
            T14 = T16 @ np.linalg.inv(T45 @ T56)
            px, py = T14[0, 3], T14[1, 3]  # origin of frame 3 in frame 1 lies in its x-y plane
            c3 = (px * px + py * py - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
            if abs(c3) > 1.0 + 1e-9:
                continue
            c3 = float(np.clip(c3, -1.0, 1.0))
            for sign3 in (1.0, -1.0):
                q3 = sign3 * math.acos(c3)
                q2 = math.atan2(py, px) - math.atan2(a3 * math.sin(q3), a2 + a3 * math.cos(q3))
                q234 = math.atan2(T14[1, 0], T14[0, 0])
                q4 = q234 - q2 - q3
                branch = _closest_branch(np.array([q1, q2, q3, q4, q5, q6]), hint)
                if branch is not None and np.allclose(forward(branch), T, atol=1e-6):
                    solutions.append(branch)
    unique: list[FloatArray] = []
    for q in solutions:
        if not any(np.allclose(q, u, atol=1e-9) for u in unique):
            unique.append(q)
    unique.sort(key=lambda q: float(np.max(np.abs(q - hint))))
    return unique


def _closest_branch(q: FloatArray, hint: FloatArray) -> FloatArray | None:
    out = np.empty(6)
    for i in range(6):
        base = hint[i] + _wrap(q[i] - hint[i])
        candidates = [base + k * 2.0 * math.pi for k in (-1, 0, 1)]
        inside = [c for c in candidates if abs(c) <= JOINT_LIMIT_RAD + 1e-12]
        if not inside:
            return None
        out[i] = min(inside, key=lambda c: abs(c - hint[i]))
    return out


def ik_closest(T_base_flange: ArrayLike, q_current: ArrayLike) -> FloatArray | None:
    """The IK solution with the smallest largest-joint move from ``q_current``, or None if unreachable."""
    sols = inverse(T_base_flange, q_current)
    return sols[0] if sols else None


def joint_move_duration(q_from: ArrayLike, q_to: ArrayLike, speed_scale: float = 1.0) -> float:
    """Time (s) of a synchronised joint move at the UR10e's maximum joint speeds times ``speed_scale``."""
    if isinstance(speed_scale, bool) or not isinstance(speed_scale, int | float) or not 0.0 < speed_scale < math.inf:
        raise ValueError(f"joint_move_duration: speed_scale must be a positive finite number, got {speed_scale!r}")
    dq = np.abs(_joints(q_to) - _joints(q_from))
    return float(np.max(dq / (MAX_JOINT_SPEED_RAD_S * speed_scale)))
