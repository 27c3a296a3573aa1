"""Drive the ``activescrew`` ROS 2 node with simulated frames; run only inside a loopback-only netns.

Started by tests/test_ros_node.py as ``unshare -n sh -c 'ip link set lo up && exec python THIS OUT_DIR'``.
A client node in this process publishes a simulated RGB-D frame and its camera_info on the
realsense2_camera default topics, calls ``/activescrew/detect`` and records what the node published,
for the good frames and for bad inputs. The detector is a detector double: the simulator's
ground-truth boxes (``SimTruthDetector``). Writes OUT_DIR/result.json and OUT_DIR/frame.npz.
"""

from __future__ import annotations

import json
import os
import random
import re
import socket
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _only_loopback() -> list[str]:
    """The network interfaces other than lo (empty inside the test namespace)."""
    # if_nameindex asks the kernel about this process's namespace (/sys/class/net shows the mounter's)
    return sorted(name for _, name in socket.if_nameindex() if name != "lo")


def _isolate(out_dir: Path) -> bool:
    """Refuse outside a loopback-only namespace; else set up an isolated DDS environment in out_dir."""
    others = _only_loopback()
    if others:
        print(f"refusing to start ROS 2 outside a loopback-only namespace: interfaces {others}", file=sys.stderr)
        return False
    out_dir.mkdir(parents=True, exist_ok=True)
    # isolate DDS further: own domain, UDP only (no shared-memory segments in /dev/shm, which every
    # namespace shares); the subnet range, since LOCALHOST makes rmw_fastrtps add shared memory to UDP
    # whatever FASTDDS_BUILTIN_TRANSPORTS says, and here the only subnet is loopback
    # a domain no earlier process left shared-memory segments for (a killed participant leaves its own)
    free = [d for d in range(1, 101) if not _domain_shm_segments(d)]
    os.environ["ROS_DOMAIN_ID"] = str(random.Random().choice(free or list(range(1, 101))))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    os.environ["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"
    os.environ["ROS_LOG_DIR"] = str(out_dir / "ros_log")
    return True


class NoBoxes:
    """A detector that finds nothing: for tests of the node's plumbing."""

    boxes_xyxy = np.zeros((0, 4))
    scores = np.zeros(0)
    labels = np.zeros(0, int)
    class_names: list[str] = []

    def detect(self, rgb: Any) -> NoBoxes:
        return self


def _domain_shm_segments(domain: int | None = None) -> list[str]:
    """Fast DDS shared-memory port segments in /dev/shm whose port lies in ``domain``'s range (default: ours)."""
    domain = int(os.environ["ROS_DOMAIN_ID"]) if domain is None else domain
    first = 7400 + 250 * domain  # the RTPS port base and domain gain
    ports = (re.fullmatch(r"fastdds_port(\d+)", name) for name in os.listdir("/dev/shm"))
    return sorted(m.group(0) for m in ports if m and first <= int(m.group(1)) < first + 250)


def main(out_dir: Path) -> int:
    if not _isolate(out_dir):
        return 3
    os.environ.setdefault("MUJOCO_GL", "egl")

    from activescrew.active.truth import SimTruthDetector
    from activescrew.geometry.transforms import invert, look_along, rotate_vectors, transform_points
    from activescrew.ros.node import (
        DEFAULT_CAMERA_INFO_TOPIC,
        DEFAULT_COLOUR_TOPIC,
        DEFAULT_DEPTH_TOPIC,
        make_node,
        ros_environment_defaults,
    )
    from activescrew.sim import SimCell

    ros_environment_defaults()
    cell = SimCell(0)
    target = 0
    spec = cell.spec(target)
    cell.teleport_camera(look_along(spec.axis_base, spec.position_base_m, 0.35))
    # noiseless: this checks the node's plumbing; the localisation's accuracy under sensor noise is the
    # subject of the active-loop tests
    frame = cell.capture(noiseless=True)
    T_camera_base = invert(frame.T_base_camera)
    truth = [
        {
            "screw_id": s.screw_id,
            "class": s.class_name,
            "box_xyxy": list(s.box_xyxy),
            "visible_fraction": s.visible_fraction,
            "position_camera_m": transform_points(T_camera_base, s.position_base_m).tolist(),
            "axis_camera": rotate_vectors(T_camera_base, s.axis_base).tolist(),
        }
        for s in cell.ground_truth()
        if s.box_xyxy is not None
    ]
    k = frame.intrinsics
    np.savez_compressed(
        out_dir / "frame.npz", rgb=frame.rgb, depth_m=frame.depth_m, T_base_camera=frame.T_base_camera,
        intrinsics=np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height]),
    )

    import rclpy
    from rcl_interfaces.msg import Log
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import Header, String
    from std_srvs.srv import Trigger

    from activescrew.ros.convert import depth_to_image, intrinsics_to_camera_info, rgb_to_image

    rclpy.init()
    node = make_node(SimTruthDetector(cell, min_visible_fraction=0.3))
    client = rclpy.create_node("activescrew_test_client")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(client)

    pub_colour = client.create_publisher(Image, DEFAULT_COLOUR_TOPIC, 5)
    pub_depth = client.create_publisher(Image, DEFAULT_DEPTH_TOPIC, 5)
    pub_info = client.create_publisher(CameraInfo, DEFAULT_CAMERA_INFO_TOPIC, 5)
    received: dict[str, list[Any]] = {"screws": [], "detections": [], "markers": [], "annotated": []}
    from geometry_msgs.msg import PoseArray
    from visualization_msgs.msg import MarkerArray

    for name, kind in (("screws", PoseArray), ("detections", String), ("markers", MarkerArray),
                       ("annotated", Image)):
        client.create_subscription(kind, f"/activescrew/{name}", lambda m, n=name: received[n].append(m), 10)
    rosout: list[dict[str, Any]] = []
    client.create_subscription(
        Log, "/rosout", lambda m: rosout.append({"name": m.name, "level": int(m.level), "msg": m.msg}), 100
    )
    detect = client.create_client(Trigger, "/activescrew/detect")

    def spin_until(condition: Any, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
            if condition():
                return True
        return False

    def header(age_s: float = 0.0) -> Any:
        stamp = (node.get_clock().now() - Duration(seconds=age_s)).to_msg()
        return Header(stamp=stamp, frame_id="camera_color_optical_frame")

    def send(colour: str = "rgb8", depth: str = "16UC1", info: bool = True, age_s: float = 0.0,
             depth_scale: int = 1) -> None:
        h = header(age_s)
        if info:
            pub_info.publish(intrinsics_to_camera_info(frame.intrinsics, h))
        if colour in ("rgb8", "bgr8"):
            colour_msg = rgb_to_image(frame.rgb, h, colour)
        else:  # an encoding the node does not read, same bytes
            colour_msg = rgb_to_image(frame.rgb, h)
            colour_msg.encoding = colour
        d = frame.depth_m[::depth_scale, ::depth_scale]
        depth_msg = depth_to_image(d, h, depth if depth in ("16UC1", "32FC1") else "16UC1")
        depth_msg.encoding = depth
        pub_colour.publish(colour_msg)
        pub_depth.publish(depth_msg)
        stamp_s = h.stamp.sec + 1e-9 * h.stamp.nanosec
        spin_until(lambda: node._latest.pair is not None and abs(node._latest.pair.stamp_s - stamp_s) < 1e-6, 5.0)
        if info:
            spin_until(lambda: node._latest.camera_info is not None, 2.0)

    def call_detect() -> dict[str, Any]:
        assert detect.wait_for_service(timeout_sec=5.0), "/activescrew/detect not offered"
        future = detect.call_async(Trigger.Request())
        spin_until(future.done, 30.0)
        response = future.result()
        return {"success": bool(response.success), "message": str(response.message)}

    def outputs(since: dict[str, int], wait_for: str | None = None) -> dict[str, Any]:
        if wait_for is not None:
            spin_until(lambda: len(received[wait_for]) > since[wait_for], 10.0)
        spin_until(lambda: False, 0.3)  # let the other topics arrive too
        new = {k: v[since[k]:] for k, v in received.items()}
        doc: dict[str, Any] = {"counts": {k: len(v) for k, v in new.items()}}
        if new["screws"]:
            pa = new["screws"][-1]
            doc["frame_id"] = pa.header.frame_id
            doc["poses"] = [[p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y,
                             p.orientation.z, p.orientation.w] for p in pa.poses]
        if new["detections"]:
            doc["detections"] = new["detections"][-1].data
        if new["markers"]:
            doc["markers"] = [{"type": m.type, "action": m.action, "frame_id": m.header.frame_id}
                              for m in new["markers"][-1].markers]
        if new["annotated"]:
            im = new["annotated"][-1]
            doc["annotated"] = {"encoding": im.encoding, "width": im.width, "height": im.height,
                                "step": im.step, "frame_id": im.header.frame_id,
                                "changed_pixels": int(np.any(
                                    np.frombuffer(im.data, np.uint8).reshape(im.height, im.width, 3) != frame.rgb,
                                    axis=2).sum())}
        return doc

    def scenario(name: str, **send_kwargs: Any) -> dict[str, Any]:
        before = {k: len(v) for k, v in received.items()}
        send(**send_kwargs)
        response = call_detect()
        return {"name": name, "response": response, **outputs(before, "screws" if response["success"] else None)}

    results: dict[str, Any] = {}
    t0 = time.perf_counter()
    results["missing_info"] = scenario("missing_info", info=False)
    results["rgb8_16UC1"] = scenario("rgb8_16UC1")
    results["bgr8_32FC1"] = scenario("bgr8_32FC1", colour="bgr8", depth="32FC1")
    results["unknown_encoding"] = scenario("unknown_encoding", colour="yuv422")
    results["unknown_encoding_again"] = scenario("unknown_encoding_again", colour="yuv422")
    results["unknown_depth_encoding"] = scenario("unknown_depth_encoding", depth="16SC1")
    results["size_mismatch"] = scenario("size_mismatch", depth_scale=2)
    results["stale"] = scenario("stale", age_s=10.0)
    results["stale_again"] = scenario("stale_again", age_s=20.0)
    results["recovered"] = scenario("recovered")
    # streaming: no service call, one output per pair
    node.set_parameters([Parameter("continuous", value=True)])
    before = {k: len(v) for k, v in received.items()}
    send()
    results["continuous"] = {"name": "continuous", **outputs(before, "screws")}
    elapsed = time.perf_counter() - t0
    spin_until(lambda: False, 0.3)  # the last warnings reach /rosout

    doc = {
        "target_screw_id": target,
        "truth": truth,
        "scenarios": results,
        "rosout": [r for r in rosout if r["name"] == node.get_name()],
        "reported": list(node.reported),
        "shm_segments": _domain_shm_segments(),  # taken while both nodes still run
        "elapsed_s": elapsed,
        "environment": {k: os.environ.get(k) for k in ("RMW_IMPLEMENTATION", "ROS_DOMAIN_ID",
                                                       "FASTDDS_BUILTIN_TRANSPORTS", "LD_LIBRARY_PATH")},
    }
    (out_dir / "result.json").write_text(json.dumps(doc, indent=1))
    executor.shutdown()
    client.destroy_node()
    node.destroy_node()
    rclpy.shutdown()
    cell.close()
    return 0


def main_cli(out_dir: Path, weights: str) -> int:
    """Start ``activescrew ros --weights W --params FILE`` as its own process and talk to it over DDS."""
    if not _isolate(out_dir):
        return 3
    params = out_dir / "params.yaml"
    params.write_text(
        "activescrew:\n  ros__parameters:\n    color_topic: /test/color\n    depth_topic: /test/depth\n"
        "    camera_info_topic: /test/info\n    max_pair_age_s: 5.0\n"
    )
    import signal
    import subprocess

    proc = subprocess.Popen(
        [sys.executable, "-m", "activescrew.cli", "ros", "--weights", weights, "--params", str(params),
         "--conf-threshold", "0.99"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONFAULTHANDLER": "1"},  # SIGABRT below prints every thread's stack
    )
    doc: dict[str, Any] = {}
    try:
        import rclpy
        from rcl_interfaces.srv import GetParameters
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import Header, String
        from std_srvs.srv import Trigger

        from activescrew.geometry.camera import Intrinsics
        from activescrew.ros.convert import depth_to_image, intrinsics_to_camera_info, rgb_to_image

        rclpy.init()
        client = rclpy.create_node("activescrew_cli_test_client")
        executor = SingleThreadedExecutor()
        executor.add_node(client)

        def wait(future: Any, timeout_s: float) -> Any:
            end = time.monotonic() + timeout_s
            while time.monotonic() < end and not future.done():
                executor.spin_once(timeout_sec=0.05)
            return future.result() if future.done() else None

        detect = client.create_client(Trigger, "/activescrew/detect")
        doc["service_up"] = bool(detect.wait_for_service(timeout_sec=90.0))
        get = client.create_client(GetParameters, "/activescrew/get_parameters")
        get.wait_for_service(timeout_sec=10.0)
        names = ["color_topic", "depth_topic", "camera_info_topic", "continuous", "max_pair_age_s"]
        reply = wait(get.call_async(GetParameters.Request(names=names)), 10.0)
        if reply is not None:
            doc["parameters"] = {
                n: (v.string_value if v.type == 4 else v.bool_value if v.type == 1 else v.double_value)
                for n, v in zip(names, reply.values, strict=True)
            }
        received: list[str] = []
        client.create_subscription(String, "/activescrew/detections", lambda m: received.append(m.data), 10)
        k = Intrinsics.d435(320, 240)
        pubs = [client.create_publisher(kind, topic, 5)
                for kind, topic in ((CameraInfo, "/test/info"), (Image, "/test/color"), (Image, "/test/depth"))]
        rgb = np.full((240, 320, 3), 90, np.uint8)
        depth = np.full((240, 320), 0.4, np.float32)
        for attempt in range(20):  # best-effort subscribers across processes: repeat until a pair arrived
            h = Header(stamp=client.get_clock().now().to_msg(), frame_id="cam")
            pubs[0].publish(intrinsics_to_camera_info(k, h))
            pubs[1].publish(rgb_to_image(rgb, h))
            pubs[2].publish(depth_to_image(depth, h))
            end = time.monotonic() + 0.2
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.02)
            response = wait(detect.call_async(Trigger.Request()), 30.0)
            doc["detect"] = {"success": bool(response.success), "message": str(response.message),
                             "attempts": attempt + 1} if response is not None else None
            if response is not None and response.success:
                break
        end = time.monotonic() + 2.0
        while time.monotonic() < end and not received:
            executor.spin_once(timeout_sec=0.05)
        doc["detections"] = received[-1] if received else None
        client.destroy_node()
        rclpy.shutdown()
    finally:
        proc.send_signal(signal.SIGINT)
        sent = time.monotonic()
        try:
            out, _ = proc.communicate(timeout=20)
            doc["cli_exit_s"] = time.monotonic() - sent
        except subprocess.TimeoutExpired:  # hung on Ctrl-C: record where before killing it
            proc.send_signal(signal.SIGABRT)
            try:
                out, _ = proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, _ = proc.communicate()
        doc["cli_returncode"] = proc.returncode
        doc["cli_output"] = out[-12000:]
        (out_dir / "result.json").write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 2:
        sys.exit(main(Path(sys.argv[1])))
    if len(sys.argv) == 4 and sys.argv[2] == "cli":
        sys.exit(main_cli(Path(sys.argv[1]), sys.argv[3]))
    print("usage: ros_netns_runner.py OUT_DIR [cli WEIGHTS]", file=sys.stderr)
    sys.exit(2)
