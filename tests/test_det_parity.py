"""Parity with the reference implementation (pixeltable-yolox, the official Megvii layout) and loading of
official checkpoints."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest
import torch
from torch import nn

from activescrew.detection.checkpoint import load_official_checkpoint, read_state_dict
from activescrew.detection.models import build_model

yolox = pytest.importorskip("yolox", reason="the reference implementation (pixeltable-yolox, bench extra)")

torch.set_num_threads(1)


def reference(name: str, num_classes: int, seed: int = 0) -> nn.Module:
    """The reference model, randomly initialised the official way (BN eps/momentum, bias prior)."""
    from yolox.config import YoloxConfig
    from yolox.models import YoloFpn, YoloxHead, YoloxModule

    torch.manual_seed(seed)
    if name == "yolox-darknet53":
        # The official repository's exps/default/yolov3.py; pixeltable-yolox ships the modules only.
        model = YoloxModule(YoloFpn(), YoloxHead(num_classes, 1.0, in_channels=[128, 256, 512], act="lrelu"))
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eps, m.momentum = 1e-3, 0.03
        model.head.initialize_biases(1e-2)
        return model
    cfg = YoloxConfig.get_named_config(name)
    assert cfg is not None
    cfg.num_classes = num_classes
    return cfg.get_model()


def randomise_bn(model: nn.Module, seed: int) -> None:
    """Give BatchNorms non-trivial statistics so that a wrong eps or BN order shows."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.copy_((torch.rand(m.running_mean.shape, generator=g) - 0.5) * 0.2)
            # A small variance so that eps (1e-3 official, 1e-5 PyTorch's default) changes the output.
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) * 0.01 + 0.005)
            m.weight.data.copy_((torch.rand(m.weight.shape, generator=g) + 0.5) * 0.1)
            m.bias.data.copy_((torch.rand(m.bias.shape, generator=g) - 0.5) * 0.1)


@pytest.mark.parametrize("name", ["yolox-nano", "yolox-tiny", "yolox-s", "yolox-darknet53"])
def test_eval_outputs_equal_the_reference_with_the_same_weights(name: str) -> None:
    ref = reference(name, 2)
    randomise_bn(ref, 1)
    ours = build_model(name, 2)
    ours.load_state_dict(ref.state_dict(), strict=True)
    ref.eval()
    ours.eval()
    x = torch.rand(2, 3, 128, 160, generator=torch.Generator().manual_seed(2)) * 255
    with torch.no_grad():
        expected = ref(x)
        got = ours(x)
    assert got.shape == expected.shape == (2, 16 * 20 + 8 * 10 + 4 * 5, 7)
    assert bool(torch.isfinite(expected).all())
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def _save_official(tmp_path: Path, ref: nn.Module, name: str = "yolox_nano.pth") -> Path:
    path = tmp_path / name
    # The layout of the released files: a dict with the state dict under "model" plus training state.
    torch.save({"model": ref.state_dict(), "start_epoch": 300, "optimizer": {"lr": torch.tensor(0.01)}}, path)
    return path


def test_official_checkpoint_same_classes_loads_everything(tmp_path: Path) -> None:
    ref = reference("yolox-nano", 80)
    randomise_bn(ref, 3)
    path = _save_official(tmp_path, ref)
    model, report = load_official_checkpoint(path, num_classes=80)  # size inferred from the shapes
    assert report.model_name == "yolox-nano" and report.reinitialized == ()
    assert report.checkpoint_num_classes == report.num_classes == 80
    assert not model.training
    x = torch.rand(1, 3, 96, 96) * 255
    with torch.no_grad():
        torch.testing.assert_close(model(x), ref.eval()(x), rtol=1e-5, atol=1e-5)

    from activescrew.detection.detector import Detector

    det = Detector.from_official_checkpoint(path, [f"coco_{i}" for i in range(80)])
    assert det.channel_order == "bgr" and det.input_size == (416, 416)  # the official nano test size


def test_official_checkpoint_class_mismatch_reinitialises_cls_preds(tmp_path: Path) -> None:
    ref = reference("yolox-nano", 80)
    path = _save_official(tmp_path, ref)
    with pytest.warns(UserWarning, match="80 classes, model has 2"):
        model, report = load_official_checkpoint(path, num_classes=2, name="yolox-nano")
    assert report.checkpoint_num_classes == 80 and report.num_classes == 2
    assert set(report.reinitialized) == {
        f"head.cls_preds.{i}.{p}" for i in range(3) for p in ("weight", "bias")
    }
    assert "re-initialised" in report.message
    ours = model.state_dict()
    for key, value in ref.state_dict().items():
        if key.startswith("head.cls_preds."):
            assert ours[key].shape[0] == 2
        else:
            assert torch.equal(ours[key], value), key
    for conv in model.head.cls_preds:
        torch.testing.assert_close(torch.sigmoid(conv.bias), torch.full((2,), 0.01))
    assert model(torch.zeros(1, 3, 64, 64)).shape[-1] == 7


def test_official_checkpoint_as_safetensors_and_errors(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    ref = reference("yolox-tiny", 80)
    st = tmp_path / "tiny.safetensors"
    save_file({k: v.contiguous() for k, v in ref.state_dict().items()}, str(st))
    model, report = load_official_checkpoint(st, num_classes=80)
    assert report.model_name == "yolox-tiny"
    assert set(read_state_dict(st)) == set(model.state_dict())

    with pytest.raises(ValueError, match="yolox-tiny"):
        load_official_checkpoint(st, num_classes=80, name="yolox-s")
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        load_official_checkpoint(tmp_path / "missing.pth", num_classes=80)


class _Evil:
    def __reduce__(self) -> tuple:
        return (print, ("this must never run",))


def test_pickled_code_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "evil.pth"
    with open(path, "wb") as f:
        pickle.dump({"model": _Evil()}, f, protocol=2)
    with pytest.raises(ValueError, match="evil.pth"):
        read_state_dict(path)
    assert "must never run" not in capsys.readouterr().out
    torch.save({"epoch": 3}, tmp_path / "nostate.pth")
    with pytest.raises(ValueError, match="no state dict"):
        read_state_dict(tmp_path / "nostate.pth")
