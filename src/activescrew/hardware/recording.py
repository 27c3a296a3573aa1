"""Record every RGB-D frame a run captures, with the camera pose, to a folder; read such a folder back.

``RecordingCamera`` wraps any :class:`Camera` (the RealSense adapter, the simulated camera) and writes
each frame it returns as ``images/NNNNNN.png`` (8-bit RGB), ``depth/NNNNNN.png`` (16-bit,
``DEPTH_SCALE_M`` per unit, 0 = no depth) and ``poses/NNNNNN.json`` (``T_base_camera``, intrinsics,
timestamp), each file written whole, the JSON last. The pose is the frame's own or, where the camera
reports none, the arm's at that moment. ``images/`` opens in LabelImg as it is: saved to
``Annotations/`` beside it, the labels make the folder a dataset ``activescrew train`` reads (VOC), to
fine-tune on frames of a real cell. A ``labeller`` (the simulator's true boxes,
``sim.dataset.truth_labeller``) writes ``Annotations/NNNNNN.xml`` itself, before the JSON.
``read_recording`` gives the frames back for offline checks.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from activescrew.atomic import write_bytes_atomically, write_text_atomically
from activescrew.geometry.camera import Intrinsics
from activescrew.hardware.interfaces import Arm, ArmError, Camera, RGBDFrame

DEPTH_SCALE_M = 1e-4  # depth PNG unit, m (0.1 mm: up to 6.55 m, finer than the D435's depth noise)
FORMAT = "activescrew-recording"


class RecordingError(ValueError):
    """A recording folder that cannot be written or read; the message names the file."""


class RecordingCamera(Camera):
    """A camera whose every returned frame is also written to ``folder`` (new or empty), numbered from 1.

    ``arm`` gives the pose of frames that carry none (``T_base_camera`` None); without it such frames
    are recorded without a pose. ``labeller(frame, image_file_name)``, called right after each read,
    returns the frame's LabelImg VOC XML, written to ``Annotations/``.
    """

    def __init__(self, camera: Camera, folder: str | Path, arm: Arm | None = None,
                 labeller: Callable[[RGBDFrame, str], str] | None = None) -> None:
        self.camera = camera
        self.folder = Path(folder)
        if self.folder.exists() and (not self.folder.is_dir() or any(self.folder.iterdir())):
            raise RecordingError(f"recording folder {self.folder} exists and is not empty (give a new one)")
        self.arm = arm
        self.labeller = labeller
        self.frames = 0

    def connect(self) -> None:
        self.camera.connect()

    def disconnect(self) -> None:
        self.camera.disconnect()

    @property
    def intrinsics(self) -> Intrinsics:
        return self.camera.intrinsics

    def read(self) -> RGBDFrame:
        frame = self.camera.read()
        pose = frame.T_base_camera
        if pose is None and self.arm is not None:
            try:
                pose = self.arm.camera_pose()
            except ArmError:
                pose = None  # the frame is still worth keeping; the arm's fault surfaces where it moves
        index = self.frames + 1
        labels = None if self.labeller is None else self.labeller(frame, f"{index:06d}.png")
        write_frame(self.folder, index, frame, pose, labels)
        self.frames = index
        return frame


def write_frame(folder: Path, index: int, frame: RGBDFrame, T_base_camera: Any = None,
                voc_xml: str | None = None) -> Path:
    """Write one frame as ``images/``, ``depth/`` and ``poses/{index:06d}`` in ``folder`` (and
    ``voc_xml`` as ``Annotations/{index:06d}.xml``); returns the JSON."""
    import cv2

    name = f"{index:06d}"
    depth = np.nan_to_num(np.asarray(frame.depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    units = np.clip(np.round(depth / DEPTH_SCALE_M), 0, np.iinfo(np.uint16).max).astype(np.uint16)
    ok_rgb, rgb_png = cv2.imencode(".png", np.ascontiguousarray(frame.rgb[:, :, ::-1]))
    ok_depth, depth_png = cv2.imencode(".png", units)
    if not (ok_rgb and ok_depth):
        raise RecordingError(f"{folder}: OpenCV could not encode frame {name} as PNG")
    meta = {
        "format": FORMAT,
        "index": index,
        "timestamp_s": float(frame.timestamp_s),
        "T_base_camera": None if T_base_camera is None else np.round(np.asarray(T_base_camera, float), 9).tolist(),
        "intrinsics": dataclasses.asdict(frame.intrinsics),
        "depth_scale_m": DEPTH_SCALE_M,
    }
    write_bytes_atomically(folder / "images" / f"{name}.png", rgb_png.tobytes())
    write_bytes_atomically(folder / "depth" / f"{name}.png", depth_png.tobytes())
    if voc_xml is not None:
        write_text_atomically(folder / "Annotations" / f"{name}.xml", voc_xml)
    # the JSON last: a frame counts once its JSON exists, so a run killed mid-frame leaves no half frame
    return write_text_atomically(folder / "poses" / f"{name}.json", json.dumps(meta, indent=1) + "\n")


def read_recording(folder: str | Path) -> Iterator[RGBDFrame]:
    """The frames of a recording folder in order (``T_base_camera`` None where none was recorded)."""
    import cv2

    root = Path(folder)
    if not root.is_dir():
        raise RecordingError(f"recording folder {root} not found")
    for meta_path in sorted((root / "poses").glob("[0-9][0-9][0-9][0-9][0-9][0-9].json")):
        try:
            meta = json.loads(meta_path.read_text())
            fmt = meta.get("format")
            if fmt == FORMAT:
                k = Intrinsics(**meta["intrinsics"])
                scale = float(meta["depth_scale_m"])
                pose = None if meta["T_base_camera"] is None else np.asarray(meta["T_base_camera"], dtype=float)
                timestamp = float(meta["timestamp_s"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise RecordingError(f"{meta_path}: unreadable frame metadata: {exc}") from exc
        if fmt != FORMAT:
            raise RecordingError(f"{meta_path}: not an activescrew recording (format {fmt!r})")
        if not (math.isfinite(scale) and scale > 0) or (pose is not None and pose.shape != (4, 4)):
            raise RecordingError(f"{meta_path}: bad depth_scale_m {scale!r} or T_base_camera shape")
        rgb_path, depth_path = root / "images" / f"{meta_path.stem}.png", root / "depth" / f"{meta_path.stem}.png"
        bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        units = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        if bgr is None or units is None or units.dtype != np.uint16:
            raise RecordingError(f"{rgb_path} / {depth_path}: missing, or not an 8-bit RGB and a 16-bit depth PNG")
        try:
            frame = RGBDFrame(
                rgb=np.ascontiguousarray(bgr[:, :, ::-1]),
                depth_m=(units.astype(np.float32) * np.float32(scale)),
                intrinsics=k,
                T_base_camera=pose,
                timestamp_s=timestamp,
            )
        except ValueError as exc:
            raise RecordingError(f"{rgb_path}: the images do not match the intrinsics in {meta_path}: {exc}") from exc
        yield frame
