"""ChArUco board: definition, rendering (board image and pinhole views of it), detection and pose.

Board frame (OpenCV's): origin at the board's top-left outer corner, +x along the squares' rows,
+y down the board as printed, +z into the board (so a camera facing the printed side sees +z away
from itself). ``T_camera_board`` maps board points (m) into the camera's optical frame.
Images are RGB uint8 (CONVENTIONS.md); conversion to grey happens here, at OpenCV's boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import make_transform

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A ChArUco board. Use an odd ``squares_y`` so OpenCV's pre/post-4.6 patterns agree."""

    squares_x: int = 7  # chessboard squares along x
    squares_y: int = 5  # chessboard squares along y (odd: see the class docstring)
    square_length_m: float = 0.04  # side of one chessboard square, m (measure the print!)
    marker_length_m: float = 0.03  # side of one ArUco marker, m
    dictionary: str = "DICT_5X5_100"  # cv2.aruco predefined dictionary name

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"CharucoBoardSpec needs at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not 0 < self.marker_length_m < self.square_length_m:
            raise ValueError(
                f"CharucoBoardSpec: need 0 < marker_length_m ({self.marker_length_m}) "
                f"< square_length_m ({self.square_length_m})"
            )
        if not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"CharucoBoardSpec.dictionary: unknown cv2.aruco dictionary {self.dictionary!r}")

    @property
    def size_m(self) -> tuple[float, float]:
        """Board width and height, m."""
        return self.squares_x * self.square_length_m, self.squares_y * self.square_length_m

    @property
    def center_board(self) -> FloatArray:
        """Centre of the board in the board frame, m."""
        w, h = self.size_m
        return np.array([w / 2, h / 2, 0.0])

    def board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_length_m, self.marker_length_m, dictionary
        )

    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)


def render_board_image(spec: CharucoBoardSpec, px_per_m: float) -> NDArray[np.uint8]:
    """The board as a grey image with no margin, a whole number of pixels per square.

    The scale is snapped so a square is ``round(square_length_m * px_per_m)`` px (OpenCV needs a whole
    number); the image width divided by the board width gives the exact scale used.
    """
    square_px = max(round(spec.square_length_m * px_per_m), 4)
    size = (spec.squares_x * square_px, spec.squares_y * square_px)
    return np.asarray(spec.board().generateImage(size, marginSize=0, borderBits=1), dtype=np.uint8)


def render_view(
    spec: CharucoBoardSpec,
    intrinsics: Intrinsics,
    T_camera_board: ArrayLike,
    rng: np.random.Generator | None = None,
    noise_std: float = 2.0,
    background: int = 90,
    px_per_m: float | None = None,
) -> NDArray[np.uint8]:
    """RGB image of the board seen by a pinhole camera at ``T_camera_board`` (exact homography warp).

    ``noise_std`` adds Gaussian grey-level noise (needs ``rng``). The board image is rendered at
    about twice the finest view resolution and pre-blurred, so the warp does not alias.
    """
    T = np.asarray(T_camera_board, dtype=float)
    if px_per_m is None:
        depth = max(float(T[2, 3]) - max(spec.size_m), 0.05)
        px_per_m = min(2.0 * intrinsics.fx / depth, 12000.0)
    board_img = render_board_image(spec, px_per_m)
    px_per_m = board_img.shape[1] / spec.size_m[0]  # the snapped scale
    scale = px_per_m * max(float(T[2, 3]), 0.05) / intrinsics.fx  # board px per view px, roughly
    if scale > 1.0:
        board_img = np.asarray(cv2.GaussianBlur(board_img, (0, 0), sigmaX=0.5 * scale), dtype=np.uint8)
    # board pixel index (i, j) has its centre at ((i + 0.5), (j + 0.5)) / px_per_m on the board
    S = np.array([[1 / px_per_m, 0, 0.5 / px_per_m], [0, 1 / px_per_m, 0.5 / px_per_m], [0, 0, 1]])
    H = intrinsics.matrix @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]) @ S
    size = (intrinsics.width, intrinsics.height)
    view = cv2.warpPerspective(board_img, H, size, flags=cv2.INTER_LINEAR, borderValue=0)
    mask = cv2.warpPerspective(np.full_like(board_img, 255), H, size, flags=cv2.INTER_LINEAR, borderValue=0)
    alpha = mask.astype(np.float32) / 255.0
    grey = alpha * view.astype(np.float32) + (1 - alpha) * background
    if rng is not None and noise_std > 0:
        grey = grey + rng.normal(0.0, noise_std, grey.shape)
    out = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
    return np.repeat(out[:, :, None], 3, axis=2)


@dataclass(frozen=True)
class BoardObservation:
    """The board found in one image."""

    corner_ids: NDArray[np.int32]  # [N] ChArUco corner ids
    corners_px: FloatArray  # [N, 2] (u, v), px, pixel-centre convention
    object_points_m: FloatArray  # [N, 3] the same corners in the board frame, m
    T_camera_board: FloatArray  # board pose in the camera frame (solvePnP + LM refinement)
    reprojection_rms_px: float  # RMS reprojection error of the pose, px


class BoardDetector:
    """Detects a ChArUco board and estimates its pose in an RGB image."""

    def __init__(self, spec: CharucoBoardSpec, min_corners: int = 6) -> None:
        self.spec = spec
        self.board = spec.board()
        self.min_corners = min_corners
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        charuco_params = cv2.aruco.CharucoParameters()
        self._detector = cv2.aruco.CharucoDetector(self.board, charuco_params, params)

    def detect(self, rgb: NDArray[np.uint8], intrinsics: Intrinsics) -> BoardObservation | None:
        """The board's corners and pose, or None when fewer than ``min_corners`` are found."""
        grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
        corners, ids, _, _ = self._detector.detectBoard(grey)
        if ids is None or corners is None or len(ids) < self.min_corners:
            return None
        corners = cv2.cornerSubPix(
            grey,
            corners.astype(np.float32),
            (5, 5),
            (-1, -1),
            (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4),
        )
        obj, img = self.board.matchImagePoints(corners, ids)  # type: ignore[call-overload]
        if obj is None or len(obj) < self.min_corners:
            return None
        obj = obj.reshape(-1, 3).astype(np.float64)
        img = img.reshape(-1, 2).astype(np.float64)
        if self.board.checkCharucoCornersCollinear(ids):
            return None
        K, dist = intrinsics.matrix, np.zeros(5)
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
        R, _ = cv2.Rodrigues(rvec)
        return BoardObservation(
            corner_ids=ids.reshape(-1).astype(np.int32),
            corners_px=img,
            object_points_m=obj,
            T_camera_board=make_transform(R, tvec.reshape(3)),
            reprojection_rms_px=rms,
        )
