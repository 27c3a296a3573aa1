"""Procedural EV battery packs: tray, modules, flanges, brackets, busbars, cables, labels, screws and nuts.

Everything is generated from a numpy Generator and expressed in the robot base frame (m). The
result is MJCF text (geoms, materials, textures) plus the ground truth of every screw, including
the convex pieces (washer, head, stud) whose projections give a screw's unoccluded silhouette.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

CLASS_NAMES = ("hex_screw", "hex_nut")

# ISO 4017 (hex head screw), ISO 4032 (hex nut), ISO 7089 (plain washer), in mm:
# thread d, width across flats s, head height k, nut height m, washer outer d2, washer thickness h.
ISO_SIZES: dict[str, tuple[float, float, float, float, float, float]] = {
    "M5": (5.0, 8.0, 3.5, 4.7, 10.0, 1.0),
    "M6": (6.0, 10.0, 4.0, 5.2, 12.0, 1.6),
    "M8": (8.0, 13.0, 5.3, 6.8, 16.0, 1.6),
    "M10": (10.0, 16.0, 6.4, 8.4, 20.0, 2.0),
}
# Coarse thread pitch (ISO 261), mm: a stud ends about two pitches beyond its nut.
PITCH_MM = {"M5": 0.8, "M6": 1.0, "M8": 1.25, "M10": 1.5}

# name: (rgba, specular, shininess, is_metal)
SCREW_MATERIALS: dict[str, tuple[tuple[float, float, float], float, float]] = {
    "zinc_plated": ((0.74, 0.76, 0.80), 0.9, 0.7),
    "black_oxide": ((0.10, 0.10, 0.11), 0.5, 0.5),
    "yellow_zinc": ((0.78, 0.64, 0.30), 0.8, 0.6),
    "stainless": ((0.66, 0.66, 0.68), 1.0, 0.85),
}
SURFACE_MATERIALS: dict[str, tuple[tuple[float, float, float], float, float]] = {
    "paint_grey": ((0.52, 0.54, 0.57), 0.25, 0.3),
    "paint_blue": ((0.16, 0.25, 0.42), 0.3, 0.3),
    "paint_black": ((0.11, 0.11, 0.12), 0.3, 0.35),
    "aluminium": ((0.62, 0.63, 0.65), 0.5, 0.4),
    "black_plastic": ((0.07, 0.07, 0.08), 0.2, 0.2),
    "orange_hv": ((0.93, 0.42, 0.05), 0.3, 0.3),
    "copper": ((0.62, 0.34, 0.19), 0.5, 0.5),
    "foam": ((0.30, 0.30, 0.33), 0.02, 0.05),
    "foam_pink": ((0.80, 0.55, 0.60), 0.02, 0.05),
    "cable_orange": ((0.95, 0.45, 0.07), 0.3, 0.5),
    "cable_black": ((0.05, 0.05, 0.05), 0.4, 0.4),
    "table": ((0.42, 0.36, 0.30), 0.1, 0.1),
    "steel_dark": ((0.30, 0.31, 0.33), 0.5, 0.4),
}
METALS = {"zinc_plated", "black_oxide", "yellow_zinc", "stainless", "aluminium", "copper", "steel_dark"}
# Screw finishes that are nearly the colour of a surface (paper Fig. 20: screws close to the background).
CAMOUFLAGE = {
    "black_plastic": "black_oxide",
    "paint_black": "black_oxide",
    "aluminium": "stainless",
    "paint_grey": "zinc_plated",
    "copper": "yellow_zinc",
}


@dataclass(frozen=True)
class ScrewSpec:
    """One screw or nut of the pack, view-independent (base frame, m)."""

    screw_id: int  # index in the pack
    class_name: str  # "hex_screw" or "hex_nut"
    size: str  # ISO thread size, "M5".."M10"
    position_base_m: FloatArray  # top centre of the fastener on its axis (a nut's stud tip), base frame, m
    head_top_base_m: FloatArray  # centre of the top face of the hexagon (head or nut), base frame, m
    axis_base: FloatArray  # unit axis out of the surface
    surface_normal_base: FloatArray  # unit normal of the surface it sits on
    surface_name: str  # the part it is fastened to
    material: str  # finish of the head
    geom_names: tuple[str, ...]  # MuJoCo geoms that make up this screw
    convex_parts_base: tuple[FloatArray, ...]  # vertices [N, 3] of each convex piece, base frame, m
    across_flats_m: float  # width across flats s, m
    head_height_m: float  # head height k (or nut height m), m

    @property
    def class_id(self) -> int:
        return CLASS_NAMES.index(self.class_name)


@dataclass(frozen=True)
class Surface:
    """A screw-bearing face: a rectangle in its own frame (z = outward normal)."""

    name: str
    T_base_surface: FloatArray  # pose of the rectangle centre, z along the outward normal
    half_extent_m: tuple[float, float]  # half sizes along the surface x and y, m
    kind: str  # "horizontal", "tilted" or "vertical"


@dataclass
class PackScene:
    """MJCF pieces of a generated pack and its ground truth."""

    geoms_xml: list[str] = field(default_factory=list)
    assets_xml: list[str] = field(default_factory=list)
    assets: dict[str, bytes] = field(default_factory=dict)
    screws: list[ScrewSpec] = field(default_factory=list)
    surfaces: list[Surface] = field(default_factory=list)
    geom_material: dict[str, str] = field(default_factory=dict)  # geom name -> material name
    collidable: list[str] = field(default_factory=list)  # geoms the arm must not touch
    # parts lying over other surfaces that come off once their fasteners are out (busbars, the tilted
    # bracket, the HV cover): screw-bearing surface name -> the part's geoms (its fasteners not included)
    removable_parts: dict[str, tuple[str, ...]] = field(default_factory=dict)
    bounds_min: FloatArray = field(default_factory=lambda: np.full(3, np.inf))
    bounds_max: FloatArray = field(default_factory=lambda: np.full(3, -np.inf))


def quat_from_matrix(R: FloatArray) -> FloatArray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    out = np.array(q)
    return out / np.linalg.norm(out)


def rot_x(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def rot_y(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def rot_z(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def frame(R: FloatArray, p: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def _fmt(values: FloatArray | tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def hex_head_vertices(s: float, k: float, nut: bool) -> FloatArray:
    """Vertices of a chamfered hexagon prism (m), base at z = 0, axis +z, flats facing +-y at yaw 0."""
    e = s / math.cos(math.pi / 6)
    c = 0.12 * k  # chamfer height
    hex_angles = np.arange(6) * math.pi / 3
    circ_angles = np.arange(24) * math.pi / 12
    hexagon = np.stack([e / 2 * np.cos(hex_angles), e / 2 * np.sin(hex_angles)], -1)
    circle = np.stack([0.95 * s / 2 * np.cos(circ_angles), 0.95 * s / 2 * np.sin(circ_angles)], -1)
    rings = []
    if nut:
        rings += [(circle, 0.0), (hexagon, c)]
    else:
        rings += [(hexagon, 0.0)]
    rings += [(hexagon, k - c), (circle, k)]
    return np.concatenate([np.column_stack([xy, np.full(len(xy), z)]) for xy, z in rings])


def cylinder_vertices(radius: float, z0: float, z1: float, n: int = 16) -> FloatArray:
    """Vertices of a cylinder (m) as MuJoCo draws it with numslices = 16, axis +z."""
    a = np.arange(n) * 2 * math.pi / n
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], -1)
    return np.concatenate([np.column_stack([ring, np.full(n, z0)]), np.column_stack([ring, np.full(n, z1)])])


def _noise_texture(rng: np.random.Generator, size: int, strength: float, streaks: bool) -> bytes:
    """Grey PNG with fine grain (and brushed streaks for metal), mean about 0.9 so it tints materials."""
    base: np.ndarray = cv2.GaussianBlur(rng.normal(0.0, 1.0, (size, size)).astype(np.float32), (0, 0), 1.2)
    if streaks:
        line = rng.normal(0.0, 1.0, (size, 1)).astype(np.float32)
        base = 0.5 * base + np.repeat(line, size, axis=1)
    base = base / (base.std() + 1e-6)
    grey = np.clip(230 + strength * 25 * base, 0, 255).astype(np.uint8)
    img = np.repeat(grey[:, :, None], 3, axis=2)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def label_image(rng: np.random.Generator, kind: str) -> NDArray[np.uint8]:
    """An RGB label: a high-voltage warning, a barcode sticker or a type plate."""
    if kind == "warning":
        img = np.full((160, 320, 3), (250, 205, 20), np.uint8)
        pts = np.array([[20, 140], [80, 20], [140, 140]], np.int32)
        cv2.fillConvexPoly(img, pts, (20, 20, 20))
        cv2.fillConvexPoly(img, np.array([[34, 132], [80, 40], [126, 132]], np.int32), (250, 205, 20))
        cv2.line(img, (84, 60), (72, 95), (20, 20, 20), 6)
        cv2.line(img, (72, 95), (88, 95), (20, 20, 20), 6)
        cv2.line(img, (88, 95), (76, 125), (20, 20, 20), 6)
        cv2.putText(img, "DANGER", (155, 70), cv2.FONT_HERSHEY_SIMPLEX, 1.1, (20, 20, 20), 3, cv2.LINE_AA)
        cv2.putText(img, "HIGH VOLTAGE", (152, 110), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (20, 20, 20), 2, cv2.LINE_AA)
        cv2.putText(img, "400 V DC", (170, 140), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (20, 20, 20), 2, cv2.LINE_AA)
    elif kind == "barcode":
        img = np.full((120, 320, 3), 245, np.uint8)
        x = 16
        while x < 300:
            w = int(rng.integers(2, 7))
            if rng.random() < 0.6:
                img[12:80, x : x + w] = 15
            x += w + int(rng.integers(1, 4))
        serial = "".join(str(int(d)) for d in rng.integers(0, 10, 12))
        cv2.putText(img, serial, (20, 108), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (15, 15, 15), 2, cv2.LINE_AA)
    else:
        img = np.full((200, 300, 3), (200, 202, 205), np.uint8)
        cv2.rectangle(img, (6, 6), (294, 194), (40, 40, 40), 3)
        lines = ["Li-ion MODULE", f"{int(rng.integers(40, 80))} Ah  {int(rng.integers(20, 60))} V",
                 f"S/N {int(rng.integers(10**6, 10**7))}", "Made in EU"]
        for i, text in enumerate(lines):
            cv2.putText(img, text, (18, 45 + 42 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.75, (30, 30, 30), 2, cv2.LINE_AA)
    return img


def _png(img_rgb: NDArray[np.uint8]) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("cannot encode texture image as PNG")
    return buf.tobytes()


class PackBuilder:
    """Accumulates geoms, materials and screws; see :func:`generate_pack`."""

    def __init__(self, rng: np.random.Generator, scene: PackScene | None = None) -> None:
        self.rng = rng
        self._materials: set[str] = set()
        self._meshes: set[str] = set()
        if scene is not None:  # add to an existing scene (its textures are already there)
            self.scene = scene
            self._n = 100_000
            return
        self.scene = PackScene()
        self._n = 0
        self.scene.assets["grain.png"] = _noise_texture(rng, 256, 0.12, False)
        self.scene.assets["brushed.png"] = _noise_texture(rng, 256, 0.08, True)
        self.scene.assets_xml.append('<texture name="grain" type="2d" file="grain.png"/>')
        self.scene.assets_xml.append('<texture name="brushed" type="2d" file="brushed.png"/>')

    # --- materials -------------------------------------------------------------------------
    def material(self, name: str) -> str:
        """Material name, created on first use with a per-pack colour jitter."""
        if name in self._materials:
            return name
        table = SCREW_MATERIALS if name in SCREW_MATERIALS else SURFACE_MATERIALS
        rgb, spec, shin = table[name]
        jitter = (1.0 + self.rng.uniform(-0.08, 0.08)) * (1.0 + self.rng.uniform(-0.015, 0.015, 3))
        rgba = (*np.clip(np.asarray(rgb) * jitter, 0, 1), 1.0)
        tex = ""
        if name in ("aluminium", "steel_dark", "copper"):
            tex = ' texture="brushed" texrepeat="2 2" texuniform="true"'
        elif name not in SCREW_MATERIALS and not name.startswith("cable"):
            tex = ' texture="grain" texrepeat="8 8" texuniform="true"'
        refl = 0.0
        self.scene.assets_xml.append(
            f'<material name="{name}" rgba="{_fmt(rgba)}" specular="{spec}" shininess="{shin}"'
            f' reflectance="{refl}"{tex}/>'
        )
        self._materials.add(name)
        return name

    def _name(self, prefix: str) -> str:
        self._n += 1
        return f"{prefix}{self._n}"

    def _extend_bounds(self, points: FloatArray) -> None:
        p = np.atleast_2d(points)
        self.scene.bounds_min = np.minimum(self.scene.bounds_min, p.min(0))
        self.scene.bounds_max = np.maximum(self.scene.bounds_max, p.max(0))

    # --- primitives ------------------------------------------------------------------------
    def box(self, prefix: str, centre: FloatArray, half: FloatArray, R: FloatArray, mat: str,
            collide: bool = True, group: int = 0) -> str:
        name = self._name(prefix)
        self.scene.geoms_xml.append(
            f'<geom name="{name}" type="box" size="{_fmt(half)}" pos="{_fmt(centre)}"'
            f' quat="{_fmt(quat_from_matrix(R))}" material="{self.material(mat)}" group="{group}"/>'
        )
        self.scene.geom_material[name] = mat
        if collide:
            self.scene.collidable.append(name)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        self._extend_bounds(corners @ R.T + centre)
        return name

    def cylinder(self, prefix: str, p0: FloatArray, p1: FloatArray, radius: float, mat: str,
                 group: int = 0, kind: str = "cylinder", collide: bool = True) -> str:
        name = self._name(prefix)
        self.scene.geoms_xml.append(
            f'<geom name="{name}" type="{kind}" size="{radius:.6g}" fromto="{_fmt(np.r_[p0, p1])}"'
            f' material="{self.material(mat)}" group="{group}"/>'
        )
        self.scene.geom_material[name] = mat
        if collide:
            self.scene.collidable.append(name)
        self._extend_bounds(np.stack([p0, p1]))
        return name

    def mesh_geom(self, prefix: str, mesh: str, vertices: FloatArray, T: FloatArray, mat: str,
                  group: int) -> str:
        if mesh not in self._meshes:
            self.scene.assets_xml.append(f'<mesh name="{mesh}" vertex="{_fmt(vertices.reshape(-1))}"/>')
            self._meshes.add(mesh)
        name = self._name(prefix)
        self.scene.geoms_xml.append(
            f'<geom name="{name}" type="mesh" mesh="{mesh}" pos="{_fmt(T[:3, 3])}"'
            f' quat="{_fmt(quat_from_matrix(T[:3, :3]))}" material="{self.material(mat)}" group="{group}"/>'
        )
        self.scene.geom_material[name] = mat
        self.scene.collidable.append(name)
        return name

    def label(self, kind: str, T_surface: FloatArray, centre_xy: tuple[float, float], width: float,
              yaw: float = 0.0) -> str:
        img = label_image(self.rng, kind)
        height = width * img.shape[0] / img.shape[1]
        tex = self._name("labeltex")
        self.scene.assets[f"{tex}.png"] = _png(img)
        self.scene.assets_xml.append(f'<texture name="{tex}" type="2d" file="{tex}.png"/>')
        self.scene.assets_xml.append(
            f'<material name="{tex}_mat" texture="{tex}" texrepeat="1 1" specular="0.15" shininess="0.2"/>'
        )
        R = T_surface[:3, :3] @ rot_z(yaw)
        p = T_surface[:3, :3] @ np.array([centre_xy[0], centre_xy[1], 0.0003]) + T_surface[:3, 3]
        name = self._name("label")
        self.scene.geoms_xml.append(
            f'<geom name="{name}" type="plane" size="{width / 2:.6g} {height / 2:.6g} 0.01" pos="{_fmt(p)}"'
            f' quat="{_fmt(quat_from_matrix(R))}" material="{tex}_mat" contype="0" conaffinity="0" group="0"/>'
        )
        self.scene.geom_material[name] = "label"
        return name

    def textured_plane(self, name: str, image_rgb: NDArray[np.uint8], size_m: tuple[float, float],
                       T: FloatArray) -> None:
        """A rectangle showing ``image_rgb`` unmirrored from its +z side (image u along +x, v along -y)."""
        img = np.ascontiguousarray(np.asarray(image_rgb, dtype=np.uint8))
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"textured plane {name!r}: image must be HxWx3 uint8, got shape {img.shape}")
        self.scene.assets[f"{name}_tex.png"] = _png(img)
        self.scene.assets_xml.append(f'<texture name="{name}_tex" type="2d" file="{name}_tex.png"/>')
        self.scene.assets_xml.append(
            f'<material name="{name}_mat" texture="{name}_tex" texrepeat="1 1" specular="0.05" shininess="0.1"/>'
        )
        self.scene.geoms_xml.append(
            f'<geom name="{name}" type="plane" size="{size_m[0] / 2:.6g} {size_m[1] / 2:.6g} 0.01"'
            f' pos="{_fmt(T[:3, 3])}" quat="{_fmt(quat_from_matrix(T[:3, :3]))}" material="{name}_mat"'
            ' contype="0" conaffinity="0" group="0"/>'
        )
        self.scene.geom_material[name] = "label"

    # --- fasteners -------------------------------------------------------------------------
    def fastener(self, surface: Surface, xy: tuple[float, float], class_name: str, size: str, finish: str,
                 washer: bool = True) -> ScrewSpec:
        d, s, k, m, d2, h = (v / 1000.0 for v in ISO_SIZES[size])
        T_s = surface.T_base_surface
        R_s = T_s[:3, :3]
        n = R_s[:, 2]
        p = T_s[:3, 3] + R_s @ np.array([xy[0], xy[1], 0.0])
        sid = len(self.scene.screws)
        names: list[str] = []
        parts: list[FloatArray] = []
        stud_mat = "zinc_plated" if finish != "stainless" else "stainless"
        h_w = h if washer else 0.0
        if washer:
            wv = cylinder_vertices(d2 / 2, 0.0, h)
            names.append(self.cylinder(f"s{sid}_washer", p, p + n * h, d2 / 2, finish if
                                       self.rng.random() < 0.5 else stud_mat, group=1))
            parts.append(wv @ R_s.T + p)
        yaw = float(self.rng.uniform(0, math.pi / 3))
        R_h = R_s @ rot_z(yaw)
        T_h = frame(R_h, p + n * h_w)
        is_nut = class_name == "hex_nut"
        height = m if is_nut else k
        verts = hex_head_vertices(s, height, nut=is_nut)
        names.append(self.mesh_geom(f"s{sid}_head", f"{'nut' if is_nut else 'head'}_{size}", verts, T_h, finish,
                                    group=1))
        parts.append(verts @ R_h.T + T_h[:3, 3])
        top_height = h_w + height
        if is_nut:
            top_height += 2 * PITCH_MM[size] / 1000.0
            names.append(self.cylinder(f"s{sid}_stud", p, p + n * top_height, d / 2 * 0.95, stud_mat, group=1))
            parts.append(cylinder_vertices(d / 2 * 0.95, 0.0, top_height) @ R_s.T + p)
        spec = ScrewSpec(
            screw_id=sid,
            class_name=class_name,
            size=size,
            position_base_m=p + n * top_height,
            head_top_base_m=p + n * (h_w + height),
            axis_base=n.copy(),
            surface_normal_base=n.copy(),
            surface_name=surface.name,
            material=finish,
            geom_names=tuple(names),
            convex_parts_base=tuple(parts),
            across_flats_m=s,
            head_height_m=height,
        )
        self.scene.screws.append(spec)
        self._extend_bounds(np.concatenate(parts))
        return spec

    def finish_for(self, surface_mat: str) -> str:
        if surface_mat in CAMOUFLAGE and self.rng.random() < 0.2:
            return CAMOUFLAGE[surface_mat]
        return str(self.rng.choice(list(SCREW_MATERIALS), p=[0.45, 0.25, 0.15, 0.15]))

    def row(self, surface: Surface, surface_mat: str, class_name: str, size: str, along: int,
            pitch: float, margin: float, offset: float = 0.0) -> None:
        """Fasteners in a row along the surface's x (along=0) or y (along=1) axis."""
        half = surface.half_extent_m[along] - margin
        count = max(1, int(2 * half / pitch) + 1)
        finish = self.finish_for(surface_mat)
        washer = self.rng.random() < 0.8
        for i in range(count):
            t = -half + (2 * half * i / (count - 1) if count > 1 else half)
            xy = (t, offset) if along == 0 else (offset, t)
            self.fastener(surface, xy, class_name, size, finish, washer)


def _surface(builder: PackBuilder, name: str, T: FloatArray, half: tuple[float, float], kind: str) -> Surface:
    s = Surface(name=name, T_base_surface=T, half_extent_m=half, kind=kind)
    builder.scene.surfaces.append(s)
    return s


def generate_pack(rng: np.random.Generator, centre_xy: tuple[float, float] = (0.62, 0.0)) -> PackScene:
    """A random battery pack on a table (table top at z = 0), long side along the base y axis."""
    b = PackBuilder(rng)
    cx, cy = centre_xy
    I3 = np.eye(3)
    # table and tray
    b.box("table", np.array([cx + 0.1, cy, -0.03]), np.array([0.6, 1.0, 0.03]), I3, "table")
    length = float(rng.uniform(0.62, 0.78))  # along y
    width = float(rng.uniform(0.36, 0.44))  # along x
    wall_h = float(rng.uniform(0.10, 0.15))
    t = 0.006
    tray_mat = str(rng.choice(["paint_grey", "paint_black", "paint_blue", "aluminium"]))
    b.box("tray_floor", np.array([cx, cy, t / 2]), np.array([width / 2, length / 2, t / 2]), I3, tray_mat)
    walls = [
        ("wall_xn", np.array([cx - width / 2 + t / 2, cy, wall_h / 2]), np.array([t / 2, length / 2, wall_h / 2])),
        ("wall_xp", np.array([cx + width / 2 - t / 2, cy, wall_h / 2]), np.array([t / 2, length / 2, wall_h / 2])),
        ("wall_yn", np.array([cx, cy - length / 2 + t / 2, wall_h / 2]), np.array([width / 2, t / 2, wall_h / 2])),
        ("wall_yp", np.array([cx, cy + length / 2 - t / 2, wall_h / 2]), np.array([width / 2, t / 2, wall_h / 2])),
    ]
    for name, c, h in walls:
        b.box(name, c, h, I3, tray_mat)
    # flange rim around the top of the walls, with rows of screws
    fw = float(rng.uniform(0.028, 0.04))
    rim_size = str(rng.choice(["M6", "M8"]))
    pitch = float(rng.uniform(0.07, 0.11))
    for side, (sx, sy) in enumerate([(-1, 0), (1, 0), (0, -1), (0, 1)]):
        if sx:
            c = np.array([cx + sx * (width / 2 + fw / 2 - t), cy, wall_h + t / 2])
            half = np.array([fw / 2, length / 2 + fw - t, t / 2])
        else:
            c = np.array([cx, cy + sy * (length / 2 + fw / 2 - t), wall_h + t / 2])
            half = np.array([width / 2 - t, fw / 2, t / 2])
        b.box(f"flange{side}_", c, half, I3, tray_mat)
        surf = _surface(b, f"flange{side}", frame(I3, c + [0, 0, t / 2]), (half[0], half[1]), "horizontal")
        b.row(surf, tray_mat, "hex_screw", rim_size, along=1 if sx else 0, pitch=pitch, margin=0.03)
    # screws on the outer side walls (vertical surfaces), on bolted brackets
    for name, normal, pos_y in (("side_near", np.array([-1.0, 0, 0]), 0.0), ("side_left", np.array([0, -1.0, 0]), 0.0),
                                ("side_right", np.array([0, 1.0, 0]), 0.0)):
        if rng.random() < 0.25:
            continue
        x_axis = np.cross([0.0, 0.0, 1.0], normal)
        R = np.column_stack([x_axis, [0.0, 0.0, 1.0], normal])
        if normal[0] != 0:
            base = np.array([cx - width / 2, cy + pos_y, 0.0])
            span = length / 2 - 0.06
        else:
            base = np.array([cx, cy + normal[1] * length / 2, 0.0])
            span = width / 2 - 0.06
        bracket_w = float(rng.uniform(0.10, min(0.3, 2 * span)))
        bracket_h = float(rng.uniform(0.035, 0.06))
        offset = float(rng.uniform(-span + bracket_w / 2, span - bracket_w / 2))
        zc = float(rng.uniform(bracket_h / 2 + 0.01, wall_h - bracket_h / 2 - 0.01))
        centre = base + x_axis * offset + np.array([0, 0, zc]) + normal * 0.003
        b.box(f"{name}_bracket", centre, np.array([bracket_w / 2, bracket_h / 2, 0.003]), R, "steel_dark")
        surf = _surface(b, name, frame(R, centre + normal * 0.003), (bracket_w / 2, bracket_h / 2), "vertical")
        b.row(surf, "steel_dark", "hex_screw", str(rng.choice(["M6", "M8", "M10"])), along=0,
              pitch=float(rng.uniform(0.05, 0.08)), margin=0.02)
    # modules in a grid, at varied heights
    ny = int(rng.integers(2, 5))
    nx = int(rng.integers(1, 3))
    gap = 0.012
    inner_l, inner_w = length - 2 * t - 2 * gap, width - 2 * t - 2 * gap
    mod_l = (inner_l - (ny - 1) * gap) / ny
    mod_w = (inner_w - (nx - 1) * gap) / nx
    module_mat = str(rng.choice(["black_plastic", "paint_grey", "aluminium", "paint_blue"]))
    terminals: list[list[tuple[FloatArray, float]]] = []
    tops: list[tuple[Surface, str]] = []
    for ix in range(nx):
        row_terms: list[tuple[FloatArray, float]] = []
        for iy in range(ny):
            mx = cx - inner_w / 2 + mod_w / 2 + ix * (mod_w + gap)
            my = cy - inner_l / 2 + mod_l / 2 + iy * (mod_l + gap)
            top_z = float(rng.uniform(0.05, wall_h - 0.015))
            b.box(f"module{ix}_{iy}_", np.array([mx, my, (top_z + t) / 2]),
                  np.array([mod_w / 2, mod_l / 2, (top_z - t) / 2]), I3, module_mat)
            cover_mat = module_mat if rng.random() < 0.6 else str(rng.choice(["black_plastic", "aluminium"]))
            cover_t = 0.004
            b.box(f"module{ix}_{iy}_cover", np.array([mx, my, top_z + cover_t / 2]),
                  np.array([mod_w / 2 - 0.004, mod_l / 2 - 0.004, cover_t / 2]), I3, cover_mat)
            top = _surface(b, f"module{ix}_{iy}", frame(I3, np.array([mx, my, top_z + cover_t])),
                           (mod_w / 2 - 0.004, mod_l / 2 - 0.004), "horizontal")
            tops.append((top, cover_mat))
            # grid of cover screws near the corners
            size = str(rng.choice(["M5", "M6"]))
            finish = b.finish_for(cover_mat)
            ex, ey = mod_w / 2 - 0.02, mod_l / 2 - 0.02
            pattern = [(-ex, -ey), (ex, -ey), (-ex, ey), (ex, ey)]
            if rng.random() < 0.5:
                pattern += [(0.0, -ey), (0.0, ey)]
            for xy in pattern:
                b.fastener(top, xy, "hex_screw", size, finish, washer=rng.random() < 0.7)
            # terminal pads with studs near the module's +-y ends
            term_z = top_z + cover_t
            for sgn in (-1, 1):
                row_terms.append((np.array([mx + float(rng.uniform(-0.3, 0.3)) * mod_w / 2,
                                            my + sgn * (mod_l / 2 - 0.045), term_z]), term_z))
            # labels
            if rng.random() < 0.8:
                kind = str(rng.choice(["warning", "barcode", "plate"]))
                b.label(kind, top.T_base_surface, (float(rng.uniform(-0.3, 0.3)) * mod_w / 2, 0.0),
                        float(rng.uniform(0.05, 0.09)), yaw=float(rng.choice([0.0, math.pi / 2, math.pi])))
        terminals.append(row_terms)
    # busbars between neighbouring modules (pairs of nuts on studs); tilted when heights differ
    nut_size = str(rng.choice(["M6", "M8"]))
    for row_terms in terminals:
        for i in range(1, len(row_terms) - 1, 2):
            p0, _ = row_terms[i]
            p1, _ = row_terms[i + 1]
            d = p1 - p0
            horiz = float(np.linalg.norm(d[:2]))
            tilt = math.atan2(d[2], horiz)
            if abs(tilt) > math.radians(60):
                continue
            y_axis = np.array([d[0], d[1], 0.0]) / max(horiz, 1e-9)
            y_axis = (d / np.linalg.norm(d))
            x_axis = np.cross(y_axis, [0.0, 0.0, 1.0])
            x_axis /= np.linalg.norm(x_axis)
            z_axis = np.cross(x_axis, y_axis)
            R = np.column_stack([x_axis, y_axis, z_axis])
            bar_t = 0.003
            ln = float(np.linalg.norm(d)) / 2 + 0.022
            centre = (p0 + p1) / 2 + z_axis * (bar_t / 2 + 0.008)
            # standoffs under the bar ends
            for pe in (p0, p1):
                b.cylinder("standoff", pe, pe + np.array([0, 0, 0.008 + 0.001]), 0.011, "black_plastic")
            bar = b.box("busbar", centre, np.array([0.016, ln, bar_t / 2]), R, "copper")
            surf = _surface(b, f"busbar_{len(b.scene.surfaces)}", frame(R, centre + z_axis * bar_t / 2),
                            (0.016, ln), "tilted" if abs(tilt) > math.radians(4) else "horizontal")
            b.scene.removable_parts[surf.name] = (bar,)
            ends = float(np.linalg.norm(d)) / 2
            for yy in (-ends, ends):
                b.fastener(surf, (0.0, yy), "hex_nut", nut_size, b.finish_for("copper"), washer=rng.random() < 0.5)
    # a tilted bracket (BMS box lid) resting across one module, 5-60 deg
    top, mat = tops[int(rng.integers(len(tops)))]
    ang = math.radians(float(rng.uniform(5, 60)))
    Tt = top.T_base_surface
    tilt_sign = float(rng.choice([-1.0, 1.0]))
    R = rot_x(tilt_sign * ang)
    plate_half = np.array([min(0.06, top.half_extent_m[0] - 0.01), 0.04, 0.003])
    # lift the plate so its low edge rests on the module top
    lift = plate_half[1] * math.sin(ang) + plate_half[2] * math.cos(ang) + 0.002
    centre = Tt[:3, 3] + np.array([0.0, 0.0, lift + 0.03])
    b.box("bracket_support", Tt[:3, 3] + np.array([0, 0, (lift + 0.03) / 2]),
          np.array([plate_half[0] * 0.8, 0.012, (lift + 0.03) / 2]), I3, "steel_dark")
    bracket_mat = str(rng.choice(["steel_dark", "aluminium", "orange_hv"]))
    plate = b.box("tilted_bracket", centre, plate_half, R, bracket_mat)
    surf = _surface(b, "tilted_bracket", frame(R, centre + R[:, 2] * plate_half[2]),
                    (plate_half[0], plate_half[1]), "tilted")
    b.scene.removable_parts[surf.name] = (plate,)
    b.row(surf, bracket_mat, "hex_screw", str(rng.choice(["M5", "M6", "M8"])), along=0,
          pitch=float(rng.uniform(0.035, 0.05)), margin=0.015, offset=float(rng.uniform(-0.015, 0.015)))
    # an orange HV cover on another module
    if rng.random() < 0.7 and len(tops) > 1:
        top, _ = tops[int(rng.integers(len(tops)))]
        hx, hy = top.half_extent_m[0] * 0.5, top.half_extent_m[1] * 0.35
        hz = float(rng.uniform(0.01, 0.025))
        c = top.T_base_surface[:3, 3] + np.array([0.0, 0.0, hz])
        cover = b.box("hv_cover", c, np.array([hx, hy, hz]), I3, "orange_hv")
        surf = _surface(b, "hv_cover", frame(I3, c + [0, 0, hz]), (hx, hy), "horizontal")
        finish = b.finish_for("orange_hv")
        for xy in ((-hx + 0.012, -hy + 0.012), (hx - 0.012, hy - 0.012), (-hx + 0.012, hy - 0.012),
                   (hx - 0.012, -hy + 0.012)):
            b.fastener(surf, xy, "hex_screw", "M5", finish, washer=False)
        cover_geoms: tuple[str, ...] = (cover,)
        if rng.random() < 0.7:
            cover_geoms += (b.label("warning", surf.T_base_surface, (0.0, 0.0), min(0.07, 1.4 * hx)),)
        b.scene.removable_parts[surf.name] = cover_geoms
    # cables draped over the modules
    top_heights = [s.T_base_surface[2, 3] for s, _ in tops]
    for _ in range(int(rng.integers(1, 4))):
        radius = float(rng.choice([0.004, 0.006, 0.011]))
        mat = "cable_orange" if radius > 0.008 or rng.random() < 0.3 else "cable_black"
        x0 = cx + float(rng.uniform(-width / 2 + 0.05, width / 2 - 0.05))
        pts = []
        for j in range(7):
            yy = cy - length / 2 + 0.03 + j * (length - 0.06) / 6
            xx = x0 + 0.02 * math.sin(j * 1.3 + float(rng.uniform(0, 6)))
            pts.append(np.array([xx, yy, 0.0]))
        for j, p in enumerate(pts):
            p[2] = max(top_heights) + radius + 0.012 + 0.005 * math.sin(j)
        for p0, p1 in zip(pts[:-1], pts[1:], strict=True):
            b.cylinder("cable", p0, p1, radius, mat, kind="capsule")
    # foam pads on the tray floor in the gaps near the walls
    for _ in range(int(rng.integers(1, 3))):
        fx = cx + float(rng.choice([-1, 1])) * (width / 2 - t - gap / 2)
        fy = cy + float(rng.uniform(-length / 3, length / 3))
        b.box("foam", np.array([fx, fy, 0.02 + t]), np.array([gap / 2 * 0.9, 0.05, 0.02]), I3,
              str(rng.choice(["foam", "foam_pink"])))
    return b.scene
