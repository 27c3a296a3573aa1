"""Image / CameraInfo conversion on message objects (no node, no network)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip(
    "sensor_msgs.msg", exc_type=ImportError, reason="the ROS 2 message wheels (the ros extra) are not installed"
)

from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from activescrew.geometry.camera import Intrinsics  # noqa: E402
from activescrew.ros.convert import (  # noqa: E402
    ConversionError,
    camera_info_to_intrinsics,
    depth_to_image,
    has_distortion,
    image_to_depth_m,
    image_to_rgb,
    intrinsics_to_camera_info,
    rgb_to_image,
)


def _image(encoding: str, height: int, width: int, payload: bytes, step: int, bigendian: int = 0) -> Image:
    msg = Image()
    msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian = encoding, height, width, step, bigendian
    msg.data = payload
    return msg


def test_rgb8_is_read_as_is():
    rgb = np.random.default_rng(0).integers(0, 256, (4, 5, 3), dtype=np.uint8)
    out = image_to_rgb(_image("rgb8", 4, 5, rgb.tobytes(), 15))
    assert out.dtype == np.uint8 and out.shape == (4, 5, 3)
    np.testing.assert_array_equal(out, rgb)


def test_bgr8_bytes_become_rgb():
    # one pure-red pixel as the driver's bgr8 sends it: B, G, R
    out = image_to_rgb(_image("bgr8", 1, 1, bytes([0, 0, 255]), 3))
    assert out[0, 0].tolist() == [255, 0, 0]


def test_row_padding_in_step_is_dropped():
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    padded = b"".join(row.tobytes() + b"\xee" * 7 for row in rgb)  # step 16 > 9
    np.testing.assert_array_equal(image_to_rgb(_image("rgb8", 2, 3, padded, 16)), rgb)


def test_16UC1_depth_in_millimetres_becomes_metres():
    mm = np.array([[0, 1, 350], [1000, 65535, 2]], dtype="<u2")
    out = image_to_depth_m(_image("16UC1", 2, 3, mm.tobytes(), 6))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, mm / 1000.0, rtol=1e-6)
    assert out[0, 0] == 0.0  # no measurement stays 0


def test_16UC1_depth_scale_and_big_endian():
    units = np.array([[400, 8000]], dtype=">u2")
    out = image_to_depth_m(_image("16UC1", 1, 2, units.tobytes(), 4, bigendian=1), depth_scale_m=0.000125)
    np.testing.assert_allclose(out, [[0.05, 1.0]], rtol=1e-6)


def test_32FC1_depth_in_metres_with_nan_and_negative_as_zero():
    m = np.array([[0.3, np.nan, -1.0, np.inf]], dtype="<f4")
    out = image_to_depth_m(_image("32FC1", 1, 4, m.tobytes(), 16))
    np.testing.assert_allclose(out, [[0.3, 0.0, 0.0, 0.0]], rtol=1e-6)


@pytest.mark.parametrize(
    ("reader", "encoding"), [(image_to_rgb, "yuv422"), (image_to_rgb, "16UC1"), (image_to_depth_m, "rgb8")]
)
def test_unknown_encoding_is_named(reader, encoding):
    with pytest.raises(ConversionError, match=repr(encoding)):
        reader(_image(encoding, 1, 1, b"\x00" * 4, 4))


def test_short_data_and_small_step_are_refused():
    with pytest.raises(ConversionError, match="data has 5 bytes"):
        image_to_rgb(_image("rgb8", 2, 1, b"\x00" * 5, 3))
    with pytest.raises(ConversionError, match="step 2"):
        image_to_depth_m(_image("16UC1", 1, 2, b"\x00" * 4, 2))


def test_rgb_and_depth_round_trip_through_messages():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    for encoding in ("rgb8", "bgr8"):
        msg = rgb_to_image(rgb, encoding=encoding)
        assert msg.encoding == encoding and msg.step == 24
        np.testing.assert_array_equal(image_to_rgb(msg), rgb)
    depth = rng.uniform(0.2, 1.5, (6, 8)).astype(np.float32)
    depth[0, 0] = 0.0
    np.testing.assert_allclose(image_to_depth_m(depth_to_image(depth, encoding="32FC1")), depth, rtol=1e-7)
    mm = image_to_depth_m(depth_to_image(depth, encoding="16UC1"))
    assert np.max(np.abs(mm - depth)) <= 0.0005 + 1e-6  # whole millimetres
    assert mm[0, 0] == 0.0


def test_camera_info_k_to_intrinsics_and_back():
    k = Intrinsics.d435(640, 480)
    msg = intrinsics_to_camera_info(k)
    assert isinstance(msg, CameraInfo)
    assert camera_info_to_intrinsics(msg) == k
    assert not has_distortion(msg)
    # K is row-major [fx 0 cx; 0 fy cy; 0 0 1], principal point in pixel-centre coordinates like ours
    msg.k = [600.0, 0.0, 321.5, 0.0, 601.0, 242.25, 0.0, 0.0, 1.0]
    got = camera_info_to_intrinsics(msg)
    assert (got.fx, got.fy, got.cx, got.cy, got.width, got.height) == (600.0, 601.0, 321.5, 242.25, 640, 480)


def test_uncalibrated_camera_info_is_refused():
    msg = CameraInfo()  # all zeros: what an uncalibrated driver publishes
    with pytest.raises(ConversionError, match="width x height"):
        camera_info_to_intrinsics(msg)
    msg.width, msg.height = 640, 480
    with pytest.raises(ConversionError, match="fx"):
        camera_info_to_intrinsics(msg)


def test_distortion_is_detected():
    msg = intrinsics_to_camera_info(Intrinsics.d435())
    msg.d = [0.1, 0.0, 0.0, 0.0, 0.0]
    assert has_distortion(msg)
