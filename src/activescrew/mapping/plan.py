"""Scan plan: camera viewpoints that see every screw-bearing surface of the pack at least once.

Surfaces come from the simulator's pack (``patches_from_pack``) or, on the real cell, from the
pack's bounding box (``patches_from_box``: its top and four sides). Each surface is cut into tiles;
candidate viewpoints (along each tile's normal, tilted up for vertical faces, and a top-down grid)
are kept when the UR10e can reach them within the safety limits, and a greedy set cover picks the
fewest that see every tile. A pack larger than the arm's reach gets several base positions (the
paper's mobile cart, §4): the plan says which base position takes which viewpoint, or names the
tiles no base position sees.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import (
    angle_between,
    check_transform,
    invert,
    look_along,
    make_transform,
    transform_points,
)
from activescrew.hardware.safety import SafetyLimits, UnsafeMotion, plan_steps

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ScanConfig:
    """Where the scan views go."""

    standoff_m: float = 0.42  # camera distance from a surface in a scan view, m (wider view than the loop's)
    tile_m: float = 0.18  # surfaces are cut into tiles no longer than this per side, m
    image_margin: float = 0.10  # a tile is seen when its corners are this far (image fraction) inside
    max_view_angle_deg: float = 55.0  # ...and the optical axis is this close to the -normal, deg
    side_tilts_deg: tuple[float, ...] = (0.0, 30.0, 50.0)  # views of vertical faces raised by these, deg
    side_azimuths_deg: tuple[float, ...] = (0.0, 35.0, -35.0)  # ...and turned about the vertical by these, deg
    vertical_below_deg: float = 60.0  # a surface whose normal is this far from +z counts as vertical, deg
    rolls_deg: tuple[float, ...] = (0.0, 90.0, -90.0, 180.0)  # camera rolls tried for reachability, deg
    base_step_m: float = 0.8  # spacing of automatic base positions along the pack's long axis, m
    max_base_positions: int = 7  # at most this many base positions are proposed automatically
    min_camera_height_m: float = 0.15  # scan cameras stay this far above the lowest surface point, m
    second_look_tilt_deg: float = 0.0  # >0: upward tiles also get a view this far off their normal, deg
    second_look_min_deg: float = 25.0  # ...differing this much from the views that see them, deg

    def __post_init__(self) -> None:
        if self.standoff_m <= 0 or self.tile_m <= 0:
            raise ValueError("ScanConfig: standoff_m and tile_m must be positive")
        if not 0 <= self.image_margin < 0.5:
            raise ValueError(f"ScanConfig.image_margin must be in [0, 0.5), got {self.image_margin}")
        for name in ("max_view_angle_deg", "vertical_below_deg", "second_look_tilt_deg"):
            if not 0.0 <= getattr(self, name) <= 90.0:
                raise ValueError(f"ScanConfig.{name} must be in [0, 90] deg, got {getattr(self, name)}")
        if not all(0.0 <= a <= 90.0 for a in self.side_tilts_deg):
            raise ValueError(f"ScanConfig.side_tilts_deg must each be in [0, 90] deg, got {self.side_tilts_deg}")
        if not all(-90.0 < a < 90.0 for a in self.side_azimuths_deg):
            raise ValueError(
                f"ScanConfig.side_azimuths_deg must each be in (-90, 90) deg, got {self.side_azimuths_deg}"
            )
        if not self.rolls_deg:
            raise ValueError("ScanConfig.rolls_deg must name at least one camera roll (deg)")
        if not 0.0 <= self.second_look_min_deg <= 180.0:
            raise ValueError(f"ScanConfig.second_look_min_deg must be in [0, 180] deg, got {self.second_look_min_deg}")
        if self.base_step_m <= 0 or self.max_base_positions < 1 or self.min_camera_height_m < 0:
            raise ValueError(
                "ScanConfig: base_step_m must be > 0 (m), max_base_positions >= 1 and min_camera_height_m >= 0 (m), "
                f"got {self.base_step_m}, {self.max_base_positions} and {self.min_camera_height_m}"
            )


@dataclass(frozen=True)
class SurfacePatch:
    """A screw-bearing face: rectangle of ``2 * half_extent_m`` around its centre (base frame, m)."""

    name: str
    centre_m: FloatArray  # [3] centre, reference frame, m
    normal: FloatArray  # [3] unit outward normal
    x_axis: FloatArray  # [3] unit in-plane axis of the first half extent
    half_extent_m: tuple[float, float]  # half sizes along x_axis and normal x x_axis, m

    def corners(self) -> FloatArray:
        """[4, 3] corners, m."""
        y = np.cross(self.normal, self.x_axis)
        hx, hy = self.half_extent_m
        return np.array(
            [self.centre_m + sx * hx * self.x_axis + sy * hy * y for sx in (-1, 1) for sy in (-1, 1)]
        )

    def local_coordinates(self, points_m: ArrayLike) -> FloatArray:
        """[N, 3] points (m) in the patch's frame: along x_axis, along normal x x_axis, and the height
        in front of its plane, m."""
        rel = np.asarray(points_m, dtype=float).reshape(-1, 3) - self.centre_m
        return rel @ np.column_stack([self.x_axis, np.cross(self.normal, self.x_axis), self.normal])

    def contains(self, point_m: ArrayLike, margin_m: float = 0.0) -> bool:
        """True when ``point_m`` (m) lies within ``margin_m`` (m) of the patch's plane and rectangle."""
        u, v, h = self.local_coordinates(point_m)[0]
        hx, hy = self.half_extent_m
        return abs(h) <= margin_m and abs(u) <= hx + margin_m and abs(v) <= hy + margin_m

    def tiles(self, tile_m: float) -> list[SurfacePatch]:
        """The patch cut into pieces no longer than ``tile_m`` per side."""
        y = np.cross(self.normal, self.x_axis)
        nx = max(1, math.ceil(2 * self.half_extent_m[0] / tile_m))
        ny = max(1, math.ceil(2 * self.half_extent_m[1] / tile_m))
        hx, hy = self.half_extent_m[0] / nx, self.half_extent_m[1] / ny
        out = []
        for i in range(nx):
            for j in range(ny):
                c = self.centre_m + (-self.half_extent_m[0] + (2 * i + 1) * hx) * self.x_axis
                c = c + (-self.half_extent_m[1] + (2 * j + 1) * hy) * y
                name = self.name if nx * ny == 1 else f"{self.name}[{i},{j}]"
                out.append(SurfacePatch(name, c, self.normal, self.x_axis, (hx, hy)))
        return out


def base_heading_deg(T_ref_base: ArrayLike) -> float:
    """The turn of a robot base position about the vertical, deg in (-180, 180], in the frame of base
    position 0 (0 for base position 0 itself; 180 for the far-side positions)."""
    R = np.asarray(T_ref_base, dtype=float)[:3, :3]
    return float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))


def patches_from_pack(pack: Any) -> list[SurfacePatch]:
    """The screw-bearing surfaces of a simulated pack (``activescrew.sim.pack.PackScene.surfaces``)."""
    out = []
    for s in pack.surfaces:
        T = np.asarray(s.T_base_surface, dtype=float)
        out.append(
            SurfacePatch(
                s.name,
                T[:3, 3].copy(),
                T[:3, 2].copy(),
                T[:3, 0].copy(),
                (float(s.half_extent_m[0]), float(s.half_extent_m[1])),
            )
        )
    return out


def patches_from_box(lo_m: ArrayLike, hi_m: ArrayLike, sides: bool = True) -> list[SurfacePatch]:
    """Top face (and the four sides) of an axis-aligned pack bounding box in the base frame (m)."""
    lo, hi = np.asarray(lo_m, dtype=float).reshape(3), np.asarray(hi_m, dtype=float).reshape(3)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(f"pack box: min {lo.tolist()} and max {hi.tolist()} must be finite numbers (m)")
    if not np.all(hi > lo):
        raise ValueError(f"pack box: max {hi.tolist()} must exceed min {lo.tolist()} on every axis (m)")
    c, h = (lo + hi) / 2, (hi - lo) / 2
    ex, ey, ez = np.eye(3)
    out = [SurfacePatch("top", np.array([c[0], c[1], hi[2]]), ez, ex, (h[0], h[1]))]
    if sides:
        out += [
            SurfacePatch("side_-x", np.array([lo[0], c[1], c[2]]), -ex, ey, (h[1], h[2])),
            SurfacePatch("side_+x", np.array([hi[0], c[1], c[2]]), ex, ey, (h[1], h[2])),
            SurfacePatch("side_-y", np.array([c[0], lo[1], c[2]]), -ey, ex, (h[0], h[2])),
            SurfacePatch("side_+y", np.array([c[0], hi[1], c[2]]), ey, ex, (h[0], h[2])),
        ]
    return out


@dataclass(frozen=True)
class Viewpoint:
    """One scan view: where the camera goes (reference frame) and which tiles it is meant to see."""

    T_ref_camera: FloatArray  # camera pose in the reference frame (= base frame of base position 0)
    base_index: int  # which base position takes it
    tiles: tuple[str, ...]  # tiles it covers (new ones first)
    kind: str  # "top", "normal", "tilted" (low side views) or "oblique" (second looks)


@dataclass
class ScanPlan:
    """Viewpoints in visiting order, the base positions they need, and what is left unseen."""

    viewpoints: list[Viewpoint]
    base_positions: list[FloatArray]  # T_ref_base of each base position (index 0: where the robot is)
    tiles: list[SurfacePatch]
    uncovered: list[str] = field(default_factory=list)  # tiles no base position can see
    message: str = ""

    def T_base_camera(self, viewpoint: Viewpoint) -> FloatArray:
        """The viewpoint's camera pose in the frame of the base position that takes it."""
        return invert(self.base_positions[viewpoint.base_index]) @ viewpoint.T_ref_camera

    def to_json(self) -> dict[str, Any]:
        return {
            "viewpoints": [
                {
                    "base": v.base_index,
                    "kind": v.kind,
                    "tiles": list(v.tiles),
                    "T_ref_camera": np.round(v.T_ref_camera, 6).tolist(),
                }
                for v in self.viewpoints
            ],
            "base_positions_m": [np.round(T[:3, 3], 4).tolist() for T in self.base_positions],
            # far-side positions stand turned by 180 deg: the cart's heading is part of where it stands
            "base_headings_deg": [round(base_heading_deg(T), 2) for T in self.base_positions],
            "tiles": len(self.tiles),
            "uncovered": list(self.uncovered),
            "message": self.message,
        }


Reachable = Callable[[FloatArray], bool]


def lowest_z_m(tiles: Sequence[SurfacePatch]) -> float:
    """Height of the lowest tile corner (reference frame, m); 0 without tiles."""
    return min(float(t.corners()[:, 2].min()) for t in tiles) if tiles else 0.0


def ik_reachability(T_tcp_camera: ArrayLike, limits: SafetyLimits | None = None) -> Reachable:
    """True for camera poses (base frame) with a UR10e IK solution and the TCP inside the safety limits."""
    from activescrew.sim import ur10e  # pure numpy kinematics, shared with the hardware adapter

    T_camera_tcp = invert(np.asarray(T_tcp_camera, dtype=float))
    lim = limits or SafetyLimits()

    def reachable(T_base_camera: FloatArray) -> bool:
        T_tcp = T_base_camera @ T_camera_tcp
        try:
            lim.check_position(T_tcp[:3, 3])
        except UnsafeMotion:
            return False
        return bool(ur10e.inverse(T_tcp))

    return reachable


def straight_path_reachability(
    T_start_tcp: ArrayLike,
    T_tcp_camera: ArrayLike,
    q_start: ArrayLike,
    limits: SafetyLimits | None = None,
) -> Reachable:
    """True for camera poses (base frame) that one straight TCP move from ``T_start_tcp`` (base frame,
    joints ``q_start``, rad) can take, as both adapters check before they move: every capped waypoint
    (``plan_steps`` under ``limits``) has a UR10e IK solution.

    An IK solution at the target alone does not say this: a side view near the robot's base can
    have one while the way there crosses the base's blind cylinder. Singularities on the way (the
    adapters' second check, a hundred IK solutions per move) are left to the run, which tries other
    rolls when a move is refused."""
    from activescrew.sim import ur10e  # pure numpy kinematics, shared with the hardware adapter

    T_start = np.asarray(T_start_tcp, dtype=float)
    T_camera_tcp = invert(np.asarray(T_tcp_camera, dtype=float))
    q0 = np.asarray(q_start, dtype=float).reshape(6)
    lim = limits or SafetyLimits()

    def reachable(T_base_camera: FloatArray) -> bool:
        try:
            steps = plan_steps(T_start, T_base_camera @ T_camera_tcp, lim)
        except UnsafeMotion:
            return False
        return all(ur10e.inverse(w, q0) for w in steps)

    return reachable


def _sees(T_ref_camera: FloatArray, tile: SurfacePatch, k: Intrinsics, cfg: ScanConfig) -> bool:
    if math.degrees(angle_between(T_ref_camera[:3, 2], -tile.normal)) > cfg.max_view_angle_deg:
        return False
    p = transform_points(invert(T_ref_camera), np.vstack([tile.corners(), tile.centre_m]))
    if np.any(p[:, 2] <= 0.12):
        return False
    u = k.fx * p[:, 0] / p[:, 2] + k.cx
    v = k.fy * p[:, 1] / p[:, 2] + k.cy
    mu, mv = cfg.image_margin * k.width, cfg.image_margin * k.height
    return bool(np.all((u >= mu) & (u <= k.width - 1 - mu) & (v >= mv) & (v <= k.height - 1 - mv)))


def _candidates(tiles: list[SurfacePatch], k: Intrinsics, cfg: ScanConfig) -> list[tuple[FloatArray, str]]:
    """Camera poses (reference frame, roll left to the caller) and their kind."""
    up = np.array([0.0, 0.0, 1.0])
    out: list[tuple[FloatArray, str]] = []
    for t in tiles:
        vertical = math.degrees(angle_between(t.normal, up)) > cfg.vertical_below_deg
        if vertical:
            horizontal = t.normal - np.dot(t.normal, up) * up
            horizontal /= max(float(np.linalg.norm(horizontal)), 1e-12)
            across = np.cross(up, horizontal)
            for azimuth in cfg.side_azimuths_deg:
                b = math.radians(azimuth)
                turned = math.cos(b) * horizontal + math.sin(b) * across
                for tilt in cfg.side_tilts_deg:
                    a = math.radians(tilt)
                    d = math.cos(a) * turned + math.sin(a) * up
                    out.append((look_along(d, t.centre_m, cfg.standoff_m), "tilted" if tilt else "normal"))
        else:
            out.append((look_along(t.normal, t.centre_m, cfg.standoff_m), "normal"))
    # a top-down grid over the upward tiles: fewer views where the pack is flat
    ups = [t for t in tiles if math.degrees(angle_between(t.normal, up)) <= cfg.vertical_below_deg]
    if ups:
        pts = np.vstack([t.corners() for t in ups])
        lo, hi = pts.min(0), pts.max(0)
        height = hi[2] + cfg.standoff_m
        fw = (1 - 2 * cfg.image_margin) * k.width / k.fx * cfg.standoff_m
        fh = (1 - 2 * cfg.image_margin) * k.height / k.fy * cfg.standoff_m
        foot = min(fw, fh)  # the roll is free, so use the short side
        nx = max(1, math.ceil((hi[0] - lo[0]) / foot))
        ny = max(1, math.ceil((hi[1] - lo[1]) / foot))
        for i in range(nx):
            for j in range(ny):
                x = lo[0] + (i + 0.5) * (hi[0] - lo[0]) / nx
                y = lo[1] + (j + 0.5) * (hi[1] - lo[1]) / ny
                out.append((look_along(up, np.array([x, y, height - cfg.standoff_m]), cfg.standoff_m), "top"))
    return out


def _second_looks(
    tiles: list[SurfacePatch],
    k: Intrinsics,
    reachable: Reachable,
    cfg: ScanConfig,
    bases: list[FloatArray],
    chosen: list[tuple[FloatArray, str, int, list[int]]],
    floor_z: float,
) -> list[tuple[FloatArray, str, int, list[int]]]:
    """Oblique views so each upward tile is also seen from a second direction.

    Cables and busbars lie above the module covers: a screw under one is hidden from straight above
    but often visible past it from the side. Greedy cover again, over the tiles still lacking a view
    whose optical axis differs by ``second_look_min_deg`` from those that already see them.
    """
    up = np.array([0.0, 0.0, 1.0])
    need = {
        i for i, t in enumerate(tiles) if math.degrees(angle_between(t.normal, up)) <= cfg.vertical_below_deg
    }
    axes: dict[int, list[FloatArray]] = {i: [] for i in need}
    for T_chosen, _, _, covered in chosen:
        for i in covered:
            if i in axes:
                axes[i].append(T_chosen[:3, 2])
    a = math.radians(cfg.second_look_tilt_deg)
    options: list[tuple[FloatArray, int, set[int]]] = []
    for i in sorted(need):
        t = tiles[i]
        e1 = np.cross(t.normal, t.x_axis)
        for az in range(4):
            phi = az * math.pi / 2
            d = math.cos(a) * t.normal + math.sin(a) * (math.cos(phi) * t.x_axis + math.sin(phi) * e1)
            T0 = look_along(d, t.centre_m, cfg.standoff_m)
            if T0[2, 3] < floor_z + cfg.min_camera_height_m:
                continue
            for b, T_ref_base in enumerate(bases):
                T = reachable_roll(T0, T_ref_base, cfg, reachable)
                if T is not None:
                    options.append((T, b, {j for j, tj in enumerate(tiles) if _sees(T, tj, k, cfg)}))
                    break

    def new_directions(o: tuple[FloatArray, int, set[int]]) -> set[int]:
        z = o[0][:3, 2]
        return {
            j
            for j in o[2] & need
            if all(math.degrees(angle_between(z, v)) >= cfg.second_look_min_deg for v in axes[j])
        }

    out: list[tuple[FloatArray, str, int, list[int]]] = []
    while need and options:
        gains = [new_directions(o) for o in options]
        best = int(np.argmax([len(g) for g in gains]))
        if not gains[best]:
            break
        T, b, sees = options.pop(best)
        out.append((T, "oblique", b, sorted(gains[best]) + sorted(sees - gains[best])))
        for j in sees:
            if j in axes:
                axes[j].append(T[:3, 2])
        need -= gains[best]
    return out


def _side_view_from_start(
    option: tuple[FloatArray, str, int, set[int]],
    bases: Sequence[FloatArray],
    tiles: list[SurfacePatch],
    intrinsics: Intrinsics,
    cfg: ScanConfig,
    reachable: Reachable,
    from_start: Reachable,
) -> tuple[FloatArray, str, int, set[int]] | None:
    """``option`` when the start pose reaches it by a straight move; else the first roll of it that is
    reachable both ways (with the tiles it sees), or None."""
    T, kind, b, seen = option
    if from_start(invert(bases[b]) @ T):
        return option
    R = reachable_roll(T, bases[b], cfg, lambda T_base_camera: reachable(T_base_camera) and from_start(T_base_camera))
    if R is None:
        return None
    sees = {i for i, t in enumerate(tiles) if _sees(R, t, intrinsics, cfg)}
    return (R, kind, b, sees) if sees else None


def reachable_roll(
    T0: FloatArray, T_ref_base: FloatArray, cfg: ScanConfig, reachable: Reachable
) -> FloatArray | None:
    """The first of ``cfg.rolls_deg`` that makes view T0 reachable from this base position, or None."""
    T_base_ref = invert(T_ref_base)
    for roll in cfg.rolls_deg:
        T = _rolled(T0, roll)
        if reachable(T_base_ref @ T):
            return T
    return None


def _rolled(T: FloatArray, roll_deg: float) -> FloatArray:
    a = math.radians(roll_deg)
    c, s = math.cos(a), math.sin(a)
    return T @ make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))


def auto_base_positions(tiles: list[SurfacePatch], cfg: ScanConfig) -> list[FloatArray]:
    """T_ref_base of base positions along the pack's long horizontal axis (index 0 = identity).

    Offsets 0, +-step, +-2 step, ... on the robot's side, then the same mirrored to the far side of
    the pack (turned by pi about z), until ``max_base_positions``. Without tiles only the robot's own.
    """
    if not tiles:
        return [np.eye(4)]
    pts = np.vstack([t.centre_m for t in tiles])
    spread = pts.max(0) - pts.min(0)
    long_i = int(np.argmax(spread[:2]))
    axis, across = np.eye(3)[long_i], np.eye(3)[1 - long_i]
    centre_across = float((pts.max(0) + pts.min(0))[1 - long_i] / 2)
    mirror = make_transform(np.diag([-1.0, -1.0, 1.0]), 2 * centre_across * across)
    offsets = [0.0]
    k = 1
    while len(offsets) < cfg.max_base_positions:
        offsets += [k * cfg.base_step_m, -k * cfg.base_step_m]
        k += 1
    near = [make_transform(translation=o * axis) for o in offsets]
    far = [make_transform(translation=o * axis) @ mirror for o in offsets]
    out = [T for pair in zip(near, far, strict=True) for T in pair]
    return out[: cfg.max_base_positions]


def plan_scan(
    patches: Sequence[SurfacePatch],
    intrinsics: Intrinsics,
    reachable: Reachable,
    config: ScanConfig | None = None,
    base_positions: Sequence[FloatArray] | str | None = None,
    start_position_m: ArrayLike | None = None,
    from_start: Reachable | None = None,
) -> ScanPlan:
    """Viewpoints covering every tile of ``patches``, each reachable from one base position.

    ``reachable(T_base_camera)`` decides reachability in a base position's own frame. With
    ``base_positions=None`` only the robot's current position is used; a list gives T_ref_base of each
    position (rigid, the first the identity: where the robot stands); ``"auto"`` proposes
    positions along the pack's long axis (``ScanConfig.base_step_m``) and uses only the ones needed.
    ``from_start`` (same frame; ``straight_path_reachability``) also has to hold for the low side views,
    which the run takes by a straight move from the start pose.
    """
    cfg = config or ScanConfig()
    tiles = [t for p in patches for t in p.tiles(cfg.tile_m)]
    if isinstance(base_positions, str):
        if base_positions != "auto":
            raise ValueError(
                f"plan_scan: base_positions must be a list of transforms, None or 'auto', "
                f"got {base_positions!r}"
            )
        bases = auto_base_positions(tiles, cfg)
    elif base_positions is not None:
        bases = [check_transform(T, f"plan_scan: base_positions[{i}]") for i, T in enumerate(base_positions)]
        if not bases or not np.allclose(bases[0], np.eye(4), atol=1e-9):
            raise ValueError(
                "plan_scan: base_positions must start with the robot's present position, the identity (the "
                "reference frame is that of base position 0)"
            )
    else:
        bases = [np.eye(4)]
    # (pose, kind, base, covered tile indices) for every reachable candidate
    options: list[tuple[FloatArray, str, int, set[int]]] = []
    floor_z = lowest_z_m(tiles)
    for T0, kind in _candidates(tiles, intrinsics, cfg):
        if T0[2, 3] < floor_z + cfg.min_camera_height_m:
            continue
        for b, T_ref_base in enumerate(bases):
            T = reachable_roll(T0, T_ref_base, cfg, reachable)
            if T is not None:
                seen = {i for i, t in enumerate(tiles) if _sees(T, t, intrinsics, cfg)}
                if seen:
                    options.append((T, kind, b, seen))
    uncovered = set(range(len(tiles)))
    chosen: list[tuple[FloatArray, str, int, list[int]]] = []
    used_bases: list[int] = []
    while uncovered:
        # stay on the bases already in use while they still help; a new base only when they do not
        def gain(
            o: tuple[FloatArray, str, int, set[int]],
            left: set[int] = uncovered,
            bases_in_use: list[int] = used_bases,
        ) -> tuple[int, int, int]:
            in_use = o[2] in bases_in_use or not bases_in_use and o[2] == 0
            return (int(in_use), len(o[3] & left), -o[2])

        helpful = [o for o in options if o[3] & uncovered]
        if not helpful:
            break
        best = max(helpful, key=gain)
        if best[2] not in used_bases and any(o[2] in used_bases for o in helpful):
            best = max((o for o in helpful if o[2] in used_bases), key=gain)
        if best[1] == "tilted" and from_start is not None:
            # checked only for the views the cover picks: a path check costs a hundred IK solutions
            replacement = _side_view_from_start(best, bases, tiles, intrinsics, cfg, reachable, from_start)
            if replacement is not best:
                options = [o for o in options if o is not best]
                if replacement is not None:
                    options.append(replacement)
                continue
        new = sorted(best[3] & uncovered)
        chosen.append((best[0], best[1], best[2], new + sorted(best[3] - set(new))))
        uncovered -= best[3]
        if best[2] not in used_bases:
            used_bases.append(best[2])
    if cfg.second_look_tilt_deg > 0:
        chosen += _second_looks(tiles, intrinsics, reachable, cfg, bases, chosen, floor_z)
        # a second look may need a base position the cover did not use: its views are the plan's too
        used_bases += [b for b in dict.fromkeys(c[2] for c in chosen) if b not in used_bases]
    # renumber the used bases and order the views: base by base, nearest next. Base 0 stays 0 also when
    # it takes no view: index 0 is where the robot stands (the run starts there and asks for a move)
    if used_bases:
        if 0 in used_bases:
            used_bases.remove(0)
        used_bases.insert(0, 0)
    new_index = {b: i for i, b in enumerate(used_bases)}
    viewpoints: list[Viewpoint] = []
    for b in used_bases:
        group = [c for c in chosen if c[2] == b]
        here = (
            np.asarray(start_position_m, dtype=float)
            if start_position_m is not None and b == used_bases[0]
            else (group[0][0][:3, 3] if group else np.zeros(3))
        )
        # views from above in nearest-next order; then the low side views, those nearest the robot's
        # base (where the arm folds most) last
        above = [c for c in group if c[1] != "tilted"]
        sides = [c for c in group if c[1] == "tilted"]
        T_base_ref = invert(bases[b])
        sides.sort(key=lambda c: -float(np.linalg.norm(transform_points(T_base_ref, c[0][:3, 3])[:2])))
        ordered = []
        while above:
            nxt = above.pop(int(np.argmin([float(np.linalg.norm(c[0][:3, 3] - here)) for c in above])))
            ordered.append(nxt)
            here = nxt[0][:3, 3]
        for c in ordered + sides:
            viewpoints.append(Viewpoint(c[0], new_index[b], tuple(tiles[i].name for i in c[3]), c[1]))
    plan = ScanPlan(
        viewpoints,
        [bases[b] for b in used_bases] or [np.eye(4)],
        tiles,
        sorted(tiles[i].name for i in uncovered),
    )
    if plan.uncovered:
        pts = np.vstack([t.centre_m for t in tiles])
        span = float(np.max(np.linalg.norm(pts[:, None, :2] - pts[None, :, :2], axis=2)))
        hint = (
            "give base positions for a mobile base (base_positions='auto', `--base-positions auto`)"
            if len(bases) == 1
            else "add base positions nearer to them or loosen the safety limits"
        )
        plan.message = (
            f"{len(plan.uncovered)} of {len(tiles)} surface tiles cannot be seen from any reachable "
            f"viewpoint ({len(bases)} base position(s) tried; the pack spans {span:.2f} m, "
            f"UR10e reach is 1.3 m): "
            f"{', '.join(plan.uncovered[:8])}{' ...' if len(plan.uncovered) > 8 else ''}; {hint}"
        )
    elif len(plan.base_positions) > 1:
        plan.message = f"the pack needs {len(plan.base_positions)} base positions: " + "; ".join(
            f"base {i} at {np.round(T[:3, 3], 3).tolist()} m takes "
            f"{sum(v.base_index == i for v in viewpoints)} view(s)"
            for i, T in enumerate(plan.base_positions)
        )
    else:
        plan.message = f"{len(viewpoints)} viewpoints from one base position cover all {len(tiles)} tiles"
    return plan
