"""A small analytic cell for loop tests: a plane with raised disks, ray-cast from the camera pose."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from activescrew.active.records import Detections2D
from activescrew.geometry.camera import Intrinsics, deproject, project
from activescrew.geometry.transforms import invert, look_along, transform_points
from activescrew.hardware.interfaces import Arm, Camera, FrameError, MoveResult, RGBDFrame
from activescrew.hardware.safety import SafetyLimits

if TYPE_CHECKING:
    from activescrew.mapping.scan import MapConfig, PackMapper

INTRINSICS = Intrinsics.d435().scaled(320, 240)


@dataclass
class Scene:
    normal: np.ndarray  # plane normal, base frame (unit, up)
    point: np.ndarray  # a point on the plane, base frame
    screws: list[np.ndarray]  # disk centres on the plane, base frame
    radius_m: float = 0.008
    height_m: float = 0.006
    flat: tuple[int, ...] = ()  # screws drawn as printed disks, level with the plane (no raised part)
    noise: bool = True
    seed: int = 0
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.normal = self.normal / np.linalg.norm(self.normal)
        self.rng = np.random.default_rng(self.seed)

    def _height(self, i: int) -> float:
        return 0.0 if i in self.flat else self.height_m

    def render(self, T_base_camera: np.ndarray, k: Intrinsics = INTRINSICS) -> tuple[np.ndarray, np.ndarray]:
        u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
        rays_cam = deproject(u, v, 1.0, k)  # [H, W, 3]
        R, origin = T_base_camera[:3, :3], T_base_camera[:3, 3]
        rays = rays_cam @ R.T
        depth = np.zeros((k.height, k.width))
        rgb = np.full((k.height, k.width, 3), 70, np.uint8)
        denom = rays @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.normal @ self.point - origin @ self.normal) / denom
        hit = (t > 0) & np.isfinite(t)
        depth[hit] = t[hit]  # z of rays_cam is 1, so t is the depth
        for i, c in enumerate(self.screws):
            top = c + self._height(i) * self.normal
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = ((top - origin) @ self.normal) / denom
            pts = origin + rays * tt[..., None]
            inside = (np.linalg.norm(pts - top, axis=-1) < self.radius_m) & (tt > 0)
            depth[inside] = tt[inside]
            rgb[inside] = (215, 215, 205)
        if self.noise:
            depth = depth + (depth > 0) * self.rng.normal(0, 1, depth.shape) * depth**2 * 0.08 / (430 * 0.05)
            depth = np.round(depth * 1000) / 1000
        return rgb, depth.astype(np.float32)

    def boxes(self, T_base_camera: np.ndarray, k: Intrinsics = INTRINSICS) -> Detections2D:
        T_camera_base = invert(T_base_camera)
        boxes = []
        for i, c in enumerate(self.screws):
            ring = [c + self._height(i) * self.normal + self.radius_m * d for d in _disk_directions(self.normal)]
            p = transform_points(T_camera_base, np.array(ring))
            if np.any(p[:, 2] <= 0):
                continue
            uv = project(p, k)
            x1, y1 = uv.min(axis=0) + 0.5 - 1
            x2, y2 = uv.max(axis=0) + 0.5 + 1
            if x2 <= 0 or y2 <= 0 or x1 >= k.width or y1 >= k.height:
                continue
            boxes.append([max(x1, 0), max(y1, 0), min(x2, k.width), min(y2, k.height)])
        n = len(boxes)
        return Detections2D(
            np.array(boxes, np.float32).reshape(-1, 4), np.ones(n, np.float32), np.zeros(n, np.int64), ["hex_screw"] * n
        )


def _disk_directions(normal: np.ndarray) -> list[np.ndarray]:
    a = np.cross(normal, [1.0, 0, 0])
    if np.linalg.norm(a) < 0.1:
        a = np.cross(normal, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    return [np.cos(t) * a + np.sin(t) * b for t in np.linspace(0, 2 * np.pi, 16, endpoint=False)]


class FakeArm(Arm):
    """An arm that goes where it is told, one safety-capped step per call, recording every command."""

    def __init__(self, T_base_tcp: np.ndarray, limits: SafetyLimits, T_tcp_camera: np.ndarray | None = None):
        self._T = T_base_tcp.copy()
        self.limits = limits
        self._T_tcp_camera = np.eye(4) if T_tcp_camera is None else T_tcp_camera
        self.commands: list[np.ndarray] = []
        self.stops = 0

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def tcp_pose(self) -> np.ndarray:
        return self._T.copy()

    def joint_positions(self) -> np.ndarray:
        return np.zeros(6)

    @property
    def T_tcp_camera(self) -> np.ndarray:
        return self._T_tcp_camera

    def move_to(self, T_base_tcp: np.ndarray) -> MoveResult:
        command = self.limits.limit_step(self._T, T_base_tcp)
        self.commands.append(command)
        self._T = command
        return MoveResult(command, 0.1, clamped=not np.allclose(command, T_base_tcp, atol=1e-9))

    def stop(self) -> None:
        self.stops += 1


class FakeCamera(Camera):
    """Renders the scene from wherever the arm is; ``fail_after`` frames, it raises FrameError."""

    def __init__(self, scene: Scene, arm: FakeArm, fail_after: int | None = None, depth_override=None):
        self.scene = scene
        self.arm = arm
        self.fail_after = fail_after
        self.depth_override = depth_override
        self.reads = 0

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    @property
    def intrinsics(self) -> Intrinsics:
        return INTRINSICS

    def read(self) -> RGBDFrame:
        self.reads += 1
        if self.fail_after is not None and self.reads > self.fail_after:
            raise FrameError("no frame within 2000 ms")
        T = self.arm.camera_pose()
        rgb, depth = self.scene.render(T)
        if self.depth_override is not None:
            depth = self.depth_override(depth)
        return RGBDFrame(rgb=rgb, depth_m=depth, intrinsics=INTRINSICS, T_base_camera=T)


class SceneDetector:
    """Detector double: the analytic scene's projected disks (a test double, not a network)."""

    def __init__(self, scene: Scene, arm: FakeArm, empty: bool = False):
        self.scene, self.arm, self.empty = scene, arm, empty
        self.calls = 0

    def detect(self, rgb: np.ndarray) -> Detections2D:
        self.calls += 1
        if self.empty:
            return Detections2D(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64), [])
        return self.scene.boxes(self.arm.camera_pose())


def oblique_setup(tilt_deg: float = 35.0, view_deg: float = 40.0, seed: int = 0, limits: SafetyLimits | None = None):
    """A plane tilted by tilt_deg with three screws, and the camera looking at one from view_deg off-normal."""
    tilt = np.radians(tilt_deg)
    normal = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    point = np.array([0.5, 0.0, 0.3])
    a = np.cross(normal, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    screws = [point, point + 0.04 * a, point - 0.035 * b]
    scene = Scene(normal, point, screws, seed=seed)
    view = np.radians(view_deg)
    direction = np.cos(view) * normal + np.sin(view) * b
    T_base_camera = look_along(direction, point + 0.006 * normal, 0.4, up_hint=[0, 0, 1.0])
    limits = limits or SafetyLimits()
    arm = FakeArm(T_base_camera, limits)
    return scene, arm


def one_view_mapper(rgb: np.ndarray, depth_m: np.ndarray, T_base_camera: np.ndarray, box: np.ndarray,
                    intrinsics: Intrinsics, config: MapConfig) -> PackMapper:
    """A PackMapper whose camera always returns this one frame and whose detector finds one hex_screw box."""
    from activescrew.mapping.plan import ScanPlan
    from activescrew.mapping.scan import PackMapper

    class OneFrame:
        def __init__(self) -> None:
            self.intrinsics = intrinsics

        def read(self) -> RGBDFrame:
            return RGBDFrame(rgb=rgb, depth_m=depth_m, intrinsics=intrinsics, T_base_camera=T_base_camera)

    class OneBox:
        def detect(self, image: np.ndarray) -> Detections2D:
            return Detections2D(np.asarray(box, np.float32)[None], np.ones(1, np.float32), np.zeros(1, np.int64),
                                ["hex_screw"])

    plan = ScanPlan(viewpoints=[], base_positions=[np.eye(4)], tiles=[])
    return PackMapper(OneBox(), OneFrame(), FakeArm(T_base_camera, SafetyLimits()), plan, config,  # type: ignore[arg-type]
                      reachable=lambda T: True)
