"""A minimal rendered calibration cell: an ideal arm and a pinhole camera looking at a ChArUco board.

The camera image is the board warped by the exact homography of the current camera pose (see
:func:`render_view`), so detection, PnP and the hand-eye solver run on real pixels with a known
answer. It needs neither MuJoCo nor a robot; the MuJoCo cell (``activescrew.sim``) is the fuller test.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.calibration.charuco import CharucoBoardSpec, render_view
from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import check_transform, make_transform, rotation_from_rotvec
from activescrew.hardware.interfaces import Arm, Camera, MoveResult, RGBDFrame
from activescrew.hardware.safety import SafetyLimits, UnsafeMotion, plan_steps

FloatArray = NDArray[np.float64]


class SyntheticArm(Arm):
    """An arm that reaches every commanded pose through the safety envelope; optional pose noise."""

    def __init__(
        self,
        T_base_tcp: ArrayLike,
        T_tcp_camera: ArrayLike,
        limits: SafetyLimits | None = None,
        rng: np.random.Generator | None = None,
        pose_noise_m: float = 0.0,
        pose_noise_rad: float = 0.0,
        speed_m_s: float = 0.1,
    ) -> None:
        self._T = check_transform(T_base_tcp, "T_base_tcp").copy()
        self._T_tcp_camera = check_transform(T_tcp_camera, "T_tcp_camera").copy()
        self.limits = limits or SafetyLimits()
        self._rng = rng or np.random.default_rng(0)
        self._noise = (pose_noise_m, pose_noise_rad)
        self._speed = speed_m_s
        self.segments_sent = 0

    def connect(self) -> None:
        pass  # nothing to open

    def disconnect(self) -> None:
        pass

    def tcp_pose(self) -> FloatArray:
        """The pose the arm reports: the true pose with the configured repeatability noise."""
        sm, sr = self._noise
        if sm == 0 and sr == 0:
            return self._T.copy()
        noise = make_transform(rotation_from_rotvec(self._rng.normal(0, sr, 3)), self._rng.normal(0, sm, 3))
        return self._T @ noise

    def true_tcp_pose(self) -> FloatArray:
        return self._T.copy()

    def joint_positions(self) -> FloatArray:
        return np.zeros(6)  # no kinematic model here

    def move_to(self, T_base_tcp: ArrayLike) -> MoveResult:
        steps = plan_steps(self._T, T_base_tcp, self.limits)
        distance = 0.0
        for command in steps:
            distance += float(np.linalg.norm(command[:3, 3] - self._T[:3, 3]))
            self._T = command
            self.segments_sent += 1
        return MoveResult(T_base_tcp=self._T.copy(), duration_s=distance / self._speed, clamped=len(steps) > 1)

    def stop(self) -> None:
        pass  # moves are instantaneous

    @property
    def T_tcp_camera(self) -> FloatArray:
        return self._T_tcp_camera.copy()

    def camera_pose(self) -> FloatArray:
        """The true camera pose (used to render; not the noisy reported one)."""
        return self._T @ self._T_tcp_camera


class SyntheticBoardCamera(Camera):
    """Renders the board as seen from ``arm``'s true camera pose; depth is the board plane's."""

    def __init__(
        self,
        arm: SyntheticArm,
        spec: CharucoBoardSpec,
        T_base_board: ArrayLike,
        intrinsics: Intrinsics | None = None,
        rng: np.random.Generator | None = None,
        noise_std: float = 2.0,
    ) -> None:
        self.arm = arm
        self.spec = spec
        self.T_base_board = check_transform(T_base_board, "T_base_board").copy()
        self._intrinsics = intrinsics or Intrinsics.d435()
        self._rng = rng or np.random.default_rng(1)
        self._noise = noise_std
        self._t = 0.0

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        pass

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def read(self) -> RGBDFrame:
        T_base_camera = self.arm.camera_pose()
        T_camera_board = np.linalg.inv(T_base_camera) @ self.T_base_board
        if T_camera_board[2, 3] <= 0:
            raise UnsafeMotion("synthetic camera is behind the board")
        rgb = render_view(self.spec, self._intrinsics, T_camera_board, self._rng, self._noise)
        self._t += 1.0 / 30.0
        depth = np.zeros((self._intrinsics.height, self._intrinsics.width), np.float32)
        return RGBDFrame(rgb=rgb, depth_m=depth, intrinsics=self._intrinsics, T_base_camera=T_base_camera,
                         timestamp_s=self._t)  # fmt: skip
