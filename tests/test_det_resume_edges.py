"""Edge cases of resuming and checkpointing the detector, refiner and verifier trainings, and of
``Detector.from_checkpoint``'s class names."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from activescrew.detection.engine import trainer
from activescrew.detection.engine.trainer import load_state, train
from tests.test_det_train import make_squares, small_cfg

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_ddp_ranks_get_the_same_number_of_steps() -> None:
    """DDP pairs the ranks' gradient all-reduces step by step: a rank with one batch fewer ends the run
    while the other waits for it (5 images on 2 ranks used to give 3 and 2, i.e. 2 and 1 batches of 2)."""
    from activescrew.detection.engine.trainer import epoch_order

    for n, world, per_rank in ((5, 2, 2), (7, 2, 2), (10, 4, 1), (9, 3, 2)):
        shares = [epoch_order(0, 3, n, r, world) for r in range(world)]
        assert len({len(s) for s in shares}) == 1, (n, world, [len(s) for s in shares])
        assert set(np.concatenate(shares).tolist()) == set(range(n))  # every sample still seen
        steps = math.ceil(len(shares[0]) / per_rank)
        assert steps == math.ceil(math.ceil(n / world) / per_rank)
    # one process: the plain permutation, unchanged
    assert np.array_equal(epoch_order(0, 3, 5), np.random.default_rng((0, 3, 1)).permutation(5))


def test_resume_restores_the_fp16_loss_scaler(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The fp16 GradScaler's scale and growth counter are part of the exact state (CUDA AMP); here a CPU
    GradScaler stands in for it."""
    steps: list[trainer.TrainStep] = []
    original = trainer.TrainStep.__init__

    def with_scaler(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        original(self, *args, **kwargs)
        self.scaler = torch.amp.GradScaler("cpu", init_scale=2.0**4, growth_interval=1)
        steps.append(self)

    monkeypatch.setattr(trainer.TrainStep, "__init__", with_scaler)
    data = make_squares(tmp_path / "data", n=5, size=64)
    full, cut = tmp_path / "full", tmp_path / "cut"
    train(small_cfg(data, full, epochs=2, eval_interval=2), progress=False)
    train(small_cfg(data, cut, epochs=2, eval_interval=2), stop_after_epoch=1, progress=False)
    train(small_cfg(data, cut, epochs=2, eval_interval=2), resume=cut, progress=False)
    full_step, _, resumed_step = steps
    assert resumed_step.scaler is not None and full_step.scaler is not None
    assert resumed_step.scaler.state_dict() == full_step.scaler.state_dict()
    assert load_state(cut)[1]["grad_scaler"] == load_state(full)[1]["grad_scaler"]


def test_resume_after_a_kill_between_best_and_state_keeps_the_better_best(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Killed after epoch 2 wrote ``best`` (mAP75 0.5) but before its state: the state still says 0.1. The
    resumed epoch 2 (a longer --epochs changes its learning rate) scores 0.3 and must not replace it."""
    scores = iter([0.1, 0.5, 0.3, 0.2])

    def fake_eval(*args, **kwargs):  # type: ignore[no-untyped-def]
        v = next(scores)
        return {"mAP": v, "mAP50": v, "mAP75": v, "precision": 0.0, "recall": 0.0}

    real_save_state = trainer.save_state

    def killed_at_epoch_2(run, epoch, tensors, scalars):  # type: ignore[no-untyped-def]
        if epoch == 1:
            raise KeyboardInterrupt("killed")
        return real_save_state(run, epoch, tensors, scalars)

    monkeypatch.setattr(trainer, "evaluate_model", fake_eval)
    monkeypatch.setattr(trainer, "save_state", killed_at_epoch_2)
    data = make_squares(tmp_path / "data", n=4, size=64)
    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train(small_cfg(data, run, epochs=2, multiscale_range=0), progress=False)
    assert json.loads((run / "best.json").read_text())["metrics"]["mAP75"] == 0.5
    monkeypatch.setattr(trainer, "save_state", real_save_state)
    train(small_cfg(data, run, epochs=3, multiscale_range=0), resume=run, progress=False)
    assert json.loads((run / "best.json").read_text())["metrics"]["mAP75"] == 0.5
    assert load_state(run)[1]["best_map75"] == 0.5


def _checkpoint_with_names(tmp_path: Path, names: list[str]) -> Path:
    from activescrew.detection.checkpoint import save_checkpoint
    from activescrew.detection.models import build_model

    torch.manual_seed(0)
    save_checkpoint(tmp_path / "good", build_model("yolox-nano", 2), {"class_names": ["a", "b"],
                                                                     "input_size": [64, 64]})
    meta = json.loads((tmp_path / "good.json").read_text())
    meta["class_names"] = names
    (tmp_path / "bad.safetensors").write_bytes((tmp_path / "good.safetensors").read_bytes())
    (tmp_path / "bad.json").write_text(json.dumps(meta))  # edited after the weights were written
    return tmp_path / "bad"


def test_a_stale_sidecar_left_by_an_interrupted_save_is_not_used(tmp_path: Path) -> None:
    import os

    from activescrew.detection.checkpoint import load_checkpoint, read_meta, save_checkpoint
    from activescrew.detection.models import build_model

    model = build_model("yolox-nano", 2)
    save_checkpoint(tmp_path / "last", model, {"class_names": ["a", "b"], "epoch": 1})
    old_sidecar = (tmp_path / "last.json").read_text()
    save_checkpoint(tmp_path / "last", model, {"class_names": ["a", "b"], "epoch": 2})
    # killed after the weights and before the sidecar: the sidecar is the previous save's, and older
    (tmp_path / "last.json").write_text(old_sidecar)
    weights_mtime = (tmp_path / "last.safetensors").stat().st_mtime
    os.utime(tmp_path / "last.json", (weights_mtime - 60, weights_mtime - 60))
    with pytest.warns(UserWarning, match=r"last\.json was written by another save than last\.safetensors.*interrupted"):
        assert read_meta(tmp_path / "last")["epoch"] == 2
    # the save's id decides, not the modification times: copied without them, the stale sidecar can be newer
    os.utime(tmp_path / "last.json", (weights_mtime + 60, weights_mtime + 60))
    with pytest.warns(UserWarning, match="another save"):
        assert read_meta(tmp_path / "last")["epoch"] == 2
    # no sidecar at all: the weights carry their metadata
    (tmp_path / "last.json").unlink()
    assert load_checkpoint(tmp_path / "last")[1]["epoch"] == 2
    # this save's sidecar edited by hand is read as it is, also when a copy made it look older than the weights
    save_checkpoint(tmp_path / "last", model, {"class_names": ["a", "b"], "epoch": 2})
    edited = (tmp_path / "last.json").read_text().replace('"epoch": 2', '"epoch": 7')
    (tmp_path / "last.json").write_text(edited)
    weights_mtime = (tmp_path / "last.safetensors").stat().st_mtime
    os.utime(tmp_path / "last.json", (weights_mtime - 60, weights_mtime - 60))
    assert read_meta(tmp_path / "last")["epoch"] == 7
    # a sidecar without an id (written by hand, or by an older version): its modification time decides
    no_id = json.loads(edited)
    del no_id["save_id"]
    (tmp_path / "last.json").write_text(json.dumps(no_id))
    assert read_meta(tmp_path / "last")["epoch"] == 7  # newer than the weights
    os.utime(tmp_path / "last.json", (weights_mtime - 60, weights_mtime - 60))
    with pytest.warns(UserWarning, match=r"last\.json is older than"):
        assert read_meta(tmp_path / "last")["epoch"] == 2


def test_detector_class_names_that_do_not_match_the_model_name_the_file(tmp_path: Path) -> None:
    from activescrew.detection.detector import Detector

    bad = _checkpoint_with_names(tmp_path, ["a", "b", "c"])
    for given in (bad, bad.with_suffix(".safetensors"), bad.with_suffix(".json")):
        with pytest.raises(ValueError, match=r"bad\.json: class_names has 3 names but the model predicts 2"):
            Detector.from_checkpoint(given)
    assert Detector.from_checkpoint(tmp_path / "good").class_names == ["a", "b"]


def test_onnx_detector_checks_the_class_names_too(tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    import onnx

    from activescrew.detection.detector import Detector
    from activescrew.detection.export import ONNX_META_KEY, export_onnx, save_onnx_atomically

    _checkpoint_with_names(tmp_path, ["a", "b"])
    path = export_onnx(tmp_path / "good", tmp_path / "model.onnx", dynamic_batch=False)
    proto = onnx.load(str(path))
    meta = json.loads(proto.metadata_props[0].value)
    meta["class_names"] = ["a"]  # one name for two classes: detect() would fail on the first class-1 box
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = ONNX_META_KEY, json.dumps(meta)
    save_onnx_atomically(proto, tmp_path / "bad.onnx")
    with pytest.raises(ValueError, match=r"bad\.onnx: class_names has 1 names but the model predicts 2"):
        Detector.from_checkpoint(tmp_path / "bad.onnx")


def test_verifier_writes_a_best_even_without_validation_samples(tmp_path: Path) -> None:
    """A validation set on which the detector finds nothing has no loss to rank epochs by; ``best`` (what
    ``train-verifier`` reports) must still be written, not silently missing."""
    import cv2

    from activescrew.detection.verifier_config import VerifierTrainConfig
    from activescrew.detection.verifier_train import train_verifier
    from tests.test_det_verifier import SMALL, BrightBlobDetector, write_two_disc_dataset

    write_two_disc_dataset(tmp_path / "train", 4, seed=0)
    write_two_disc_dataset(tmp_path / "val", 2, seed=1)
    for png in (tmp_path / "val" / "images").iterdir():  # dark images: no blob, no box, no sample
        cv2.imwrite(str(png), np.zeros((64, 80, 3), np.uint8))
    cfg = VerifierTrainConfig(data=(str(tmp_path / "train"),), val_data=(str(tmp_path / "val"),),
                              out=str(tmp_path / "run"), epochs=2, batch_size=4, verifier=SMALL, threads=1)
    metrics = train_verifier(cfg, detector=BrightBlobDetector(), progress=False)
    assert metrics["samples"] == 0
    assert (tmp_path / "run" / "best.safetensors").is_file() and (tmp_path / "run" / "best.json").is_file()
    # a later run with validation samples ranks by them again
    good = replace(cfg, val_data=(str(tmp_path / "train"),), out=str(tmp_path / "run2"))
    train_verifier(good, detector=BrightBlobDetector(), progress=False)
    assert json.loads((tmp_path / "run2" / "best.json").read_text())["metrics"]["samples"] > 0


def test_onnx_detector_with_a_fixed_batch_export_detects_several_images(tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    from activescrew.detection.detector import Detector
    from activescrew.detection.export import export_onnx

    _checkpoint_with_names(tmp_path, ["a", "b"])
    path = export_onnx(tmp_path / "good", tmp_path / "one.onnx", dynamic_batch=False)  # batch fixed at 1
    det = Detector.from_checkpoint(path, conf_threshold=0.0)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (50, 70, 3), dtype=np.uint8), rng.integers(0, 255, (64, 40, 3), dtype=np.uint8)]
    batched = det.detect_batch(images)
    for img, got in zip(images, batched, strict=True):
        alone = det.detect(img)
        assert np.allclose(got.boxes_xyxy, alone.boxes_xyxy, atol=1e-4) and np.array_equal(got.labels, alone.labels)


def test_a_crop_net_without_its_sidecar_loads_from_the_weights_alone(tmp_path: Path) -> None:
    import os
    from dataclasses import dataclass

    from activescrew.detection.checkpoint import load_crop_net, save_crop_net

    @dataclass(frozen=True)
    class TinyConfig:
        width: int = 3

    def build(config: dict) -> torch.nn.Module:  # type: ignore[type-arg]
        return torch.nn.Linear(config["width"], 1)

    save_crop_net(tmp_path / "v", build({"width": 3}), TinyConfig(), {"note": "first"}, "tiny", 1)
    first = (tmp_path / "v.json").read_text()
    save_crop_net(tmp_path / "v", build({"width": 4}), TinyConfig(width=4), {"note": "second"}, "tiny", 1)
    (tmp_path / "v.json").write_text(first)  # the previous save's sidecar, as after a kill
    mtime = (tmp_path / "v.safetensors").stat().st_mtime
    os.utime(tmp_path / "v.json", (mtime - 60, mtime - 60))
    with pytest.warns(UserWarning, match="interrupted"):
        net, meta = load_crop_net(tmp_path / "v", "tiny", "tiny net", build)
    assert meta["note"] == "second" and net.in_features == 4  # type: ignore[union-attr]
    (tmp_path / "v.json").unlink()
    assert load_crop_net(tmp_path / "v", "tiny", "tiny net", build)[1]["config"] == {"width": 4}
    (tmp_path / "v.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=r"tiny net file .*v\.json not found"):
        load_crop_net(tmp_path / "v", "tiny", "tiny net", build)


def test_the_recorded_best_is_the_written_weights_after_a_kill_between_best_files(tmp_path: Path) -> None:
    import os

    from activescrew.detection.checkpoint import save_checkpoint
    from activescrew.detection.models import build_model

    model = build_model("yolox-nano", 2)
    save_checkpoint(tmp_path / "best", model, {"class_names": ["a", "b"], "metrics": {"mAP75": 0.5}})
    older = (tmp_path / "best.json").read_text()
    save_checkpoint(tmp_path / "best", model, {"class_names": ["a", "b"], "metrics": {"mAP75": 0.7}})
    (tmp_path / "best.json").write_text(older)
    mtime = (tmp_path / "best.safetensors").stat().st_mtime
    os.utime(tmp_path / "best.json", (mtime - 60, mtime - 60))
    with pytest.warns(UserWarning, match="interrupted"):
        assert trainer._recorded_best(tmp_path) == pytest.approx(0.7)
    assert trainer._recorded_best(tmp_path / "missing") == -1.0
