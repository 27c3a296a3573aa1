"""Numpy-only geometry: camera model, rigid transforms, plane fitting."""

from activescrew.geometry.camera import (
    Intrinsics,
    box_point_to_pixel,
    deproject,
    depth_to_points,
    pixel_to_box_point,
    project,
    valid_depth_mask,
)
from activescrew.geometry.plane import (
    PlaneFit,
    PlaneFitError,
    fit_plane_inverse_depth,
    fit_plane_ransac,
    fit_plane_tls,
)
from activescrew.geometry.transforms import (
    angle_between,
    compose,
    invert,
    look_along,
    make_transform,
    pose_from_ur,
    pose_to_ur,
    rotate_vectors,
    rotation_from_rotvec,
    rotvec_from_rotation,
    transform_points,
)

__all__ = [
    "Intrinsics",
    "PlaneFit",
    "PlaneFitError",
    "angle_between",
    "box_point_to_pixel",
    "compose",
    "deproject",
    "depth_to_points",
    "fit_plane_inverse_depth",
    "fit_plane_ransac",
    "fit_plane_tls",
    "invert",
    "look_along",
    "make_transform",
    "pixel_to_box_point",
    "pose_from_ur",
    "pose_to_ur",
    "project",
    "rotate_vectors",
    "rotation_from_rotvec",
    "rotvec_from_rotation",
    "transform_points",
    "valid_depth_mask",
]
