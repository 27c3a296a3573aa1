"""--record: every frame a run captures is written with its pose, and reads back as it was."""

from __future__ import annotations

import json

import numpy as np
import pytest

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import make_transform
from activescrew.hardware.interfaces import ArmError, Camera, RGBDFrame
from activescrew.hardware.recording import DEPTH_SCALE_M, RecordingCamera, RecordingError, read_recording

K = Intrinsics(fx=60.0, fy=61.0, cx=15.5, cy=11.5, width=32, height=24)


class _Camera(Camera):
    """Frames of random colour and depth, with or without a pose of their own."""

    def __init__(self, with_pose: bool) -> None:
        self.rng = np.random.default_rng(0)
        self.with_pose = with_pose
        self.sent: list[RGBDFrame] = []

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    @property
    def intrinsics(self) -> Intrinsics:
        return K

    def read(self) -> RGBDFrame:
        depth = self.rng.uniform(0.2, 1.5, (K.height, K.width)).astype(np.float32)
        depth[0, :4] = 0.0  # no measurement
        frame = RGBDFrame(
            rgb=self.rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8),
            depth_m=depth,
            intrinsics=K,
            T_base_camera=make_transform(translation=[0.1 * len(self.sent), 0.0, 0.5]) if self.with_pose else None,
            timestamp_s=1.5 * len(self.sent),
        )
        self.sent.append(frame)
        return frame


class _Arm:
    def __init__(self, fail: bool = False) -> None:
        self.fail = fail

    def camera_pose(self) -> np.ndarray:
        if self.fail:
            raise ArmError("lost connection")
        return make_transform(translation=[0.3, -0.2, 0.6])


def test_frames_are_written_and_read_back_as_they_were(tmp_path) -> None:
    inner = _Camera(with_pose=True)
    camera = RecordingCamera(inner, tmp_path / "rec")
    frames = [camera.read() for _ in range(3)]
    assert frames == inner.sent  # the run sees the camera's own frames
    back = list(read_recording(tmp_path / "rec"))
    assert len(back) == 3
    for sent, got in zip(frames, back, strict=True):
        np.testing.assert_array_equal(got.rgb, sent.rgb)
        np.testing.assert_allclose(got.depth_m, sent.depth_m, atol=DEPTH_SCALE_M / 2 + 1e-7)
        assert got.depth_m[0, 0] == 0.0
        np.testing.assert_allclose(got.T_base_camera, sent.T_base_camera)
        assert got.intrinsics == K and got.timestamp_s == sent.timestamp_s
    assert json.loads((tmp_path / "rec" / "poses" / "000002.json").read_text())["index"] == 2
    assert sorted(p.name for p in (tmp_path / "rec" / "images").iterdir()) == ["000001.png", "000002.png", "000003.png"]


def test_a_frame_without_a_pose_gets_the_arms(tmp_path) -> None:
    RecordingCamera(_Camera(with_pose=False), tmp_path / "a", _Arm()).read()
    np.testing.assert_allclose(next(read_recording(tmp_path / "a")).T_base_camera[:3, 3], [0.3, -0.2, 0.6])
    RecordingCamera(_Camera(with_pose=False), tmp_path / "b", _Arm(fail=True)).read()  # the frame still counts
    RecordingCamera(_Camera(with_pose=False), tmp_path / "c").read()
    for name in ("b", "c"):
        assert next(read_recording(tmp_path / name)).T_base_camera is None


def test_a_used_folder_is_refused_and_a_half_written_frame_is_not_read(tmp_path) -> None:
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "notes.txt").write_text("x")
    with pytest.raises(RecordingError, match="used exists and is not empty"):
        RecordingCamera(_Camera(True), tmp_path / "used")
    camera = RecordingCamera(_Camera(True), tmp_path / "rec")
    camera.read()
    camera.read()
    (tmp_path / "rec" / "poses" / "000002.json").unlink()  # killed before the frame's JSON: the frame does not count
    assert len(list(read_recording(tmp_path / "rec"))) == 1
    (tmp_path / "rec" / "poses" / "000001.json").write_text('{"format": "other"}')
    with pytest.raises(RecordingError, match=r"000001\.json: not an activescrew recording"):
        list(read_recording(tmp_path / "rec"))
    with pytest.raises(RecordingError, match="not found"):
        list(read_recording(tmp_path / "missing"))


def test_run_and_map_record_their_frames(tmp_path) -> None:
    pytest.importorskip("mujoco")
    from activescrew.cli import main

    out = tmp_path / "run.json"
    assert main(["run", "--sim", "--seed", "1", "--truth-detector", "--record", str(tmp_path / "run"),
                 "--json", str(out)]) == 0
    iterations = json.loads(out.read_text())["iterations"]
    frames = list(read_recording(tmp_path / "run"))
    assert len(frames) >= len(iterations)
    # in simulation every frame also gets its true boxes, so the recording is a training set as it is
    from activescrew.detection.data import load_dataset

    assert len(list((tmp_path / "run" / "Annotations").glob("*.xml"))) == len(frames)
    data = load_dataset(tmp_path / "run", val_fraction=0.5)
    assert data.format == "voc" and len(data.train) + len(data.val) == len(frames)
    assert sum(len(s.boxes) for s in data.train + data.val) >= len(frames)  # the loop looks at screws
    for it, frame in zip(iterations, frames, strict=False):  # each iteration's frame, with its pose
        np.testing.assert_allclose(frame.T_base_camera, it["T_base_camera"], atol=1e-6)
    with pytest.raises(SystemExit, match="--record: .*not empty"):
        main(["run", "--sim", "--seed", "1", "--truth-detector", "--record", str(tmp_path / "run")])
    out = tmp_path / "map.json"
    assert main(["map", "--sim", "--seed", "74", "--truth-detector", "--record", str(tmp_path / "map"),
                 "--json", str(out)]) == 0
    views = json.loads(out.read_text())["cycle"]["views"]
    assert len(list(read_recording(tmp_path / "map"))) >= views
    with pytest.raises(SystemExit, match="--record: --plan-only captures no views"):
        main(["map", "--sim", "--plan-only", "--record", str(tmp_path / "plan")])


def test_labels_are_written_before_the_frame_counts(tmp_path) -> None:
    calls = []

    def labeller(frame: RGBDFrame, name: str) -> str:
        calls.append(name)
        if len(calls) == 2:
            raise RuntimeError("labeller failed")
        return f"<annotation><filename>{name}</filename></annotation>"

    camera = RecordingCamera(_Camera(True), tmp_path / "rec", labeller=labeller)
    camera.read()
    with pytest.raises(RuntimeError, match="labeller failed"):
        camera.read()
    assert calls == ["000001.png", "000002.png"]
    assert (tmp_path / "rec" / "Annotations" / "000001.xml").read_text().startswith("<annotation><filename>000001")
    assert not (tmp_path / "rec" / "Annotations" / "000002.xml").exists()
    assert len(list(read_recording(tmp_path / "rec"))) == 1  # the failed frame has no JSON
    camera.read()  # the next frame takes the failed one's number
    assert (tmp_path / "rec" / "Annotations" / "000002.xml").exists()


def test_a_recording_labelled_in_labelimg_is_a_training_dataset(tmp_path) -> None:
    from activescrew.detection.data import load_dataset
    from tests.test_det_data import labelimg_xml

    camera = RecordingCamera(_Camera(True), tmp_path / "rec")
    for _ in range(3):
        camera.read()
    (tmp_path / "rec" / "Annotations").mkdir()
    for i in (1, 2, 3):  # LabelImg opened on rec/images, saving to rec/Annotations
        xml = labelimg_xml(f"{i:06d}.png", [("hex_screw", 5, 5, 12, 12, 0)], w=K.width, h=K.height)
        (tmp_path / "rec" / "Annotations" / f"{i:06d}.xml").write_text(xml)
    data = load_dataset(tmp_path / "rec", val_fraction=0.34)
    assert data.format == "voc" and len(data.train) + len(data.val) == 3
    assert all(s.image_path.parent.name == "images" for s in data.train + data.val)
