"""sensor_msgs Image / CameraInfo <-> our arrays (RGB uint8, depth float32 m, Intrinsics), written once.

The readers take any object with the message's fields (duck-typed), so they run on the messages
rclpy delivers and on plain test objects alike. Encodings are those the realsense2_camera driver
publishes: ``rgb8`` / ``bgr8`` colour, ``16UC1`` depth in depth units (1 mm by default) and ``32FC1``
depth in metres. Every failure raises :class:`ConversionError` naming the field and the value.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from activescrew.geometry.camera import Intrinsics

COLOUR_ENCODINGS = ("rgb8", "bgr8")
DEPTH_ENCODINGS = ("16UC1", "32FC1")


class ConversionError(ValueError):
    """A message cannot be converted; the text names the field and the offending value."""


def _rows(msg: Any, what: str, channels: int, itemsize: int) -> NDArray[np.uint8]:
    """The image payload as a [height, width * channels * itemsize] uint8 view without row padding."""
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise ConversionError(f"{what}: height x width is {height} x {width}, must be positive")
    row_bytes = width * channels * itemsize
    if step < row_bytes:
        raise ConversionError(f"{what}: step {step} < width {width} x {channels * itemsize} bytes per pixel")
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size < step * height:
        raise ConversionError(
            f"{what}: data has {data.size} bytes, step {step} x height {height} needs {step * height}"
        )
    return data[: step * height].reshape(height, step)[:, :row_bytes]


def image_to_rgb(msg: Any) -> NDArray[np.uint8]:
    """A colour Image (``rgb8`` or ``bgr8``) to an H x W x 3 uint8 RGB array (a copy)."""
    encoding = str(msg.encoding)
    if encoding not in COLOUR_ENCODINGS:
        raise ConversionError(f"colour image: encoding {encoding!r} not supported (use one of {COLOUR_ENCODINGS})")
    rows = _rows(msg, "colour image", 3, 1)
    rgb = rows.reshape(int(msg.height), int(msg.width), 3)
    return np.ascontiguousarray(rgb[..., ::-1] if encoding == "bgr8" else rgb)


def image_to_depth_m(msg: Any, depth_scale_m: float = 0.001) -> NDArray[np.float32]:
    """A depth Image to H x W float32 metres, 0 = no measurement (NaN, inf and negatives become 0).

    ``16UC1`` is multiplied by ``depth_scale_m`` (m per unit, the RealSense default 1 mm); ``32FC1`` is
    already in metres (REP 118).
    """
    encoding = str(msg.encoding)
    if encoding not in DEPTH_ENCODINGS:
        raise ConversionError(f"depth image: encoding {encoding!r} not supported (use one of {DEPTH_ENCODINGS})")
    if not np.isfinite(depth_scale_m) or depth_scale_m <= 0:
        raise ConversionError(f"depth image: depth_scale_m must be positive, got {depth_scale_m!r}")
    itemsize = 2 if encoding == "16UC1" else 4
    rows = np.ascontiguousarray(_rows(msg, "depth image", 1, itemsize))
    order = ">" if int(msg.is_bigendian) else "<"
    kind = "u2" if encoding == "16UC1" else "f4"
    values = rows.view(np.dtype(order + kind)).reshape(int(msg.height), int(msg.width))
    if encoding == "16UC1":
        return (values.astype(np.float32) * np.float32(depth_scale_m)).astype(np.float32)
    depth = values.astype(np.float32)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def camera_info_to_intrinsics(msg: Any) -> Intrinsics:
    """CameraInfo to Intrinsics from its K matrix (row-major; pixel-centre convention, like ours).

    Distortion is not modelled (the D435 colour stream reports zero coefficients); see
    :func:`has_distortion`.
    """
    k = np.asarray(msg.k, dtype=float).reshape(-1)
    if k.size != 9:
        raise ConversionError(f"camera_info: k has {k.size} values, expected 9")
    width, height = int(msg.width), int(msg.height)
    if width <= 0 or height <= 0:
        raise ConversionError(f"camera_info: width x height is {width} x {height} (uncalibrated camera?)")
    if int(getattr(msg, "binning_x", 0)) > 1 or int(getattr(msg, "binning_y", 0)) > 1:
        raise ConversionError(f"camera_info: binning {msg.binning_x} x {msg.binning_y} is not supported")
    try:
        return Intrinsics(fx=k[0], fy=k[4], cx=k[2], cy=k[5], width=width, height=height)
    except ValueError as exc:
        raise ConversionError(f"camera_info: k = {k.tolist()}: {exc}") from None


def has_distortion(msg: Any) -> bool:
    """True when the CameraInfo carries non-zero distortion coefficients."""
    d = np.asarray(msg.d, dtype=float).reshape(-1)
    return bool(d.size and np.any(np.abs(d) > 1e-12))


def rgb_to_image(rgb: NDArray[np.uint8], header: Any = None, encoding: str = "rgb8") -> Any:
    """An H x W x 3 uint8 RGB array to a sensor_msgs/Image (``rgb8`` or ``bgr8``)."""
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ConversionError(f"rgb_to_image: expected H x W x 3 uint8, got {a.dtype} {a.shape}")
    if encoding not in COLOUR_ENCODINGS:
        raise ConversionError(f"rgb_to_image: encoding {encoding!r} not supported (use one of {COLOUR_ENCODINGS})")
    return _image_message(a[..., ::-1] if encoding == "bgr8" else a, header, encoding)


def _image_message(pixels: NDArray[Any], header: Any, encoding: str) -> Any:
    """A little-endian sensor_msgs/Image of an H x W (x C) array already in the encoding's type."""
    from sensor_msgs.msg import Image

    values = np.ascontiguousarray(pixels)
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(values.shape[0]), int(values.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(values.shape[1]) * int(np.prod(values.shape[2:], dtype=int)) * values.itemsize
    msg.data = values.tobytes()
    return msg


def depth_to_image(
    depth_m: NDArray[np.floating], header: Any = None, encoding: str = "16UC1", depth_scale_m: float = 0.001
) -> Any:
    """An H x W depth array in metres to a sensor_msgs/Image (``16UC1`` in depth units or ``32FC1`` in m)."""
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise ConversionError(f"depth_to_image: expected H x W, got {d.shape}")
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    if encoding == "16UC1":
        units = np.round(d / depth_scale_m)
        if units.max(initial=0) > np.iinfo(np.uint16).max:
            raise ConversionError(f"depth_to_image: {d.max():.3f} m does not fit 16 bits of {depth_scale_m} m")
        values: NDArray[Any] = units.astype("<u2")
    elif encoding == "32FC1":
        values = d.astype("<f4")
    else:
        raise ConversionError(f"depth_to_image: encoding {encoding!r} not supported (use one of {DEPTH_ENCODINGS})")
    return _image_message(values, header, encoding)


def intrinsics_to_camera_info(intrinsics: Intrinsics, header: Any = None) -> Any:
    """Intrinsics to a sensor_msgs/CameraInfo (plumb_bob, zero distortion, identity R, P = [K | 0])."""
    from sensor_msgs.msg import CameraInfo

    msg = CameraInfo()
    if header is not None:
        msg.header = header
    msg.width, msg.height = int(intrinsics.width), int(intrinsics.height)
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    k = intrinsics.matrix
    msg.k = k.reshape(-1).tolist()
    msg.r = np.eye(3).reshape(-1).tolist()
    msg.p = np.hstack([k, np.zeros((3, 1))]).reshape(-1).tolist()
    return msg
