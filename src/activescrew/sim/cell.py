"""The simulated disassembly cell: a UR10e with an eye-in-hand D435 over a generated battery pack.

MuJoCo renders the scene headless (EGL, or OSMesa where EGL is missing). The MuJoCo world frame is
the robot base frame. MuJoCo cameras look along their -z with +y up; the camera body carries the
OpenCV optical frame (+z forward, +y down) and the MuJoCo camera inside it is turned by pi about x.
"""

from __future__ import annotations

import ctypes.util
import importlib
import importlib.util
import logging
import math
import os
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import check_transform, invert, make_transform
from activescrew.hardware.interfaces import (
    Arm,
    Camera,
    CameraDisconnected,
    CollisionError,
    MoveResult,
    RGBDFrame,
    UnreachablePose,
)
from activescrew.hardware.safety import (
    MOVEL_SUBSTEP_M,
    MOVEL_SUBSTEP_RAD,
    UnsafeMotion,
    follow_straight_path,
    plan_steps,
)
from activescrew.sim import ur10e
from activescrew.sim.config import SimConfig, TexturedPlane
from activescrew.sim.noise import GaussianBank, apply_colour_model, apply_depth_noise
from activescrew.sim.pack import METALS, PackBuilder, PackScene, ScrewSpec, generate_pack, quat_from_matrix

FloatArray = NDArray[np.float64]

_ZNEAR_M = 0.01
log = logging.getLogger(__name__)

_ZFAR_M = 10.0
_EXTENT = 2.0
_HIDDEN_GROUP = 4  # arm and camera housing: collision only, never in the camera image
_REMOVED_DROP_M = 50.0  # a removed part goes this far down: beyond the camera's far plane from anywhere the arm reaches
# Oblique start views hold the arm elbow-up, as an operator jogs a UR over a table: the elbow at
# least this far above the shoulder, m. Without it the sampler accepted IK branches whose upper arm
# lay level a few cm above the pack, from where no move toward the pack is free of collisions.
START_MIN_ELBOW_RISE_M = 0.10


def _preload_triton() -> None:
    """Load triton (a torch dependency) before any GL context, if it is installed.

    Mesa's software GL (llvmpipe) and triton each bundle LLVM; when triton's library is loaded
    after a frame was rendered, as ``import torchvision`` does, the process segfaults. Loaded
    first, both work. Costs about 0.15 s; nothing happens without triton.
    """
    if importlib.util.find_spec("triton") is None:
        return
    try:
        importlib.import_module("triton")
    except Exception as exc:  # a broken triton must not stop the simulator
        log.debug("triton preload failed: %s", exc)


def import_mujoco() -> Any:
    """Import mujoco with a headless GL backend: EGL where its library exists, else OSMesa."""
    if "MUJOCO_GL" not in os.environ:
        os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "osmesa"
    _preload_triton()
    import mujoco

    return mujoco


@dataclass(frozen=True, eq=False)
class ScrewTruth:
    """Ground truth of one screw or nut (base frame, m) and how it appears in the last frame."""

    screw_id: int  # index in the pack
    class_name: str  # "hex_screw" or "hex_nut"
    class_id: int  # 0 = hex_screw, 1 = hex_nut (CONVENTIONS.md)
    position_base_m: FloatArray  # top centre on the axis: head top, or a nut's stud tip; base frame, m
    head_top_base_m: FloatArray  # centre of the hexagon's top face (head or nut), base frame, m
    axis_base: FloatArray  # unit screw axis pointing out of the surface, base frame
    surface_normal_base: FloatArray  # unit normal of the surface it sits on, base frame
    box_xyxy: tuple[float, float, float, float] | None  # visible box, edge coordinates px; None if unseen
    visible_fraction: float  # visible pixels / pixels of the unoccluded, untruncated silhouette
    visible_pixels: int  # pixels of this screw in the segmentation render
    size: str  # ISO thread size "M5".."M10"
    across_flats_m: float  # width across flats, m
    head_height_m: float  # head (or nut) height, m
    material: str  # finish of the head
    surface_name: str  # part it is fastened to


def _truth_from_spec(spec: ScrewSpec, box: tuple[float, float, float, float] | None = None,
                     fraction: float = 0.0, pixels: int = 0) -> ScrewTruth:
    return ScrewTruth(
        screw_id=spec.screw_id,
        class_name=spec.class_name,
        class_id=spec.class_id,
        position_base_m=spec.position_base_m.copy(),
        head_top_base_m=spec.head_top_base_m.copy(),
        axis_base=spec.axis_base.copy(),
        surface_normal_base=spec.surface_normal_base.copy(),
        box_xyxy=box,
        visible_fraction=fraction,
        visible_pixels=pixels,
        size=spec.size,
        across_flats_m=spec.across_flats_m,
        head_height_m=spec.head_height_m,
        material=spec.material,
        surface_name=spec.surface_name,
    )


class SimArm(Arm):
    """The simulated UR10e. TCP = flange. Every move passes ``SafetyLimits.limit_step`` first."""

    def __init__(self, cell: SimCell, q0: FloatArray) -> None:
        self._cell = cell
        self._substep_limits = replace(
            cell.config.limits, max_step_translation_m=MOVEL_SUBSTEP_M, max_step_rotation_rad=MOVEL_SUBSTEP_RAD
        )
        self._q = _checked_joints(q0, "SimArm q0")
        self._path_checked_for: FloatArray | None = None  # target whose whole path has IK solutions
        self._connected = True
        self.stopped = False

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def tcp_pose(self) -> FloatArray:
        return ur10e.forward(self._q)

    def joint_positions(self) -> FloatArray:
        return self._q.copy()

    @property
    def T_tcp_camera(self) -> FloatArray:
        return np.asarray(self._cell.config.T_flange_camera, dtype=float).copy()

    def move_to(self, T_base_tcp: NDArray[np.float64]) -> MoveResult:
        """One step toward T_base_tcp, as shortened by the safety envelope (see ``MoveResult.clamped``).

        Raises UnsafeMotion (envelope), UnreachablePose (no IK solution within the joint limits for
        the step or anywhere on the straight path to the target) or CollisionError (the joint path
        would bring the arm or camera into the pack or table).
        """
        try:
            target = check_transform(T_base_tcp, "T_base_tcp")
        except ValueError as exc:  # as the UR adapter: a pose that is no rigid transform is an unsafe command
            raise UnsafeMotion(str(exc)) from None
        limits = self._cell.config.limits
        command = limits.limit_step(self.tcp_pose(), target)
        if self._path_checked_for is None or not np.array_equal(target, self._path_checked_for):
            self._check_path_reachable(target)  # once per move, not at each of its steps
        q_new = self._follow_segment(command, "a moveL cannot")
        if self._cell.config.check_collisions:
            self._cell.check_joint_path(self._q, q_new)
        speed = np.minimum(ur10e.MAX_JOINT_SPEED_RAD_S, limits.max_joint_speed_rad_s)
        duration = float(np.max(np.abs(q_new - self._q) / speed))
        self._q = q_new
        self.stopped = False
        reached = ur10e.forward(q_new)
        clamped = not np.allclose(command, target, atol=1e-9)
        return MoveResult(T_base_tcp=reached, duration_s=duration, clamped=clamped)

    def _follow_segment(self, command: FloatArray, consequence: str) -> FloatArray:
        """The joints at ``command`` on the arm's present IK branch, tracked along the straight TCP
        segment in sub-steps of at most ``MOVEL_SUBSTEP_M`` and ``MOVEL_SUBSTEP_RAD``, as moveL moves.
        The closest IK solution at the end alone could be on another branch (a wrist flip), reached by a
        joint move whose TCP leaves the line. Raises UnreachablePose where the segment leaves the reach
        or passes a singularity."""
        return follow_straight_path(
            self.tcp_pose(), command, self._q, ur10e.ik_closest, self._substep_limits,
            self._cell.config.max_joint_jump_rad,
            no_solution=f"UR10e cannot reach this orientation (reach {ur10e.REACH_M} m, joints within +-360 deg)",
            singularity_consequence=consequence,
        )

    def _check_path_reachable(self, target: FloatArray) -> None:
        """As the UR adapter does, refuse a move that cannot end before taking its first step: every
        capped waypoint of the straight TCP path needs an IK solution (the base's blind cylinder, the
        reach), and the arm's branch, followed along the whole path, must pass no singularity."""
        for waypoint in plan_steps(self.tcp_pose(), target, self._cell.config.limits):
            if not ur10e.inverse(waypoint, self._q):
                p, end = np.round(waypoint[:3, 3], 4).tolist(), np.round(target[:3, 3], 4).tolist()
                raise UnreachablePose(f"UR10e cannot reach TCP position {p} m on the way to the target {end} m "
                                      f"with this orientation (reach {ur10e.REACH_M} m, joints within +-360 deg)")
        self._follow_segment(target, "a moveL cannot; nothing was moved")
        self._path_checked_for = target.copy()

    def stop(self) -> None:
        self.stopped = True  # simulated moves complete instantly, so there is nothing in flight

    def set_joints(self, q: FloatArray) -> None:
        """Place the arm at joint angles q (rad) without a motion (a simulation reset)."""
        self._q = _checked_joints(q, "set_joints")
        self._path_checked_for = None


class SimCamera(Camera):
    """The eye-in-hand D435 of the simulated cell; ``read`` renders a frame at the arm's current pose."""

    def __init__(self, cell: SimCell) -> None:
        self._cell = cell
        self._connected = True

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def read(self) -> RGBDFrame:
        if not self._connected:
            raise CameraDisconnected("simulated camera is disconnected; call connect() first")
        return self._cell.capture()

    @property
    def intrinsics(self) -> Intrinsics:
        return self._cell.intrinsics


class _Renderer:
    """Offscreen MuJoCo renderer that returns colour, linear depth and geom ids from two passes."""

    def __init__(self, mj: Any, model: Any, width: int, height: int, shadows: bool) -> None:
        self.mj = mj
        self.model = model
        self.width, self.height = width, height
        self.ctx = mj.GLContext(width, height)
        self.con: Any = None
        try:
            self._setup(mj, model, width, height, shadows)
        except BaseException:
            self.close()  # a half-made renderer must not keep its GL context
            raise

    def _setup(self, mj: Any, model: Any, width: int, height: int, shadows: bool) -> None:
        self.ctx.make_current()
        self.con = mj.MjrContext(model, mj.mjtFontScale.mjFONTSCALE_100)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.con.readDepthMap = mj.mjtDepthMap.mjDEPTH_ZEROFAR
        self.scene = mj.MjvScene(model, maxgeom=20000)
        self.option = mj.MjvOption()
        for g in range(len(self.option.geomgroup)):
            self.option.geomgroup[g] = 1 if g < _HIDDEN_GROUP else 0
        self.camera = mj.MjvCamera()
        self.camera.type = mj.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, "d435")
        self.perturb = mj.MjvPerturb()
        self.rect = mj.MjrRect(0, 0, width, height)
        self.scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = 1 if shadows else 0
        self.scene.flags[mj.mjtRndFlag.mjRND_SKYBOX] = 0
        self.scene.flags[mj.mjtRndFlag.mjRND_HAZE] = 0
        self.scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._depth = np.empty((height, width), np.float32)
        self._seg = np.empty((height, width, 3), np.uint8)
        zf, zn = np.float32(model.vis.map.zfar * model.stat.extent), np.float32(model.vis.map.znear * model.stat.extent)
        c = -(zf + zn) / (zf - zn)
        d = -(np.float32(2) * zf * zn) / (zf - zn)
        self._c, self._d = float(np.float32(-0.5) * c - np.float32(0.5)), float(np.float32(-0.5) * d)
        self.zfar = float(zf)

    def render(self, data: Any) -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.int32]]:
        """RGB [H, W, 3], depth along the optical axis [H, W] (m, 0 = nothing) and geom id [H, W] (-1 = none)."""
        mj = self.mj
        self.ctx.make_current()
        mj.mjv_updateScene(self.model, data, self.option, self.perturb, self.camera, mj.mjtCatBit.mjCAT_ALL,
                           self.scene)
        mj.mjr_render(self.rect, self.scene, self.con)
        mj.mjr_readPixels(self._rgb, self._depth, self.rect, self.con)
        self.scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = 1
        self.scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mj.mjr_render(self.rect, self.scene, self.con)
            mj.mjr_readPixels(self._seg, None, self.rect, self.con)
        finally:
            self.scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = 0
            self.scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = 0
        rgb = np.flipud(self._rgb).copy()
        raw = np.flipud(self._depth).astype(np.float64)
        with np.errstate(divide="ignore"):
            depth = self._d / (raw + self._c)
        seg3 = np.flipud(self._seg).astype(np.int32)
        segid = seg3[:, :, 0] + (seg3[:, :, 1] << 8) + (seg3[:, :, 2] << 16)  # 0 = background
        lut = np.full(self.scene.ngeom + 2, -1, dtype=np.int32)
        for i in range(self.scene.ngeom):
            g = self.scene.geoms[i]
            if g.segid >= 0 and g.objtype == mj.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        geom = lut[np.clip(segid, 0, len(lut) - 1)]
        depth[(geom < 0) | ~np.isfinite(depth) | (depth >= 0.999 * self.zfar)] = 0.0
        return rgb, depth.astype(np.float32), geom

    def close(self) -> None:
        try:
            if self.con is not None:
                self.con.free()
        finally:
            self.ctx.free()


class SimCell:
    """A UR10e with an eye-in-hand D435 over a battery pack generated from ``seed``.

    ``capture()`` renders at the arm's current camera pose; ``ground_truth()`` describes the screws
    in that frame. ``arm`` and ``camera`` implement the hardware interfaces.
    """

    def __init__(self, seed: int, config: SimConfig | None = None,
                 extra_planes: tuple[TexturedPlane, ...] | list[TexturedPlane] = ()) -> None:
        self.seed = _checked_seed(seed)
        self.config = config or SimConfig()
        if extra_planes:
            self.config = replace(self.config, extra_planes=tuple(self.config.extra_planes) + tuple(extra_planes))
        self.intrinsics = Intrinsics.d435(self.config.width, self.config.height)
        self._mj = import_mujoco()
        rng = np.random.default_rng([self.seed, 1])
        if self.config.with_pack:
            self.pack = generate_pack(rng, self.config.pack_centre_m)
        else:
            b = PackBuilder(rng)
            cx, cy = self.config.pack_centre_m
            b.box("table", np.array([cx, cy, -0.03]), np.array([0.45, 0.75, 0.03]), np.eye(3), "table")
            self.pack = b.scene
        builder_scene = self.pack
        self._add_planes(builder_scene, rng)
        self._bank = GaussianBank([self.seed, 4])
        xml = self._compose_xml(builder_scene)
        self.model = self._mj.MjModel.from_xml_string(xml, builder_scene.assets)
        self.data = self._mj.MjData(self.model)
        self._init_ids()
        self._base_light = (self.model.light_pos.copy(), self.model.light_dir.copy(), self.model.light_diffuse.copy())
        self._renderer: _Renderer | None = None
        self._frame_index = 0
        self._last_truth: list[ScrewTruth] = []
        self._last_noiseless: NDArray[np.float32] | None = None
        self.removed_parts: list[str] = []  # parts taken out with remove_part, in that order
        self.arm = SimArm(self, self._home_joints())
        self.camera = SimCamera(self)
        self._mj.mj_kinematics(self.model, self.data)
        self._init_collision_spheres()

    # --- model construction ------------------------------------------------------------------
    def _add_planes(self, scene: PackScene, rng: np.random.Generator) -> None:
        if not self.config.extra_planes:
            return
        b = PackBuilder(rng, scene)
        for i, plane in enumerate(self.config.extra_planes):
            T = check_transform(plane.T_base_plane, f"extra_planes[{i}].T_base_plane")
            b.textured_plane(plane.name, plane.image_rgb, plane.size_m, T)

    def _compose_xml(self, scene: PackScene) -> str:
        cfg = self.config
        fovy = math.degrees(2 * math.atan((self.intrinsics.height / 2) / self.intrinsics.fy))
        links = []
        for i, (a, b, r) in enumerate(ur10e.link_segments(np.zeros(6))):
            half = max(float(np.linalg.norm(b - a)) / 2, 1e-4)
            links.append(
                f'<body name="link{i}" mocap="true"><geom name="link{i}" type="capsule" size="{r} {half:.6g}"'
                f' group="{_HIDDEN_GROUP}" contype="0" conaffinity="0" rgba=".6 .6 .65 1"/></body>'
            )
        c = np.asarray(cfg.pack_centre_m)
        return f"""
<mujoco model="activescrew_cell">
  <compiler angle="radian"/>
  <statistic extent="{_EXTENT}" center="{c[0]} {c[1]} 0.1"/>
  <visual>
    <global offwidth="{max(cfg.width, 640)}" offheight="{max(cfg.height, 480)}"/>
    <quality shadowsize="{cfg.render.shadow_size}" offsamples="{cfg.render.antialias_samples}" numslices="16"
             numstacks="6"/>
    <map znear="{_ZNEAR_M / _EXTENT}" zfar="{_ZFAR_M / _EXTENT}" shadowclip="1.0"/>
    <headlight ambient="0.22 0.22 0.22" diffuse="0.15 0.15 0.15" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    <material name="workshop_floor" rgba="0.36 0.37 0.38 1" emission="0.9" specular="0" texture="grain"
              texrepeat="40 40"/>
    <material name="workshop_wall" rgba="0.55 0.56 0.52 1" emission="0.8" specular="0"/>
    {"".join(scene.assets_xml)}
  </asset>
  <worldbody>
    <light name="key" pos="{c[0] - 0.3} {c[1] + 0.4} 1.6" dir="0.2 -0.25 -1" cutoff="32" exponent="2"
           diffuse="0.75 0.73 0.70" specular="0.4 0.4 0.4" castshadow="true"/>
    <light name="fill" pos="{c[0] + 0.6} {c[1] - 0.8} 1.2" dir="-0.4 0.6 -0.8" cutoff="70" exponent="2"
           diffuse="0.3 0.31 0.33" specular="0.1 0.1 0.1" castshadow="false"/>
    <geom name="floor" type="plane" size="6 6 0.1" pos="0 0 -0.8" material="workshop_floor" group="0"
          contype="0" conaffinity="0"/>
    <geom name="wall_front" type="plane" size="6 2 0.1" pos="2.6 0 0.4" zaxis="-1 0 0" material="workshop_wall"
          group="0" contype="0" conaffinity="0"/>
    <geom name="wall_back" type="plane" size="6 2 0.1" pos="-2.4 0 0.4" zaxis="1 0 0" material="workshop_wall"
          group="0" contype="0" conaffinity="0"/>
    <geom name="wall_left" type="plane" size="6 2 0.1" pos="0 -2.5 0.4" zaxis="0 1 0" material="workshop_wall"
          group="0" contype="0" conaffinity="0"/>
    <geom name="wall_right" type="plane" size="6 2 0.1" pos="0 2.5 0.4" zaxis="0 -1 0" material="workshop_wall"
          group="0" contype="0" conaffinity="0"/>
    {"".join(scene.geoms_xml)}
    <body name="cam_rig" mocap="true">
      <camera name="d435" quat="0 1 0 0" fovy="{fovy:.8f}"/>
      <geom name="camera_housing" type="box" size="0.0475 0.0135 0.0135" pos="0.0175 0 -0.0125"
            group="{_HIDDEN_GROUP}" contype="0" conaffinity="0"/>
    </body>
    <body name="cam_bracket" mocap="true">
      <geom name="camera_bracket" type="capsule" size="0.015 0.02" group="{_HIDDEN_GROUP}"
            contype="0" conaffinity="0"/>
    </body>
    {"".join(links)}
  </worldbody>
</mujoco>
"""

    def _init_ids(self) -> None:
        mj, m = self._mj, self.model
        self._cam_mocap = int(m.body_mocapid[mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "cam_rig")])
        self._bracket_mocap = int(m.body_mocapid[mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "cam_bracket")])
        self._link_mocap = [int(m.body_mocapid[mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, f"link{i}")])
                            for i in range(6)]
        self._link_geoms = [mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, f"link{i}") for i in range(6)]
        self._housing_geom = mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, "camera_housing")
        self._bracket_geom = mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, "camera_bracket")
        self._geom_to_screw = np.full(m.ngeom + 1, -1, dtype=np.int32)  # index ngeom stands for "none"
        for spec in self.pack.screws:
            for name in spec.geom_names:
                self._geom_to_screw[mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, name)] = spec.screw_id
        self._geom_metal = np.zeros(m.ngeom + 1, dtype=bool)
        for name, mat in self.pack.geom_material.items():
            self._geom_metal[mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, name)] = mat in METALS
        self._collidable = np.array([mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, n) for n in self.pack.collidable],
                                    dtype=np.int64)

    def _init_collision_spheres(self) -> None:
        d, m = self.data, self.model
        ids = self._collidable
        centre = d.geom_xpos[ids] + np.einsum("nij,nj->ni", d.geom_xmat[ids].reshape(-1, 3, 3), m.geom_aabb[ids, :3])
        self._sphere_c = centre
        self._sphere_r = np.linalg.norm(m.geom_aabb[ids, 3:], axis=1)

    def _home_joints(self) -> FloatArray:
        """Elbow-up joints that put the camera 0.5 m above the pack centre, looking down."""
        c = np.asarray(self.config.pack_centre_m)
        T_cam = make_transform(np.diag([1.0, -1.0, -1.0]) @ np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]]),
                               [c[0], c[1], 0.6])
        T_flange = T_cam @ invert(self.config.T_flange_camera)
        sols = ur10e.inverse(T_flange, np.array([0.0, -1.6, 1.6, -1.6, -1.6, 0.0]))
        if not sols:
            raise UnreachablePose(f"no UR10e home pose above the pack centre {c.tolist()} m")
        return max(sols, key=lambda q: ur10e.joint_frames(q)[2][2, 3] - 0.01 * float(np.abs(q).sum()))

    # --- kinematic state ---------------------------------------------------------------------
    @property
    def T_base_camera(self) -> FloatArray:
        """Current camera pose (OpenCV optical frame) in the base frame."""
        return self.arm.tcp_pose() @ self.config.T_flange_camera

    def _set_arm_bodies(self, q: FloatArray) -> None:
        d = self.data
        for i, (a, b, _r) in enumerate(ur10e.link_segments(q)):
            d.mocap_pos[self._link_mocap[i]] = (a + b) / 2
            d.mocap_quat[self._link_mocap[i]] = quat_from_matrix(_frame_along(b - a))
        T_flange = ur10e.forward(q)
        T_cam = T_flange @ self.config.T_flange_camera
        d.mocap_pos[self._cam_mocap] = T_cam[:3, 3]
        d.mocap_quat[self._cam_mocap] = quat_from_matrix(T_cam[:3, :3])
        a, b = T_flange[:3, 3], T_cam[:3, 3] - T_cam[:3, 2] * 0.0135
        d.mocap_pos[self._bracket_mocap] = (a + b) / 2
        d.mocap_quat[self._bracket_mocap] = quat_from_matrix(_frame_along(b - a))
        self._mj.mj_kinematics(self.model, d)
        self._mj.mj_camlight(self.model, d)

    def collisions(self, q: FloatArray) -> list[tuple[str, str, float]]:
        """(arm part, scene geom, signed distance m) for every pair closer than the collision margin."""
        mj, m, d = self._mj, self.model, self.data
        self._set_arm_bodies(q)
        margin = self.config.collision_margin_m
        parts = [(g, i) for i, g in enumerate(self._link_geoms) if i > 0]  # the base never moves
        parts += [(self._housing_geom, -1), (self._bracket_geom, -2)]
        hits: list[tuple[str, str, float]] = []
        for g, _ in parts:
            p = d.geom_xpos[g]
            reach = float(np.linalg.norm(m.geom_aabb[g, 3:])) + margin
            near = np.linalg.norm(self._sphere_c - p, axis=1) < self._sphere_r + reach
            for sg in self._collidable[near]:
                dist = mj.mj_geomDistance(m, d, int(g), int(sg), margin + 0.01, None)
                if dist < margin:
                    hits.append((mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, g), mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM,
                                                                                             int(sg)), float(dist)))
        return hits

    def check_joint_path(self, q_from: FloatArray, q_to: FloatArray, max_step_rad: float = math.radians(2.0)) -> None:
        """Raise CollisionError if the straight joint-space path q_from -> q_to touches the scene."""
        n = max(1, math.ceil(float(np.max(np.abs(q_to - q_from))) / max_step_rad))
        try:
            for k in range(1, n + 1):
                q = q_from + (q_to - q_from) * (k / n)
                hits = self.collisions(q)
                if hits:
                    part, geom, dist = min(hits, key=lambda h: h[2])
                    raise CollisionError(
                        f"move refused: {part} would come within {dist * 1000:.1f} mm of {geom} "
                        f"(margin {self.config.collision_margin_m * 1000:.1f} mm) at {k / n:.0%} of the path"
                    )
        finally:
            self._set_arm_bodies(self.arm.joint_positions())

    # --- motion ------------------------------------------------------------------------------
    def move_camera_to(self, T_base_camera: NDArray[np.float64], single_step: bool = False) -> MoveResult:
        """Move so the camera reaches T_base_camera, through ``arm.move_to`` in envelope-capped steps.

        With ``single_step`` only the first capped step is taken (``clamped`` tells if it fell short).
        The returned duration is the sum over steps (s).
        """
        T = check_transform(T_base_camera, "T_base_camera")
        T_tcp = T @ invert(self.config.T_flange_camera)
        total, clamped = 0.0, False
        for _ in range(10_000):
            result = self.arm.move_to(T_tcp)
            total += result.duration_s
            clamped = result.clamped
            if single_step or not clamped:
                break
        return MoveResult(T_base_tcp=result.T_base_tcp, duration_s=total, clamped=clamped)

    def teleport_camera(self, T_base_camera: NDArray[np.float64], check_collisions: bool = True) -> FloatArray:
        """Place the arm (no motion, no envelope) so the camera is at T_base_camera; returns the joints.

        A simulation reset for dataset generation and episode starts. Raises UnreachablePose or
        CollisionError when the pose cannot be held.
        """
        T = check_transform(T_base_camera, "T_base_camera")
        q = self._free_ik(T @ invert(self.config.T_flange_camera), check_collisions)
        self.arm.set_joints(q)
        return q

    def _free_ik(self, T_tcp: FloatArray, check_collisions: bool = True) -> FloatArray:
        """The IK solution nearest the current joints whose pose does not touch the scene."""
        sols = ur10e.inverse(T_tcp, self.arm.joint_positions())
        if not sols:
            raise UnreachablePose(f"UR10e cannot put the TCP at {np.round(T_tcp[:3, 3], 4).tolist()} m")
        if not (check_collisions and self.config.check_collisions):
            return sols[0]
        try:
            for q in sols:
                hits = self.collisions(q)
                if not hits:
                    return q
        finally:
            self._set_arm_bodies(self.arm.joint_positions())
        part, geom, dist = min(hits, key=lambda h: h[2])
        raise CollisionError(f"pose refused: in every IK branch the arm touches the scene "
                             f"(last: {part} within {dist * 1000:.1f} mm of {geom})")

    # --- truth -------------------------------------------------------------------------------
    @property
    def screws(self) -> list[ScrewTruth]:
        """All screws of the pack, independent of the view (box None, visible_fraction 0)."""
        return [_truth_from_spec(s) for s in self.pack.screws]

    def parts_over_screw(self, screw_id: int, reach_m: float = 0.025, rays: int = 6) -> list[str]:
        """Geoms met within ``reach_m`` (m) by rays cast up the screw's axis from 1 mm above its head top.

        One ray on the axis and ``rays`` around it at 0.4 of the width across flats; the screw's own stud
        is looked past. Names in the order met, each once; empty for a screw with nothing over it.
        """
        mj = self._mj
        spec = _truth_from_spec(self.pack.screws[screw_id])
        e1, e2, axis = _frame_along(spec.axis_base).T
        offsets = [np.zeros(3)] + [
            0.4 * spec.across_flats_m * (math.cos(a) * e1 + math.sin(a) * e2)
            for a in np.arange(rays) * 2 * math.pi / rays
        ]
        own = f"s{screw_id}_"
        met: list[str] = []
        geom = np.array([-1], dtype=np.int32)
        for offset in offsets:
            start = (spec.head_top_base_m + 0.001 * axis + offset).astype(np.float64)
            travelled = 0.0
            while travelled < reach_m:
                d = mj.mj_ray(self.model, self.data, start, axis.astype(np.float64), None, 1, -1, geom)
                if d < 0 or travelled + d >= reach_m:
                    break
                name = mj.mj_id2name(self.model, mj.mjtObj.mjOBJ_GEOM, int(geom[0])) or f"geom{int(geom[0])}"
                if not name.startswith(own):
                    if name not in met:
                        met.append(name)
                    break
                travelled += d + 1e-4
                start = start + (d + 1e-4) * axis
        return met

    def removable_parts(self) -> dict[str, list[int]]:
        """Parts still in the cell that come off once their fasteners are out (busbars, the tilted
        bracket, the HV cover): name (their screw-bearing surface) -> ids of the screws and nuts holding it."""
        held: dict[str, list[int]] = {name: [] for name in self.pack.removable_parts if name not in self.removed_parts}
        for spec in self.pack.screws:
            if spec.surface_name in held:
                held[spec.surface_name].append(spec.screw_id)
        return held

    def part_corners_base(self, name: str) -> FloatArray:
        """[8 k, 3] corners of the bounding boxes of the part's k geoms where they are now, base frame, m."""
        mj, m, d = self._mj, self.model, self.data
        if name not in self.pack.removable_parts:
            raise ValueError(f"part {name!r} is not a removable part of this pack "
                             f"({sorted(self.pack.removable_parts)})")
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        out = []
        for geom_name in self.pack.removable_parts[name]:
            g = mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, geom_name)
            local = m.geom_aabb[g, :3] + signs * m.geom_aabb[g, 3:]  # [8, 3]
            out.append(local @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g])
        return np.concatenate(out)

    def remove_part(self, name: str) -> list[int]:
        """Take a part and the fasteners holding it out of the cell, as a disassembly step would; returns
        the fasteners' ids. Renders, rays and collision checks no longer meet them (they are moved far below
        the floor); ``screws`` still lists the fasteners, so a map can be scored against the whole pack."""
        held = self.removable_parts()
        if name not in held:
            state = "already removed" if name in self.removed_parts else "not a removable part of this pack"
            raise ValueError(f"part {name!r}: {state} (removable now: {sorted(held)})")
        mj, m = self._mj, self.model
        geoms = list(self.pack.removable_parts[name])
        for screw_id in held[name]:
            geoms += self.pack.screws[screw_id].geom_names
        for geom_name in geoms:
            m.geom_pos[mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, geom_name), 2] -= _REMOVED_DROP_M
        self.removed_parts.append(name)
        mj.mj_kinematics(m, self.data)
        self._init_collision_spheres()
        return held[name]

    def target_screws(self) -> list[int]:
        """Ids of all screws and nuts in the pack."""
        return [s.screw_id for s in self.pack.screws]

    def ground_truth(self) -> list[ScrewTruth]:
        """Every screw with its box and visible fraction in the last captured frame."""
        if self._frame_index == 0:
            raise RuntimeError("ground_truth(): no frame captured yet; call capture() first")
        return list(self._last_truth)

    def noiseless_depth(self) -> NDArray[np.float32]:
        """Noiseless depth (m, 0 = nothing) of the last captured frame, aligned to its colour image."""
        if self._last_noiseless is None:
            raise RuntimeError("noiseless_depth(): no frame captured yet; call capture() first")
        return self._last_noiseless.copy()

    # --- rendering ---------------------------------------------------------------------------
    def randomize_lighting(self, rng: np.random.Generator) -> None:
        """New key and fill light positions, directions and colours (the scene stays the same)."""
        pos0, dir0, diff0 = self._base_light
        m = self.model
        c = np.array([*self.config.pack_centre_m, 0.0])
        az, el = rng.uniform(0, 2 * math.pi), rng.uniform(math.radians(35), math.radians(85))
        r = rng.uniform(1.0, 2.0)
        key = c + r * np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        m.light_pos[0] = key
        m.light_dir[0] = (c - key) / np.linalg.norm(c - key)
        tint = rng.uniform(0.9, 1.1, 3)
        m.light_diffuse[0] = np.clip(diff0[0] * rng.uniform(0.6, 1.3) * tint, 0, 1)
        az2 = az + math.pi + rng.uniform(-0.8, 0.8)
        fill = c + 1.5 * np.array([math.cos(az2) * 0.7, math.sin(az2) * 0.7, 0.7])
        m.light_pos[1] = fill
        m.light_dir[1] = (c - fill) / np.linalg.norm(c - fill)
        m.light_diffuse[1] = np.clip(diff0[1] * rng.uniform(0.4, 1.6), 0, 1)
        m.vis.headlight.ambient[:] = rng.uniform(0.12, 0.3)

    def capture(self, noiseless: bool = False) -> RGBDFrame:
        """Render an RGB-D frame at the current camera pose; with ``noiseless`` skip all sensor models."""
        if self._renderer is None:
            self._renderer = _Renderer(self._mj, self.model, self.config.width, self.config.height,
                                       self.config.render.shadows)
        self._frame_index += 1
        rng = np.random.default_rng([self.seed, 3, self._frame_index])
        if self.config.render.randomize_lighting:
            self.randomize_lighting(rng)
        self._set_arm_bodies(self.arm.joint_positions())
        rgb_clean, depth_true, geom = self._renderer.render(self.data)
        T_cam = self.T_base_camera
        screw_map = self._geom_to_screw[geom]  # geom -1 maps to the last entry, "none"
        self._last_truth = self._truth_for_frame(screw_map, T_cam)
        self._last_noiseless = depth_true
        if noiseless:
            rgb, depth = rgb_clean, depth_true.copy()
        else:
            luma = np.asarray(cv2.cvtColor(rgb_clean, cv2.COLOR_RGB2GRAY), dtype=np.uint8)
            depth = apply_depth_noise(depth_true, luma, self._geom_metal[geom], self.config.depth_noise, rng,
                                      self._bank)
            rgb = apply_colour_model(rgb_clean, self.config.colour, rng, self._bank)
        return RGBDFrame(
            rgb=rgb,
            depth_m=depth,
            intrinsics=self.intrinsics,
            T_base_camera=T_cam,
            timestamp_s=float(self._frame_index),
            meta={
                "frame_index": self._frame_index,
                "noiseless_depth_m": depth_true,
                "screw_id_map": screw_map.astype(np.int16),
                "joints_rad": self.arm.joint_positions(),
                "source": "sim",
            },
        )

    def _truth_for_frame(self, screw_map: NDArray[np.int32], T_base_camera: FloatArray) -> list[ScrewTruth]:
        n = len(self.pack.screws)
        ys, xs = np.nonzero(screw_map >= 0)
        ids = screw_map[ys, xs]
        counts = np.bincount(ids, minlength=n)
        x1 = np.full(n, np.iinfo(np.int32).max)
        y1 = np.full(n, np.iinfo(np.int32).max)
        x2 = np.full(n, -1)
        y2 = np.full(n, -1)
        np.minimum.at(x1, ids, xs)
        np.minimum.at(y1, ids, ys)
        np.maximum.at(x2, ids, xs)
        np.maximum.at(y2, ids, ys)
        T_cb = invert(T_base_camera)
        out = []
        for spec in self.pack.screws:
            i = spec.screw_id
            if counts[i] == 0:
                out.append(_truth_from_spec(spec))
                continue
            full = silhouette_area_px(spec, T_cb, self.intrinsics)
            fraction = float(min(1.0, counts[i] / full)) if full > 0 else 1.0
            box = (float(x1[i]), float(y1[i]), float(x2[i] + 1), float(y2[i] + 1))
            out.append(_truth_from_spec(spec, box, fraction, int(counts[i])))
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> SimCell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- view sampling -----------------------------------------------------------------------
    def spec(self, screw_id: int) -> ScrewSpec:
        if not 0 <= screw_id < len(self.pack.screws):
            raise ValueError(f"screw_id {screw_id} is not in this pack (0..{len(self.pack.screws) - 1})")
        return self.pack.screws[screw_id]

    def _pose_usable(self, T_base_camera: FloatArray, target: FloatArray, elbow_up: bool = False) -> bool:
        p = invert(T_base_camera)[:3, :3] @ target + invert(T_base_camera)[:3, 3]
        if p[2] <= 0.1:
            return False
        u = self.intrinsics.fx * p[0] / p[2] + self.intrinsics.cx
        v = self.intrinsics.fy * p[1] / p[2] + self.intrinsics.cy
        mx, my = 0.08 * self.intrinsics.width, 0.08 * self.intrinsics.height
        if not (mx <= u <= self.intrinsics.width - mx and my <= v <= self.intrinsics.height - my):
            return False
        T_tcp = T_base_camera @ invert(self.config.T_flange_camera)
        try:
            self.config.limits.check_position(T_tcp[:3, 3])
            q = self._free_ik(T_tcp)
        except (UnsafeMotion, UnreachablePose, CollisionError):
            return False
        if elbow_up:
            shoulder, elbow, _ = ur10e.link_segments(q)[1]
            return bool(elbow[2] - shoulder[2] >= START_MIN_ELBOW_RISE_M)
        return True

    def oblique_start_pose(self, screw_id: int, rng: np.random.Generator | int | None = None,
                           angle_range_deg: tuple[float, float] = (25.0, 65.0),
                           standoff_m: tuple[float, float] = (0.3, 0.5), tries: int = 200) -> FloatArray:
        """A reachable, collision-free T_base_camera looking at a screw from 25-65 deg off its normal.

        The optical axis passes through the screw's top centre at a range drawn from ``standoff_m`` (m);
        the arm holds it elbow-up (``START_MIN_ELBOW_RISE_M``).
        Raises UnreachablePose when no sample works.
        """
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        spec = self.spec(screw_id)
        lo, hi = (math.radians(a) for a in angle_range_deg)
        return self._sample_view(spec, gen, lambda: float(gen.uniform(lo, hi)), standoff_m, tries, centred=True,
                                 elbow_up=True)

    def top_view_pose(self, screw_id: int, rng: np.random.Generator | int | None = None,
                      standoff_m: tuple[float, float] = (0.3, 0.55), max_tilt_deg: float = 6.0,
                      tries: int = 200) -> FloatArray:
        """A reachable T_base_camera roughly aligned with a screw's surface normal (the paper's top views).

        The screw lands anywhere in the central part of the image, not necessarily at the centre.
        """
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        spec = self.spec(screw_id)
        tilt = math.radians(max_tilt_deg)
        return self._sample_view(spec, gen, lambda: float(gen.uniform(0, tilt)), standoff_m, tries, centred=False)

    def _sample_view(self, spec: ScrewSpec, gen: np.random.Generator, angle: Any, standoff_m: tuple[float, float],
                     tries: int, centred: bool, elbow_up: bool = False) -> FloatArray:
        n = spec.axis_base / np.linalg.norm(spec.axis_base)
        helper = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        e1 = np.cross(n, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        for _ in range(tries):
            theta, phi = angle(), float(gen.uniform(0, 2 * math.pi))
            direction = math.cos(theta) * n + math.sin(theta) * (math.cos(phi) * e1 + math.sin(phi) * e2)
            r = float(gen.uniform(*standoff_m))
            aim = spec.position_base_m.copy()
            if not centred:
                # shift the aim point in the surface so the screw is not always at the image centre
                half_fov = math.atan((self.intrinsics.width / 2) / self.intrinsics.fx) * 0.45
                s = r * math.tan(half_fov)
                aim = aim + gen.uniform(-s, s) * e1 + gen.uniform(-s, s) * e2 * 0.75
            eye = aim + r * direction
            z = aim - eye
            z /= np.linalg.norm(z)
            roll = float(gen.uniform(-math.pi, math.pi))
            ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
            x = np.cross(ref, z)
            x /= np.linalg.norm(x)
            y = np.cross(z, x)
            R = np.column_stack([x, y, z]) @ _rot_z(roll)
            T = make_transform(R, eye)
            if self._pose_usable(T, spec.position_base_m, elbow_up):
                return T
        raise UnreachablePose(f"no reachable, collision-free view of screw {spec.screw_id} found in {tries} tries")

    def reset_view(self, kind: str = "oblique", rng: np.random.Generator | int | None = None,
                   screw_id: int | None = None) -> FloatArray:
        """Teleport the camera to a sampled view ("oblique" or "top") of a (random) screw; returns T_base_camera."""
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        if kind not in ("oblique", "top"):
            raise ValueError(f"reset_view: kind must be 'oblique' or 'top', got {kind!r}")
        ids = self.target_screws() if screw_id is None else [screw_id]
        for _ in range(20):
            sid = int(gen.choice(ids))
            try:
                T = (self.oblique_start_pose(sid, gen, tries=40) if kind == "oblique"
                     else self.top_view_pose(sid, gen, tries=40))
            except UnreachablePose:
                continue
            self.teleport_camera(T)
            return T
        raise UnreachablePose(f"reset_view: no usable {kind} view found")


def _checked_seed(seed: object) -> int:
    """``seed`` as an int, or ValueError unless it is a non-negative integer (numpy's seeds are)."""
    try:
        value = int(seed)  # type: ignore[call-overload]
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"SimCell: seed must be a non-negative integer, got {seed!r}") from None
    if value < 0 or (isinstance(seed, float | np.floating) and value != seed):
        raise ValueError(f"SimCell: seed must be a non-negative integer, got {seed!r}")
    return value


def _checked_joints(q: object, what: str) -> FloatArray:
    """6 finite joint angles (rad) within the UR10e's joint limits, or ValueError naming ``what``."""
    try:
        arr = np.array(q, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: joints must be 6 numbers (rad), got {q!r}") from None
    if arr.shape != (6,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: joints must be 6 finite angles (rad), got {q!r}")
    if np.any(np.abs(arr) > ur10e.JOINT_LIMIT_RAD + 1e-9):
        raise ValueError(f"{what}: joints {np.round(arr, 4).tolist()} rad leave the UR10e's joint limits "
                         f"(+-{ur10e.JOINT_LIMIT_RAD:.4f} rad)")
    return arr


def _rot_z(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _frame_along(v: FloatArray) -> FloatArray:
    """A rotation whose z axis points along v."""
    z = v / max(float(np.linalg.norm(v)), 1e-12)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def silhouette_area_px(spec: ScrewSpec, T_camera_base: FloatArray, intrinsics: Intrinsics) -> float:
    """Pixels of a screw's unoccluded silhouette, counting parts outside the image (px).

    The silhouette of a union of convex parts is the union of their projected convex hulls.
    """
    polys = []
    for verts in spec.convex_parts_base:
        p = verts @ T_camera_base[:3, :3].T + T_camera_base[:3, 3]
        if np.any(p[:, 2] <= 1e-3):
            return 0.0
        uv = np.stack([intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.cx,
                       intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy], -1)
        polys.append(uv)
    allpts = np.concatenate(polys)
    ss = 4  # supersampling: the count / ss^2 estimates the area that OpenGL's centre-sampling rasterises
    lo = np.floor(allpts.min(0)) - 2
    hi = np.ceil(allpts.max(0)) + 2
    size = ((hi - lo) * ss).astype(int)
    if size[0] * size[1] > 16_000_000:
        return float(size[0] * size[1]) / ss**2
    canvas = np.zeros((int(size[1]), int(size[0])), np.uint8)
    shift = 4
    for uv in polys:
        pts = (uv - lo + 0.5) * ss - 0.5  # pixel-centre coordinates of the supersampled grid
        hull = cv2.convexHull(np.round(pts * (1 << shift)).astype(np.int32))
        cv2.fillConvexPoly(canvas, hull, 1, lineType=cv2.LINE_8, shift=shift)
    return float(canvas.sum()) / ss**2
