"""The ``activescrew`` ROS 2 node: RealSense colour + aligned depth in, screw poses out (camera frame)."""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Any

from activescrew.ros.convert import (
    ConversionError,
    camera_info_to_intrinsics,
    has_distortion,
    image_to_depth_m,
    image_to_rgb,
    rgb_to_image,
)
from activescrew.ros.pairing import FramePair, FramePairer
from activescrew.ros.pipeline import (
    CLASS_COLOURS_RGB,
    BoxRefiner,
    FrameResult,
    LocaliseConfig,
    ScrewDetector,
    annotate,
    axis_rotation,
    locate_screws,
    quaternion_xyzw,
)

NODE_NAME = "activescrew"
# realsense2_camera's default topics (camera namespace "camera", camera name "camera")
DEFAULT_COLOUR_TOPIC = "/camera/camera/color/image_raw"
DEFAULT_DEPTH_TOPIC = "/camera/camera/aligned_depth_to_color/image_raw"
DEFAULT_CAMERA_INFO_TOPIC = "/camera/camera/color/camera_info"

# name -> (default, description); declared as ROS parameters, overridable with --params or ros2 param set
PARAMETERS: dict[str, tuple[Any, str]] = {
    "color_topic": (DEFAULT_COLOUR_TOPIC, "colour image (rgb8 or bgr8)"),
    "depth_topic": (DEFAULT_DEPTH_TOPIC, "depth aligned to colour (16UC1 in depth_scale_m units, or 32FC1 m)"),
    "camera_info_topic": (DEFAULT_CAMERA_INFO_TOPIC, "camera_info of the colour stream"),
    "continuous": (False, "detect on every new colour/depth pair (else only on ~/detect)"),
    "slop_s": (0.025, "largest colour/depth stamp difference paired as one frame, s"),
    "max_pair_age_s": (1.0, "a pair older than this (node clock) is stale and not used, s; 0 disables"),
    "depth_scale_m": (0.001, "metres per 16UC1 depth unit (RealSense: 0.001)"),
    "margin_px": (10, "crop margin around each box for the background plane, px"),
    "min_background_points": (60, "fewer valid background points and a box is not localised"),
    "ransac_threshold_m": (0.001, "RANSAC inlier distance of the background plane, m"),
    "marker_length_m": (0.03, "length of the axis arrows in ~/markers, m"),
}


# numeric parameters: name -> (lowest allowed, whether the lowest is allowed itself, unit)
_PARAMETER_RANGES: dict[str, tuple[float, bool, str]] = {
    "slop_s": (0.0, True, "s"),
    "max_pair_age_s": (0.0, True, "s (0 disables the check)"),
    "depth_scale_m": (0.0, False, "m per unit"),
    "margin_px": (0.0, True, "px"),
    "min_background_points": (3.0, True, "points (a plane needs 3)"),
    "ransac_threshold_m": (0.0, False, "m"),
    "marker_length_m": (0.0, False, "m"),
}


def parameter_problem(name: str, value: Any) -> str | None:
    """Why ``value`` is not a usable value of the node parameter ``name``; None when it is."""
    if name not in _PARAMETER_RANGES:
        return None
    low, inclusive, unit = _PARAMETER_RANGES[name]
    try:
        v = float(value)
    except (TypeError, ValueError):
        return f"parameter {name} = {value!r}: not a number"
    ok = math.isfinite(v) and (v >= low if inclusive else v > low)
    if not ok:
        return f"parameter {name} = {value!r}: must be {'>=' if inclusive else '>'} {low:g} {unit}"
    return None


def ros_environment_defaults() -> None:
    """Environment the PyPI ROS 2 wheels need, set unless the user chose otherwise.

    The wheels' own ``ros_wheels_bootstrapper`` sets LD_LIBRARY_PATH by re-executing Python at start-up;
    Fast DDS is the one RMW the ``ros`` extra installs.
    """
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")


class _Rejected(ConversionError):
    """A frame refused for a reason whose text varies (e.g. its age); ``key`` groups the repeats."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(reason)
        self.key = key


@dataclass
class _Latest:
    pair: FramePair[Any] | None = None
    camera_info: Any = None


def _stamp_s(header: Any) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def make_node(
    detector: ScrewDetector,
    parameter_overrides: dict[str, Any] | None = None,
    box_refiner: BoxRefiner | None = None,
    **node_kwargs: Any,
) -> Any:
    """Create the node (rclpy must be initialised). ``parameter_overrides`` set parameters before start;
    ``box_refiner`` tightens the detector's boxes before localisation."""
    import rclpy.node
    from geometry_msgs.msg import Point, Pose, PoseArray, Quaternion
    from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import ColorRGBA, String
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import Marker, MarkerArray

    class ScrewNode(rclpy.node.Node):  # type: ignore[misc]
        """Subscribes to colour, aligned depth and camera_info; publishes screws on demand or continuously."""

        def __init__(self) -> None:
            overrides = [Parameter(k, value=v) for k, v in (parameter_overrides or {}).items()]
            super().__init__(NODE_NAME, parameter_overrides=overrides, **node_kwargs)
            # checks the overrides as they are declared and every later change (ros2 param set)
            self.add_on_set_parameters_callback(self._check_parameters)
            for name, (default, description) in PARAMETERS.items():
                self.declare_parameter(name, default, ParameterDescriptor(description=description))
            self.detector = detector
            self.box_refiner = box_refiner
            self.reported: list[str] = []  # every distinct problem, in the order first logged
            self._reported_keys: set[str] = set()
            self._latest = _Latest()
            self._pairer: FramePairer[Any] = FramePairer(slop_s=float(self._param("slop_s")))
            self._warned_distortion = False
            colour_topic = str(self._param("color_topic"))
            depth_topic = str(self._param("depth_topic"))
            info_topic = str(self._param("camera_info_topic"))
            self._info_topic = info_topic
            # best effort accepts both the driver's reliable and its sensor-data QoS
            self.create_subscription(Image, colour_topic, self._on_colour, qos_profile_sensor_data)
            self.create_subscription(Image, depth_topic, self._on_depth, qos_profile_sensor_data)
            self.create_subscription(CameraInfo, info_topic, self._on_info, qos_profile_sensor_data)
            self.pub_screws = self.create_publisher(PoseArray, "~/screws", 10)
            self.pub_detections = self.create_publisher(String, "~/detections", 10)
            self.pub_markers = self.create_publisher(MarkerArray, "~/markers", 10)
            self.pub_annotated = self.create_publisher(Image, "~/annotated", 2)
            self.create_service(Trigger, "~/detect", self._on_detect)
            self.get_logger().info(
                f"listening on {colour_topic}, {depth_topic}, {info_topic}; "
                f"continuous={bool(self._param('continuous'))}"
            )

        def _check_parameters(self, parameters: list[Any]) -> Any:
            for p in parameters:
                reason = parameter_problem(p.name, p.value)
                if reason is not None:
                    return SetParametersResult(successful=False, reason=reason)
            return SetParametersResult(successful=True)

        def _param(self, name: str) -> Any:
            return self.get_parameter(name).value

        def problem(self, reason: str, key: str | None = None) -> str:
            """Log a problem the first time its ``key`` (default: the text) occurs, later ones at debug."""
            key = reason if key is None else key
            if key not in self._reported_keys:
                self._reported_keys.add(key)
                self.reported.append(reason)
                self.get_logger().warning(reason)
            else:
                self.get_logger().debug(reason)
            return reason

        # --- inputs ------------------------------------------------------------------------
        def _on_info(self, msg: Any) -> None:
            self._latest.camera_info = msg

        def _on_colour(self, msg: Any) -> None:
            self._pairer.slop_s = float(self._param("slop_s"))
            self._on_pair(self._pairer.add_colour(_stamp_s(msg.header), msg))

        def _on_depth(self, msg: Any) -> None:
            self._pairer.slop_s = float(self._param("slop_s"))
            self._on_pair(self._pairer.add_depth(_stamp_s(msg.header), msg))

        def _on_pair(self, pair: FramePair[Any] | None) -> None:
            if pair is None:
                return
            self._latest.pair = pair
            if bool(self._param("continuous")):
                self.process(pair)

        def _on_detect(self, request: Any, response: Any) -> Any:
            pair = self._latest.pair
            if pair is None:
                response.success = False
                response.message = self.problem(
                    f"no colour/depth pair received yet on {self._param('color_topic')} and "
                    f"{self._param('depth_topic')} (stamps within slop_s={self._param('slop_s')} s)"
                )
                return response
            ok, message = self.process(pair)
            response.success, response.message = ok, message
            return response

        # --- one frame ---------------------------------------------------------------------
        def process(self, pair: FramePair[Any]) -> tuple[bool, str]:
            """Convert, check, detect, localise and publish one pair; (False, reason) when it was unusable."""
            try:
                rgb, depth, intrinsics = self._inputs(pair)
            except _Rejected as exc:
                return False, self.problem(str(exc), exc.key)
            except ConversionError as exc:
                return False, self.problem(str(exc))
            t0 = time.perf_counter()
            cfg = LocaliseConfig(
                margin_px=int(self._param("margin_px")),
                min_background_points=int(self._param("min_background_points")),
                ransac_threshold_m=float(self._param("ransac_threshold_m")),
            )
            try:
                result = locate_screws(rgb, depth, intrinsics, self.detector, cfg, self.box_refiner)
            except Exception as exc:  # a detector failure must not take the node down
                return False, self.problem(f"detection failed: {type(exc).__name__}: {exc}", "detector")
            self._publish(pair.colour.header, rgb, result)
            return True, (
                f"{len(result.screws)} screws localised, {len(result.not_localised)} boxes not localised "
                f"({1000 * (time.perf_counter() - t0):.0f} ms)"
            )

        def _inputs(self, pair: FramePair[Any]) -> tuple[Any, Any, Any]:
            info = self._latest.camera_info
            if info is None:
                raise ConversionError(f"no camera_info received on {self._info_topic}; frame not used")
            max_age = float(self._param("max_pair_age_s"))
            now_s = self.get_clock().now().nanoseconds * 1e-9
            if max_age > 0 and now_s - pair.stamp_s > max_age:
                raise _Rejected(
                    "stale",
                    f"stale frame pair: stamp {pair.stamp_s:.3f} s is {now_s - pair.stamp_s:.3f} s old "
                    f"(max_pair_age_s={max_age})"
                )
            rgb = image_to_rgb(pair.colour)
            depth = image_to_depth_m(pair.depth, float(self._param("depth_scale_m")))
            if depth.shape != rgb.shape[:2]:
                raise ConversionError(
                    f"size mismatch: colour is {rgb.shape[1]}x{rgb.shape[0]}, depth is "
                    f"{depth.shape[1]}x{depth.shape[0]}; subscribe to depth aligned to colour"
                )
            colour_frame, depth_frame = str(pair.colour.header.frame_id), str(pair.depth.header.frame_id)
            if colour_frame and depth_frame and colour_frame != depth_frame:
                raise ConversionError(
                    f"frame mismatch: colour is in {colour_frame!r}, depth in {depth_frame!r}; subscribe to "
                    "depth aligned to colour"
                )
            info_frame = str(info.header.frame_id)
            if colour_frame and info_frame and info_frame != colour_frame:
                raise ConversionError(
                    f"frame mismatch: camera_info is for {info_frame!r}, colour is in {colour_frame!r}; "
                    "subscribe to the colour stream's camera_info"
                )
            intrinsics = camera_info_to_intrinsics(info)
            if (intrinsics.height, intrinsics.width) != rgb.shape[:2]:
                raise ConversionError(
                    f"size mismatch: camera_info is {intrinsics.width}x{intrinsics.height}, colour is "
                    f"{rgb.shape[1]}x{rgb.shape[0]}"
                )
            if has_distortion(info) and not self._warned_distortion:
                self._warned_distortion = True
                self.get_logger().warning(
                    f"camera_info has distortion {list(info.d)} ({info.distortion_model}); it is ignored"
                )
            return rgb, depth, intrinsics

        # --- outputs -----------------------------------------------------------------------
        def _publish(self, header: Any, rgb: Any, result: FrameResult) -> None:
            poses = PoseArray(header=header)
            markers = MarkerArray()
            markers.markers.append(Marker(header=header, ns="screws", action=Marker.DELETEALL))
            length = float(self._param("marker_length_m"))
            for i, s in enumerate(result.screws):
                q = quaternion_xyzw(axis_rotation(s.axis_camera))
                p = s.position_camera_m
                poses.poses.append(
                    Pose(
                        position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                        orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
                    )
                )
                r, g, b = (c / 255.0 for c in CLASS_COLOURS_RGB.get(s.class_name, (255, 255, 0)))
                tip = p + length * s.axis_camera
                arrow = Marker(header=header, ns="screws", id=2 * i, type=Marker.ARROW, action=Marker.ADD)
                arrow.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                Point(x=float(tip[0]), y=float(tip[1]), z=float(tip[2]))]
                arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.002, 0.004, 0.005
                arrow.color = ColorRGBA(r=r, g=g, b=b, a=1.0)
                text = Marker(header=header, ns="screws", id=2 * i + 1, type=Marker.TEXT_VIEW_FACING,
                              action=Marker.ADD, text=f"{s.class_name} {s.score:.2f}")
                text.pose.position = Point(x=float(tip[0]), y=float(tip[1]), z=float(tip[2]))
                text.pose.orientation.w = 1.0
                text.scale.z = 0.01
                text.color = ColorRGBA(r=r, g=g, b=b, a=1.0)
                markers.markers.extend([arrow, text])
            doc = result.to_json(str(header.frame_id), _stamp_s(header))
            self.pub_screws.publish(poses)
            self.pub_detections.publish(String(data=json.dumps(doc)))
            self.pub_markers.publish(markers)
            self.pub_annotated.publish(rgb_to_image(annotate(rgb, result), header))

    return ScrewNode()


SPIN_WAKE_S = 0.5  # s: the longest the node waits before it notices Ctrl-C (see spin)


def spin(detector: ScrewDetector, ros_args: list[str] | None = None, box_refiner: BoxRefiner | None = None) -> int:
    """Initialise rclpy with ``ros_args`` (e.g. a params file), run the node until Ctrl-C or SIGTERM.

    Returns the exit status: 0, or 2 for a parameter the node cannot use."""
    ros_environment_defaults()
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    rclpy.init(args=["activescrew", *(ros_args or [])])
    try:
        node = make_node(detector, box_refiner=box_refiner)
    except ParameterException as exc:  # a bad value or type in --params (or --ros-args -p)
        print(f"error: {exc}", file=sys.stderr)
        rclpy.shutdown()
        return 2
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok():
            # A bounded wait: the wake-up rclpy's SIGINT handler sends the executor does not always
            # arrive in time (7 of 114 Ctrl-Cs of tests/test_ros_node.py's CLI test in a loop: the node
            # waited forever; docs/ros.md), so every SPIN_WAKE_S the loop looks again at the interrupt
            # and rclpy.ok().
            try:
                executor.spin_once(timeout_sec=SPIN_WAKE_S)
            except RuntimeError:
                # rclpy wakes the executor before it shuts the context down, so the executor can be
                # building its next wait set when the context goes: rclpy raises RCLError (a
                # RuntimeError) then. Only that case ends the loop quietly.
                if rclpy.ok():
                    raise
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown(timeout_sec=0)
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


__all__ = ["NODE_NAME", "PARAMETERS", "make_node", "parameter_problem", "ros_environment_defaults", "spin"]
