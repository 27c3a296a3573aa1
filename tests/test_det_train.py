"""Training engine: recipe pieces, exact resume after an interruption, and a tiny overfitting run.

The small runs train on the CPU; ``ACTIVESCREW_TEST_DEVICE=cuda`` runs them on a GPU instead (the
prepared GPU run does, scripts/device_train.py), to check there that a resumed run is the same.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from activescrew.detection.engine.config import AugmentConfig, TrainConfig
from activescrew.detection.engine.trainer import (
    ModelEMA,
    TrainStep,
    load_state,
    lr_at,
    optimizer_from_flat,
    optimizer_to_flat,
    param_groups,
    resolve_runtime,
    save_state,
    train,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_squares(root: Path, n: int = 4, size: int = 128, seed: int = 0) -> Path:
    """COCO dataset: noise with a white square (hex_screw) left and an orange one (hex_nut) right."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True, exist_ok=True)
    images, anns = [], []
    half = size // 2
    for i in range(n):
        img = rng.integers(0, 90, (size, size, 3), dtype=np.uint8)
        for k in range(2):
            s = int(rng.integers(size // 6, size // 4))
            x = int(rng.integers(4 + half * k, half * (k + 1) - s - 4))
            y = int(rng.integers(4, size - s - 4))
            img[y : y + s, x : x + s] = (255, 255, 255) if k == 0 else (255, 60, 0)
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": k + 1, "bbox": [x, y, s, s],
                         "area": s * s, "iscrowd": 0})
        cv2.imwrite(str(root / "images" / f"{i}.png"), img[..., ::-1])
        images.append({"id": i + 1, "file_name": f"{i}.png", "width": size, "height": size})
    cats = [{"id": 1, "name": "hex_screw"}, {"id": 2, "name": "hex_nut"}]
    (root / "annotations.json").write_text(json.dumps({"images": images, "annotations": anns, "categories": cats}))
    return root


def test_recipe_defaults_and_schedule() -> None:
    cfg = TrainConfig()
    assert (cfg.epochs, cfg.batch_size, cfg.momentum, cfg.weight_decay) == (300, 32, 0.937, 5e-4)
    assert cfg.lr == pytest.approx(0.01)
    assert TrainConfig(batch_size=8).lr == pytest.approx(0.0025)  # linear scaling
    cfg = TrainConfig(epochs=20, warmup_epochs=2, no_aug_epochs=5, batch_size=32)
    ipe = 10
    assert lr_at(cfg, 0, ipe) == 0.0
    assert lr_at(cfg, 10, ipe) == pytest.approx(0.01 * 0.25)  # quadratic warm-up, half way
    assert lr_at(cfg, 20, ipe) == pytest.approx(0.01)
    mid = 20 + (150 - 20) // 2
    assert lr_at(cfg, mid, ipe) == pytest.approx(0.0005 + 0.5 * 0.0095, rel=1e-6)  # cosine half way
    assert lr_at(cfg, 150, ipe) == pytest.approx(0.0005) == lr_at(cfg, 199, ipe)  # flat in no-aug epochs
    assert TrainConfig.from_dict(json.loads(TrainConfig(radial="linear").to_json())) == TrainConfig(radial="linear")
    with pytest.raises(ValueError, match="img_size"):
        TrainConfig(img_size=100)


def test_weight_decay_not_on_bn_or_bias() -> None:
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, bias=True), torch.nn.BatchNorm2d(4))
    no_decay, decay = param_groups(model, 5e-4)
    assert decay["weight_decay"] == 5e-4 and no_decay["weight_decay"] == 0.0
    assert [p.shape for p in decay["params"]] == [torch.Size([4, 3, 3, 3])]
    assert len(no_decay["params"]) == 3  # conv bias, BN weight, BN bias


def test_runtime_detection(monkeypatch: pytest.MonkeyPatch) -> None:
    rt = resolve_runtime(TrainConfig(device="cpu", precision="fp32"))
    assert rt.device.type == "cpu" and rt.amp_dtype is None and rt.world_size == 1 and rt.channels_last
    assert not resolve_runtime(TrainConfig(device="cpu", precision="fp32", channels_last=False)).channels_last
    rt = resolve_runtime(TrainConfig(device="cpu", precision="bf16"))
    assert rt.amp_dtype is torch.bfloat16 and rt.channels_last
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    rt = resolve_runtime(TrainConfig(device="cpu", precision="fp32"))
    assert (rt.world_size, rt.rank, rt.local_rank) == (4, 2, 1)
    assert torch.nn.parallel.DistributedDataParallel is not None
    with pytest.raises(ValueError, match="fp16"):
        resolve_runtime(TrainConfig(device="cpu", precision="fp16"))


def test_state_round_trip_without_pickle(tmp_path: Path) -> None:
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.SGD(param_groups(model, 1e-4), lr=0.1, momentum=0.9, nesterov=True)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    tensors, scalars = optimizer_to_flat(opt)
    save_state(tmp_path, 0, tensors, {"optimizer": scalars})
    save_state(tmp_path, 1, tensors, {"optimizer": scalars, "epoch": 1})
    assert sorted(p.name for p in (tmp_path / "state").iterdir()) == ["epoch_0001.json", "epoch_0001.safetensors"]
    t2, s2 = load_state(tmp_path)
    opt2 = torch.optim.SGD(param_groups(model, 1e-4), lr=0.5, momentum=0.9, nesterov=True)
    optimizer_from_flat(opt2, t2, s2["optimizer"])
    for a, b in zip(opt.state.values(), opt2.state.values(), strict=True):
        assert torch.equal(a["momentum_buffer"], b["momentum_buffer"])
    assert opt2.param_groups[0]["lr"] == 0.1
    # a JSON whose tensors were not written (kill between the two writes) is not used
    (tmp_path / "state" / "epoch_0002.json").write_text(json.dumps({"state_id": "other", "epoch": 2}))
    assert load_state(tmp_path)[1]["epoch"] == 1


def test_ema_ramps_in() -> None:
    model = torch.nn.Linear(1, 1, bias=False)
    torch.nn.init.zeros_(model.weight)
    ema = ModelEMA(model, 0.9998)
    with torch.no_grad():
        model.weight.fill_(1.0)
    ema.update(model)  # decay ~ 0.9998 * (1 - exp(-1/2000)) ~ 5e-4: the EMA follows the model at first
    assert ema.module.weight.item() == pytest.approx(1 - 0.9998 * (1 - math.exp(-1 / 2000)), rel=1e-6)


def test_ema_follows_replaced_tensors() -> None:
    """The EMA pairs its tensors with the model's once, and pairs them again when either side's tensors
    are replaced (a new Parameter, a module moved or re-created) instead of averaging stale ones."""
    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
    ema = ModelEMA(model, 0.5, updates=10**6)  # decay ~ 0.5: each update moves the EMA halfway
    start = ema.module[1].running_var.clone()
    with torch.no_grad():
        for t in model.state_dict().values():
            if t.dtype.is_floating_point:
                t.fill_(2.0)
        model[1].num_batches_tracked.fill_(7)
    ema.update(model)
    assert torch.allclose(ema.module[1].running_var, (start + 2.0) / 2)  # buffers are averaged too
    assert ema.module[1].num_batches_tracked.item() == 7  # integer buffers are copied
    first = ema.module[0].weight.clone()
    ema.update(model)
    assert torch.allclose(ema.module[0].weight, (first + 2.0) / 2)
    model[0].weight = torch.nn.Parameter(torch.full((2, 2), 10.0))  # a new tensor: the old pair is stale
    before = ema.module[0].weight.clone()
    ema.update(model)
    assert torch.allclose(ema.module[0].weight, (before + 10.0) / 2)
    ema.module[0].weight = torch.nn.Parameter(torch.zeros(2, 2), requires_grad=False)  # the EMA side too
    ema.update(model)
    assert torch.allclose(ema.module[0].weight, torch.full((2, 2), 5.0))


TEST_DEVICE = os.environ.get("ACTIVESCREW_TEST_DEVICE", "cpu")


def small_cfg(data: Path, out: Path, **kw) -> TrainConfig:
    base = {"data": str(data), "out": str(out), "model": "yolox-nano", "epochs": 3, "batch_size": 2, "img_size": 64,
            "warmup_epochs": 1, "no_aug_epochs": 1, "multiscale_range": 1, "multiscale_interval": 1,
            "val_fraction": 0.25, "device": TEST_DEVICE, "precision": "fp32", "eval_interval": 1,
            "augment": AugmentConfig(mixup_prob=0.5)}
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


def test_resume_after_interruption_reproduces_the_run(tmp_path: Path) -> None:
    data = make_squares(tmp_path / "data", n=5, size=96)
    full, cut = tmp_path / "full", tmp_path / "cut"
    seen: list[dict] = []
    train(small_cfg(data, full), progress=False, on_epoch_end=seen.append)
    # the callback gets each epoch's metrics.csv row, with the epoch's training and evaluation times
    logged = list(csv.DictReader((full / "metrics.csv").read_text().splitlines()))
    assert [r["epoch"] for r in seen] == [1, 2, 3] and [int(r["epoch"]) for r in logged] == [1, 2, 3]
    assert all(r["time_s"] > 0 and r["eval_s"] > 0 for r in seen)
    assert [float(r["eval_s"]) for r in logged] == [r["eval_s"] for r in seen]
    train(small_cfg(data, cut), stop_after_epoch=1, progress=False)  # "killed" after epoch 1
    assert load_state(cut)[1]["epoch"] == 0
    train(small_cfg(data, cut), resume=cut, progress=False)
    ta, sa = load_state(full)
    tb, sb = load_state(cut)
    assert ta.keys() == tb.keys()
    assert any(k.startswith("optim.") for k in ta) and any(k.startswith("ema.") for k in ta)
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k
    for k in ("epoch", "iteration", "best_map75", "ema_updates"):
        assert sa[k] == sb[k], k
    # a longer --epochs continues the same run
    train(small_cfg(data, cut, epochs=4), resume=cut, progress=False)
    assert load_state(cut)[1]["epoch"] == 3
    rows = list(csv.DictReader((cut / "metrics.csv").read_text().splitlines()))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    for name in ("last.safetensors", "last.json", "config.json", "loss_curve.png", "pr_curve.png"):
        assert (cut / name).is_file(), name
    # best = highest mAP75 seen; never replaced by a worse epoch
    best = json.loads((cut / "best.json").read_text())["metrics"]["mAP75"]
    assert best == pytest.approx(max(float(r["mAP75"]) for r in rows))


def test_loader_workers_do_not_change_the_run(tmp_path: Path) -> None:
    # every augmentation draw is seeded by (seed, epoch, image) and the loader seeds its workers from a
    # generator of its own: two loader processes give the same state, RNG included, as loading here
    data = make_squares(tmp_path / "data", n=5, size=96)
    for workers, out in ((0, "w0"), (2, "w2")):
        train(small_cfg(data, tmp_path / out, epochs=2, workers=workers, eval_interval=2), progress=False)
    ta, tb = load_state(tmp_path / "w0")[0], load_state(tmp_path / "w2")[0]
    assert ta.keys() == tb.keys()
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k


def test_train_joins_several_data_folders(tmp_path: Path) -> None:
    from activescrew.cli import main

    a, b = make_squares(tmp_path / "a", n=4, size=96), make_squares(tmp_path / "b", n=4, size=96, seed=1)
    run = tmp_path / "run"
    assert main(["train", "--data", str(a), str(b), "--out", str(run), "--epochs", "1", "--batch", "4",
                 "--img-size", "64", "--warmup-epochs", "0", "--no-aug-epochs", "0", "--multiscale-range", "0",
                 "--val-fraction", "0.25", "--device", TEST_DEVICE, "--precision", "fp32", "--no-progress"]) == 0
    cfg = TrainConfig.load(run / "config.json")
    assert cfg.data == (str(a), str(b)) and cfg.data_folders == [str(a), str(b)]
    assert TrainConfig(data=[str(a)]).data == str(a)  # one folder stays a string, as older config.json files have it
    assert json.loads((run / "best.json").read_text())["dataset_format"] == "coco"
    # both folders were trained on: 3 + 3 training images in batches of 4 is two steps
    rows = list(csv.DictReader((run / "metrics.csv").read_text().splitlines()))
    assert len(rows) == 1 and float(rows[0]["time_s"]) > 0
    state = load_state(run)[1]
    assert state["iteration"] == 2


def test_train_validates_on_several_folders_joined(tmp_path: Path) -> None:
    from activescrew.cli import main

    a = make_squares(tmp_path / "a", n=4, size=96)
    c, d = make_squares(tmp_path / "c", n=2, size=96, seed=2), make_squares(tmp_path / "d", n=3, size=96, seed=3)
    run = tmp_path / "run"
    assert main(["train", "--data", str(a), "--val-data", str(c), str(d), "--out", str(run), "--epochs", "1",
                 "--batch", "4", "--img-size", "64", "--warmup-epochs", "0", "--no-aug-epochs", "0",
                 "--multiscale-range", "0", "--device", TEST_DEVICE, "--precision", "fp32", "--no-progress"]) == 0
    cfg = TrainConfig.load(run / "config.json")
    assert cfg.val_data == (str(c), str(d)) and cfg.val_data_folders == [str(c), str(d)]
    # all of --data is trained on, and both validation folders, whole, are evaluated
    assert json.loads((run / "best.json").read_text())["images"] == {"train": 4, "val": 5}
    assert TrainConfig(val_data=[str(c)]).val_data == str(c) and TrainConfig().val_data_folders == []


@pytest.mark.slow
def test_tiny_run_overfits(tmp_path: Path) -> None:
    data = make_squares(tmp_path / "data", n=4, size=128)
    # One batch of 4 images per epoch; a short run moves the weights faster than BN's running statistics
    # follow (momentum 0.03), so the evaluated model gets PreciseBN statistics. 150 steps, not 90: after 90
    # fp32 steps, 2 of 8 runs (4 data seeds, with and without a rounding-level change) stopped at mAP50 0.76;
    # after 150, all 20 such runs reached 0.975-1.0.
    cfg = small_cfg(data, tmp_path / "run", epochs=150, batch_size=4, img_size=128, lr_per_image=0.005,
                    warmup_epochs=3, no_aug_epochs=50, multiscale_range=0, ema=False, eval_interval=150,
                    val_data=str(data), precision="auto", precise_bn_batches=2,
                    augment=AugmentConfig(mosaic_prob=0.0, hsv_prob=0.0, flip_prob=0.0))
    metrics = train(cfg, progress=False)
    assert metrics["mAP50"] >= 0.9, metrics


def test_cpu_bf16_step_rounds_images_first_without_changing_the_loss() -> None:
    """Under CPU bf16 autocast the stem conv sees bf16 images either way, so rounding them before
    Focus's space-to-depth (what TrainStep does) gives the same losses, bit for bit."""
    from activescrew.detection.engine.trainer import build_training

    cfg = TrainConfig(model="yolox-nano", batch_size=2, img_size=96, device="cpu", precision="bf16")
    rt = resolve_runtime(cfg)
    model, _, _ = build_training(cfg, 2, rt)
    images = torch.rand(2, 3, 96, 96, generator=torch.Generator().manual_seed(0)) * 255.0
    images = images.contiguous(memory_format=torch.channels_last)
    targets = [{"boxes": torch.tensor([[10.0, 12.0, 40.0, 44.0]]), "labels": torch.tensor([1])}] * 2
    state = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        as_float = model(images, targets)
    model.load_state_dict(state)  # the same running statistics for the second pass
    with torch.autocast("cpu", dtype=torch.bfloat16):
        as_bf16 = model(images.to(torch.bfloat16), targets)
    assert as_float["total_loss"].dtype == torch.float32
    for key in ("total_loss", "box_loss", "obj_loss", "cls_loss"):
        assert torch.equal(as_float[key], as_bf16[key]), key
    step = TrainStep(model, torch.optim.SGD(model.parameters(), lr=0.0), rt)
    seen: list[torch.dtype] = []
    model.backbone.register_forward_pre_hook(lambda _m, args: seen.append(args[0].dtype))
    step(images, targets)
    assert seen == [torch.bfloat16]
