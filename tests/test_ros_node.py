"""The ``activescrew`` ROS 2 node end to end, in a network namespace with only loopback.

tests/ros_netns_runner.py runs the node and a client node inside ``unshare -n`` (no packet leaves the
machine) and records what the node published; these tests judge that record. The detector is a
detector double built from the simulator's truth (``SimTruthDetector``), so the boxes are exact and
what is tested is conversion, localisation plumbing, frames and the outputs.
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import REPO, netns_problem

RUNNER = REPO / "tests" / "ros_netns_runner.py"
SCREW_KEYS = {"class", "score", "box_xyxy", "position_camera_m", "axis_camera"}
POSITION_TOL_M = 0.002  # the loop's localisation tolerance
AXIS_TOL_DEG = 2.0


def _in_namespace(argv: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run ``python argv...`` in a fresh loopback-only network namespace (skips when rclpy is missing or
    no namespace can be made)."""
    pytest.importorskip(
        "rclpy", exc_type=ImportError, reason="rclpy is not importable: install the ros extra (pip install -e '.[ros]')"
    )
    problem = netns_problem()
    if problem:
        pytest.skip(problem)
    return subprocess.run(
        ["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', sys.executable, *argv],
        capture_output=True, text=True, timeout=timeout_s, cwd=REPO,
    )


def _run_in_namespace(out: Path, *args: str) -> dict[str, Any]:
    """Run the runner in a fresh loopback-only network namespace (skips when one cannot be made)."""
    proc = _in_namespace([str(RUNNER), str(out), *args], timeout_s=240)
    assert proc.returncode == 0, f"runner failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return dict(json.loads((out / "result.json").read_text()))


@pytest.fixture(scope="module")
def ros_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    if importlib.util.find_spec("mujoco") is None:
        pytest.skip("mujoco (the sim extra) is needed for the simulated frame")
    out = tmp_path_factory.mktemp("ros_node")
    doc = _run_in_namespace(out)
    with np.load(out / "frame.npz") as frame:
        doc["frame"] = {k: frame[k] for k in frame.files}
    return doc


def _rotation_from_quaternion(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _angle_deg(a: Any, b: Any) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))


def _truth_by_box(doc: dict[str, Any]) -> dict[tuple[float, ...], dict[str, Any]]:
    return {tuple(round(v, 2) for v in t["box_xyxy"]): t for t in doc["truth"]}


def test_detect_service_poses_match_sim_truth_with_detector_double(ros_run):
    s = ros_run["scenarios"]["rgb8_16UC1"]
    assert s["response"]["success"], s["response"]["message"]
    assert s["frame_id"] == "camera_color_optical_frame"
    screws = json.loads(s["detections"])["screws"]
    assert len(s["poses"]) == len(screws) >= 3
    truth = _truth_by_box(ros_run)
    target = next(t for t in ros_run["truth"] if t["screw_id"] == ros_run["target_screw_id"])
    matched_target = False
    for pose, screw in zip(s["poses"], screws, strict=True):
        t = truth[tuple(screw["box_xyxy"])]  # the detector double's boxes are the truth boxes
        assert screw["class"] == t["class"]
        position = np.array(pose[:3])
        z_axis = _rotation_from_quaternion(*pose[3:])[:, 2]
        np.testing.assert_allclose(position, screw["position_camera_m"], atol=2e-6)
        assert _angle_deg(z_axis, screw["axis_camera"]) < 0.01
        if t["visible_fraction"] >= 0.9:
            assert _angle_deg(z_axis, t["axis_camera"]) < AXIS_TOL_DEG, t
        if t is target:
            matched_target = True
            assert np.linalg.norm(position - np.array(t["position_camera_m"])) < POSITION_TOL_M
    assert matched_target, "the screw the camera is aligned with was not localised"


def test_pose_orientation_is_a_unit_quaternion_with_z_out_of_the_surface(ros_run):
    for pose in ros_run["scenarios"]["rgb8_16UC1"]["poses"]:
        q = np.array(pose[3:])
        assert abs(np.linalg.norm(q) - 1) < 1e-6
        z_axis = _rotation_from_quaternion(*q)[:, 2]
        # the camera looks at the surface, so the axis out of it points back toward the camera
        assert z_axis @ np.array(pose[:3]) < 0


def test_detections_json_schema(ros_run):
    doc = json.loads(ros_run["scenarios"]["rgb8_16UC1"]["detections"])
    assert set(doc) == {"frame_id", "stamp_s", "screws", "not_localised"}
    assert doc["frame_id"] == "camera_color_optical_frame" and doc["stamp_s"] > 0
    width, height = (int(v) for v in ros_run["frame"]["intrinsics"][4:6])
    for screw in doc["screws"]:
        assert set(screw) == SCREW_KEYS
        assert screw["class"] in ("hex_screw", "hex_nut")
        assert 0.0 <= screw["score"] <= 1.0
        x1, y1, x2, y2 = screw["box_xyxy"]
        assert 0 <= x1 < x2 <= width and 0 <= y1 < y2 <= height
        assert len(screw["position_camera_m"]) == 3 and screw["position_camera_m"][2] > 0.1
        assert abs(np.linalg.norm(screw["axis_camera"]) - 1) < 1e-4


def test_bgr8_and_32FC1_give_the_same_screws_as_rgb8_and_16UC1(ros_run):
    a, b = ros_run["scenarios"]["rgb8_16UC1"], ros_run["scenarios"]["bgr8_32FC1"]
    assert b["response"]["success"], b["response"]["message"]
    sa, sb = json.loads(a["detections"])["screws"], json.loads(b["detections"])["screws"]
    assert [s["box_xyxy"] for s in sa] == [s["box_xyxy"] for s in sb]
    for x, y in zip(sa, sb, strict=True):
        # 16UC1 carries whole millimetres; 32FC1 the float metres
        assert np.linalg.norm(np.subtract(x["position_camera_m"], y["position_camera_m"])) < 0.001
        assert _angle_deg(x["axis_camera"], y["axis_camera"]) < 1.0


def test_markers_and_annotated_image(ros_run):
    s = ros_run["scenarios"]["rgb8_16UC1"]
    n = len(s["poses"])
    markers = s["markers"]
    assert markers[0]["action"] == 3  # DELETEALL clears the previous frame's markers
    assert [m["type"] for m in markers[1:]] == [0, 9] * n  # ARROW + TEXT_VIEW_FACING per screw
    assert {m["frame_id"] for m in markers} == {"camera_color_optical_frame"}
    im = s["annotated"]
    assert (im["encoding"], im["width"], im["height"]) == ("rgb8", 640, 480)
    assert im["frame_id"] == "camera_color_optical_frame"
    assert im["changed_pixels"] > 20 * n  # the boxes are drawn


@pytest.mark.parametrize(
    ("name", "reason"),
    [
        ("missing_info", "no camera_info received"),
        ("unknown_encoding", "encoding 'yuv422' not supported"),
        ("unknown_depth_encoding", "encoding '16SC1' not supported"),
        ("size_mismatch", "colour is 640x480, depth is 320x240"),
        ("stale", "stale frame pair"),
    ],
)
def test_bad_input_is_refused_with_reason_and_nothing_published(ros_run, name, reason):
    s = ros_run["scenarios"][name]
    assert s["response"]["success"] is False
    assert reason in s["response"]["message"]
    assert s["counts"] == {"screws": 0, "detections": 0, "markers": 0, "annotated": 0}
    warnings = [r for r in ros_run["rosout"] if reason in r["msg"]]
    assert len(warnings) == 1 and warnings[0]["level"] == 30  # WARN, once


@pytest.mark.parametrize(("name", "text"), [("unknown_encoding_again", "yuv422"), ("stale_again", "stale frame pair")])
def test_a_repeated_problem_is_logged_once(ros_run, name, text):
    again = ros_run["scenarios"][name]
    assert again["response"]["success"] is False and text in again["response"]["message"]
    assert again["counts"] == {"screws": 0, "detections": 0, "markers": 0, "annotated": 0}
    assert sum(text in r["msg"] for r in ros_run["rosout"]) == 1


def test_node_keeps_working_after_bad_input(ros_run):
    first, later = ros_run["scenarios"]["rgb8_16UC1"], ros_run["scenarios"]["recovered"]
    assert later["response"]["success"], later["response"]["message"]
    np.testing.assert_allclose(later["poses"], first["poses"], atol=1e-9)


def test_continuous_mode_publishes_without_a_service_call(ros_run):
    s = ros_run["scenarios"]["continuous"]
    assert s["counts"]["screws"] == 1 and s["counts"]["detections"] == 1
    assert len(s["poses"]) == len(ros_run["scenarios"]["rgb8_16UC1"]["poses"])


def test_node_output_equals_direct_localisation_of_the_same_frame(ros_run):
    """What crossed DDS as 32FC1 + bgr8 equals fit_screw on the simulator's own arrays."""
    from activescrew.active.localize import fit_screw
    from activescrew.geometry.camera import Intrinsics

    f = ros_run["frame"]
    fx, fy, cx, cy, w, h = f["intrinsics"]
    intrinsics = Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=int(w), height=int(h))
    screws = json.loads(ros_run["scenarios"]["bgr8_32FC1"]["detections"])["screws"]
    for i, screw in enumerate(screws):
        fit = fit_screw(f["rgb"], f["depth_m"], screw["box_xyxy"], intrinsics, seed=i)
        np.testing.assert_allclose(screw["position_camera_m"], fit.top_centre_m, atol=2e-6)
        np.testing.assert_allclose(screw["axis_camera"], fit.plane.normal, atol=2e-6)


def test_dds_makes_no_shared_memory_segments_for_its_domain(ros_run):
    """/dev/shm is shared across network namespaces: the run's DDS talks UDP on loopback only."""
    assert ros_run["shm_segments"] == []


def test_runner_refuses_to_start_outside_a_namespace():
    import socket

    if [name for _, name in socket.if_nameindex() if name != "lo"] == []:
        pytest.skip("this process is itself in a loopback-only namespace")
    proc = subprocess.run([sys.executable, str(RUNNER), str(Path("/nonexistent"))], capture_output=True,
                          text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 3 and "refusing" in proc.stderr


def test_cli_starts_the_node_with_a_params_file_and_a_real_detector(tmp_path):
    """``activescrew ros --weights W --params FILE`` in its own process, reached over loopback DDS.

    W is an untrained YOLOX-nano checkpoint written here; with --conf-threshold 0.99 it finds nothing,
    so this checks start-up, the parameters file, the service and a clean Ctrl-C, not detection.
    """
    torch = pytest.importorskip("torch")
    from activescrew.detection.checkpoint import save_checkpoint
    from activescrew.detection.models import build_model

    torch.manual_seed(0)
    weights, _ = save_checkpoint(tmp_path / "untrained", build_model("yolox-nano", 2).eval(),
                                 {"class_names": ["hex_screw", "hex_nut"], "input_size": [128, 160]})
    doc = _run_in_namespace(tmp_path / "out", "cli", str(weights))
    assert doc["service_up"], doc["cli_output"]
    assert doc["parameters"] == {"color_topic": "/test/color", "depth_topic": "/test/depth",
                                 "camera_info_topic": "/test/info", "continuous": False, "max_pair_age_s": 5.0}
    assert doc["detect"]["success"], doc
    detections = json.loads(doc["detections"])
    assert detections["frame_id"] == "cam" and detections["screws"] == []
    assert doc["cli_returncode"] == 0, doc["cli_output"]


# The start of each script run in a namespace below: refuse outside one, OUT_DIR in `out`, and a
# detector that finds nothing.
_SCRIPT_START = r'''
import sys
from pathlib import Path
sys.path.insert(0, ".")
from tests.ros_netns_runner import NoBoxes, _isolate

out = Path(sys.argv[1])
if not _isolate(out):
    sys.exit(3)
'''

# Run inside the loopback-only namespace by test_frame_ids_and_parameters_are_checked (argv[1] = OUT_DIR):
# the node in this process, frames handed to it directly (no publisher), parameters set as
# `ros2 param set` and `--ros-args -p` would.
_CHECKS_SCRIPT = _SCRIPT_START + r'''
import contextlib, io, json
import numpy as np
from activescrew.geometry.camera import Intrinsics
from activescrew.ros.convert import depth_to_image, intrinsics_to_camera_info, rgb_to_image
from activescrew.ros.node import make_node, ros_environment_defaults, spin
from activescrew.ros.pairing import FramePair

def attempt(fn):
    try:
        return {"value": fn()}
    except BaseException as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}

def start(*ros_args):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = attempt(lambda: spin(NoBoxes(), ["--ros-args", *ros_args]))
    import rclpy
    if rclpy.ok():  # left initialised by a start that failed
        rclpy.shutdown()
    return {**rc, "stderr": err.getvalue()}

ros_environment_defaults()
doc = {"spin_negative_slop": start("-p", "slop_s:=-1.0"), "spin_integer_age": start("-p", "max_pair_age_s:=0")}

import rclpy
from rclpy.parameter import Parameter
from std_msgs.msg import Header

rclpy.init()
doc["override_negative_slop"] = attempt(lambda: make_node(NoBoxes(), {"slop_s": -1.0}).get_name())
node = make_node(NoBoxes())
k = Intrinsics.d435(320, 240)
rgb = np.full((240, 320, 3), 90, np.uint8)
depth = np.full((240, 320), 0.4, np.float32)
def process(colour_frame, depth_frame, info_frame):
    stamp = node.get_clock().now().to_msg()
    node._latest.camera_info = intrinsics_to_camera_info(k, Header(stamp=stamp, frame_id=info_frame))
    pair = FramePair(stamp.sec + 1e-9 * stamp.nanosec, rgb_to_image(rgb, Header(stamp=stamp, frame_id=colour_frame)),
                     depth_to_image(depth, Header(stamp=stamp, frame_id=depth_frame)))
    return list(node.process(pair))
c, d = "camera_color_optical_frame", "camera_depth_optical_frame"
doc["process"] = {"same": attempt(lambda: process(c, c, c)), "depth_frame": attempt(lambda: process(c, d, c)),
                  "info_frame": attempt(lambda: process(c, c, d)), "no_frame_ids": attempt(lambda: process("", "", ""))}
def set_param(name, value):
    r = node.set_parameters([Parameter(name, value=value)])[0]
    return {"successful": bool(r.successful), "reason": str(r.reason), "now": node.get_parameter(name).value}
doc["set"] = {f"{n}={v}": attempt(lambda n=n, v=v: set_param(n, v)) for n, v in
              [("slop_s", -0.5), ("depth_scale_m", 0.0), ("min_background_points", 0),
               ("ransac_threshold_m", -0.001), ("margin_px", -1), ("slop_s", 0.04)]}
node.destroy_node()
rclpy.shutdown()
(out / "result.json").write_text(json.dumps(doc, indent=1))
'''


def test_frame_ids_and_parameters_are_checked(tmp_path):
    proc = _in_namespace(["-c", _CHECKS_SCRIPT, str(tmp_path)], timeout_s=120)
    assert proc.returncode == 0, f"script failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    doc = json.loads((tmp_path / "result.json").read_text())
    # a bad value, or an integer for a float parameter, in --params / -p: a clear error and exit status 2
    assert doc["spin_negative_slop"].get("value") == 2, doc["spin_negative_slop"]
    assert "slop_s" in doc["spin_negative_slop"]["stderr"] and "-1.0" in doc["spin_negative_slop"]["stderr"]
    assert doc["spin_integer_age"].get("value") == 2, doc["spin_integer_age"]
    assert "max_pair_age_s" in doc["spin_integer_age"]["stderr"]
    assert "slop_s" in doc["override_negative_slop"].get("error", ""), doc["override_negative_slop"]
    # ros2 param set with a value the node cannot use is refused, naming it, and the old value stays
    for key, result in doc["set"].items():
        name, value = key.split("=")
        if key == "slop_s=0.04":
            assert result["value"]["successful"] and result["value"]["now"] == 0.04, result
            continue
        assert result["value"]["successful"] is False, (key, result)
        assert name in result["value"]["reason"] and value in result["value"]["reason"], result
        assert result["value"]["now"] == dict(PARAMETER_DEFAULTS)[name], result
    # unaligned depth (its own optical frame) or another stream's camera_info: refused with the reason
    p = doc["process"]
    assert p["same"]["value"][0] is True and p["no_frame_ids"]["value"][0] is True, p
    assert p["depth_frame"]["value"] == [False, (
        "frame mismatch: colour is in 'camera_color_optical_frame', depth in 'camera_depth_optical_frame'; "
        "subscribe to depth aligned to colour")], p
    assert p["info_frame"]["value"][0] is False and "camera_info is for 'camera_depth_optical_frame'" in \
        p["info_frame"]["value"][1], p


# Run inside the loopback-only namespace by the two tests below (argv[1] = OUT_DIR, argv[2] = how to
# stop the node). "sigint-no-wake-up": rclpy's signal handlers are taken away right after rclpy.init, so
# Ctrl-C reaches only Python's own handler and nothing wakes the executor, as when rclpy's wake-up is
# lost. "sigterm": rclpy's handlers as they are, and SIGTERM (what `kill` and service managers send).
_STOP_SCRIPT = _SCRIPT_START + r'''
import json, os, signal, threading, time
import rclpy
from activescrew.ros.node import spin

how = sys.argv[2]
if how == "sigint-no-wake-up":
    # Python's own handler as in a terminal, also where this runs with SIGINT ignored (a background job)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    init = rclpy.init
    def init_without_wake_up(*args, **kwargs):
        init(*args, **kwargs)
        rclpy.uninstall_signal_handlers()
    rclpy.init = init_without_wake_up
stop = signal.SIGINT if how == "sigint-no-wake-up" else signal.SIGTERM
sent = []
def interrupt():
    while not rclpy.ok():
        time.sleep(0.05)
    time.sleep(2.0)  # the node is spinning by then
    sent.append(time.monotonic())
    os.kill(os.getpid(), stop)
def watchdog():
    time.sleep(30.0)
    (out / "result.json").write_text(json.dumps({"hung": True}))
    os._exit(4)
threading.Thread(target=interrupt, daemon=True).start()
threading.Thread(target=watchdog, daemon=True).start()
rc = spin(NoBoxes())
(out / "result.json").write_text(json.dumps({"hung": False, "rc": rc, "exit_s": time.monotonic() - sent[0]}))
'''


def _script_result(proc: subprocess.CompletedProcess[str], out: Path) -> dict[str, Any]:
    """The result.json a namespace script wrote, or a failure with its output when it wrote none."""
    result = out / "result.json"
    assert result.exists(), f"no result ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return dict(json.loads(result.read_text()))


def _stop_node(out: Path, how: str) -> None:
    """The node exits cleanly (status 0) within SPIN_WAKE_S + 2 s of the signal ``how`` names."""
    from activescrew.ros.node import SPIN_WAKE_S

    proc = _in_namespace(["-c", _STOP_SCRIPT, str(out), how], timeout_s=120)
    doc = _script_result(proc, out)
    assert proc.returncode == 0 and not doc["hung"], (doc, proc.stdout[-3000:], proc.stderr[-3000:])
    assert doc["rc"] == 0 and doc["exit_s"] < SPIN_WAKE_S + 2.0, doc


# Run inside the loopback-only namespace by the test below (argv[1] = OUT_DIR, argv[2] = "shut-down" or
# "context-fine"). rclpy's signal thread wakes the executors first and shuts the contexts down after, so
# an executor woken in between can be building its next wait set when the context goes, and rclpy then
# raises RCLError (measured: docs/ros.md). The third spin_once raises that error here, with the context
# shut down first ("shut-down") or left as it is ("context-fine").
_CONTEXT_GONE_SCRIPT = _SCRIPT_START + r'''
import json
import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import SingleThreadedExecutor
from activescrew.ros.node import spin

shut_down = sys.argv[2] == "shut-down"
calls = []
real_spin_once = SingleThreadedExecutor.spin_once
def spin_once(self, timeout_sec=None):
    calls.append(timeout_sec)
    if len(calls) < 3:
        return real_spin_once(self, timeout_sec=timeout_sec)
    if shut_down:
        rclpy.shutdown()
    raise RCLError("failed to initialize wait set: the given context is not valid")
SingleThreadedExecutor.spin_once = spin_once
try:
    doc = {"rc": spin(NoBoxes()), "calls": len(calls)}
except RuntimeError as exc:
    doc = {"raised": f"{type(exc).__name__}: {exc}", "calls": len(calls)}
(out / "result.json").write_text(json.dumps(doc))
'''


@pytest.mark.parametrize("how", ["shut-down", "context-fine"])
def test_a_context_gone_mid_spin_ends_the_node_cleanly_and_nothing_else_is_swallowed(tmp_path, how):
    doc = _script_result(_in_namespace(["-c", _CONTEXT_GONE_SCRIPT, str(tmp_path), how], timeout_s=120), tmp_path)
    if how == "shut-down":  # Ctrl-C's shutdown racing the executor: exit status 0, no traceback
        assert doc == {"rc": 0, "calls": 3}, doc
    else:  # the same error with the context alive is a real failure and reaches the caller
        assert doc == {"raised": "RCLError: failed to initialize wait set: the given context is not valid",
                       "calls": 3}, doc


def test_ctrl_c_stops_the_node_even_without_a_wake_up(tmp_path):
    _stop_node(tmp_path, "sigint-no-wake-up")


def test_sigterm_stops_the_node_cleanly(tmp_path):
    _stop_node(tmp_path, "sigterm")


PARAMETER_DEFAULTS = {"slop_s": 0.025, "depth_scale_m": 0.001, "min_background_points": 60,
                      "ransac_threshold_m": 0.001, "margin_px": 10}
