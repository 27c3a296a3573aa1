"""YOLOX model construction: sizes, parameter counts, output shapes, train-mode outputs, init."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from activescrew.detection.checkpoint import infer_model_name
from activescrew.detection.models import MODEL_SPECS, build_model, canonical_name, fused_for_inference
from activescrew.detection.types import HeadOutputs

torch.set_num_threads(1)

# Parameter counts the YOLOX paper/README publish for the 80-class COCO models, in millions.
PUBLISHED_M = {
    "yolox-nano": 0.91,
    "yolox-tiny": 5.06,
    "yolox-s": 9.0,
    "yolox-m": 25.3,
    "yolox-l": 54.2,
    "yolox-x": 99.1,
    "yolox-darknet53": 63.7,
}


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def num_anchors(h: int, w: int) -> int:
    return sum((h // s) * (w // s) for s in (8, 16, 32))


@pytest.mark.parametrize("name", list(MODEL_SPECS))
def test_parameter_count_matches_published_and_shapes_identify_the_size(name: str) -> None:
    model = build_model(name, 80)
    assert n_params(model) / 1e6 == pytest.approx(PUBLISHED_M[name], rel=0.01)
    assert infer_model_name(model.state_dict()) == name


def test_two_class_parameter_counts_from_the_issue() -> None:
    assert n_params(build_model("yolox-nano", 2)) / 1e6 == pytest.approx(0.90, abs=0.005)
    assert n_params(build_model("yolox-s", 2)) / 1e6 == pytest.approx(8.94, abs=0.005)


@pytest.mark.parametrize("name", ["yolox-nano", "yolox-tiny", "yolox-s"])
def test_eval_output_shape_and_decoding(name: str) -> None:
    model = build_model(name, 2).eval()
    x = torch.rand(2, 3, 96, 128) * 255
    with torch.no_grad():
        out = model(x)
        ho = model.head_outputs(x)
    assert out.shape == (2, num_anchors(96, 128), 7)
    assert out.dtype == torch.float32
    # Scores are probabilities, sizes positive.
    assert bool(((out[..., 4:] > 0) & (out[..., 4:] < 1)).all())
    assert bool((out[..., 2:4] > 0).all())
    # Eval output is the sigmoid of the train-time logits and the same decoded boxes.
    torch.testing.assert_close(out[..., :4], ho.boxes_cxcywh)
    torch.testing.assert_close(out[..., 4], torch.sigmoid(ho.objectness_logits))
    torch.testing.assert_close(out[..., 5:], torch.sigmoid(ho.class_logits))


def test_train_mode_head_outputs_layout() -> None:
    model = build_model("yolox-nano", 3).train()
    x = torch.rand(2, 3, 64, 96) * 255
    ho = model(x)
    assert isinstance(ho, HeadOutputs)
    a = num_anchors(64, 96)
    assert ho.boxes_cxcywh.shape == (2, a, 4)
    assert ho.objectness_logits.shape == (2, a)
    assert ho.class_logits.shape == (2, a, 3)
    assert ho.raw_regression.shape == (2, a, 4)
    assert ho.grid_xy.shape == (a, 2)
    assert ho.strides.shape == (a,)
    # Level order 8, 16, 32; within a level row-major with x fastest.
    n8 = (64 // 8) * (96 // 8)
    assert ho.strides[:n8].eq(8).all() and ho.strides[-(2 * 3) :].eq(32).all()
    assert ho.grid_xy[:3].tolist() == [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    assert ho.grid_xy[96 // 8].tolist() == [0.0, 1.0]
    s = ho.strides[:, None]
    expected_xy = (ho.raw_regression[..., :2] + ho.grid_xy) * s
    torch.testing.assert_close(ho.boxes_cxcywh[..., :2], expected_xy)
    torch.testing.assert_close(ho.boxes_cxcywh[..., 2:], torch.exp(ho.raw_regression[..., 2:]) * s)
    ho.boxes_cxcywh.sum().backward()  # differentiable
    assert model.head.reg_preds[0].weight.grad is not None


def test_decoding_is_float32_under_bf16_autocast() -> None:
    model = build_model("yolox-nano", 2).train()
    x = torch.rand(1, 3, 64, 64) * 255
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ho = model(x)
        model.eval()
        out = model(x)
    for t in (ho.boxes_cxcywh, ho.raw_regression, ho.objectness_logits, ho.class_logits, out):
        assert t.dtype == torch.float32


class _FakeLoss(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("calls", torch.zeros(()))
        self.seen: list[object] = []

    def forward(self, head_outputs: HeadOutputs, targets: list) -> dict[str, torch.Tensor]:
        self.seen.append((head_outputs, targets))
        return {"total_loss": head_outputs.objectness_logits.sum(), "num_fg": torch.tensor(0.0)}


def test_loss_fn_is_replaceable_and_kept_out_of_the_state_dict() -> None:
    model = build_model("yolox-nano", 2).train()
    keys = set(model.state_dict())
    loss = _FakeLoss()
    model.loss_fn = loss
    assert set(model.state_dict()) == keys
    assert model.loss_fn is loss
    targets = [
        {"boxes": torch.tensor([[1.0, 2.0, 30.0, 40.0]]), "labels": torch.tensor([1])},
        {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.long)},
    ]
    out = model(torch.rand(2, 3, 64, 64) * 255, targets)
    assert set(out) == {"total_loss", "num_fg"}
    assert len(loss.seen) == 1 and loss.seen[0][1] is targets
    with pytest.raises(ValueError, match="targets"):
        model(torch.rand(2, 3, 64, 64), targets[:1])


def test_bad_inputs_are_rejected() -> None:
    model = build_model("yolox-nano", 2).eval()
    with pytest.raises(ValueError, match="multiples of 32"):
        model(torch.zeros(1, 3, 100, 96))
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        model(torch.zeros(1, 1, 96, 96))
    with pytest.raises(ValueError, match="unknown model"):
        build_model("yolox-xxl", 2)
    with pytest.raises(ValueError, match="num_classes"):
        build_model("yolox-nano", 0)


def test_names_are_normalised() -> None:
    assert canonical_name("YOLOX_S") == "yolox-s"
    assert canonical_name("yolov3") == "yolox-darknet53"
    assert build_model("yolox_tiny", 2).name == "yolox-tiny"


def test_official_initialisation() -> None:
    model = build_model("yolox-s", 2)
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    assert bns and all(m.eps == 1e-3 and m.momentum == 0.03 for m in bns)
    for conv in [*model.head.cls_preds, *model.head.obj_preds]:
        torch.testing.assert_close(torch.sigmoid(conv.bias), torch.full_like(conv.bias, 0.01))
    assert model.head.obj_preds[0].bias.item() == pytest.approx(-math.log(99.0))


def test_fused_copy_matches_and_leaves_the_original_alone() -> None:
    model = build_model("yolox-nano", 2).eval()
    # Non-trivial BN statistics so that folding them matters.
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    keys = set(model.state_dict())
    fused = fused_for_inference(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fused.modules())
    assert set(model.state_dict()) == keys
    x = torch.rand(1, 3, 96, 96) * 255
    with torch.no_grad():
        torch.testing.assert_close(fused(x), model(x), rtol=1e-4, atol=1e-3)


def test_default_loss_is_the_yolox_loss_and_trains() -> None:
    pytest.importorskip("activescrew.detection.losses")
    model = build_model("yolox-nano", 2).train()
    assert model.loss_fn is None
    targets = [{"boxes": torch.tensor([[8.0, 8.0, 40.0, 36.0]]), "labels": torch.tensor([1])}]
    losses = model(torch.rand(1, 3, 64, 64) * 255, targets)
    assert type(model.loss_fn).__name__ == "YOLOXLoss"
    assert torch.isfinite(losses["total_loss"]) and losses["total_loss"].item() > 0
    losses["total_loss"].backward()
    assert model.head.cls_preds[0].weight.grad is not None


def test_channels_last_gives_the_same_outputs() -> None:
    torch.manual_seed(0)
    model = build_model("yolox-nano", 2).eval()
    x = torch.rand(2, 3, 64, 96) * 255
    with torch.no_grad():
        expected = model(x)
        model = model.to(memory_format=torch.channels_last)
        got = model(x.contiguous(memory_format=torch.channels_last))
        ho_cl = model.train().head_outputs(x.contiguous(memory_format=torch.channels_last))
        ho = model.to(memory_format=torch.contiguous_format).head_outputs(x)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-3)
    # Batch-statistics BN at random init amplifies rounding differences: a looser tolerance in train mode.
    torch.testing.assert_close(ho_cl.boxes_cxcywh, ho.boxes_cxcywh, rtol=1e-2, atol=1e-2)
    torch.testing.assert_close(ho_cl.class_logits, ho.class_logits, rtol=1e-2, atol=1e-2)


def _bf16_strided_depthwise_case(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 8, 17, 16, generator=g).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    w = torch.randn(8, 1, 3, 3, generator=g)
    grad_out = torch.randn(2, 8, 9, 8, generator=g).to(torch.bfloat16)
    return x, w, grad_out


def test_strided_depthwise_bf16_conv_matches_float32_gradients() -> None:
    from activescrew.detection.models.network_blocks import StridedDepthwiseConvBF16

    x, w, grad_out = _bf16_strided_depthwise_case()
    x_ours, w_ours = x.clone().requires_grad_(), w.clone().requires_grad_()
    y = StridedDepthwiseConvBF16.apply(x_ours, w_ours, (2, 2), (1, 1))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y_native = torch.nn.functional.conv2d(x, w, None, 2, 1, 1, 8)
    assert y.dtype == torch.bfloat16 and torch.equal(y, y_native)  # the forward pass is the native one
    y.backward(grad_out)
    assert x_ours.grad is not None and w_ours.grad is not None
    assert x_ours.grad.dtype == torch.bfloat16 and w_ours.grad.dtype == torch.float32
    # float32 reference on the same (bf16-representable) values
    x32, w32 = x.float().requires_grad_(), w.to(torch.bfloat16).float().requires_grad_()
    torch.nn.functional.conv2d(x32, w32, None, 2, 1, 1, 8).backward(grad_out.float())
    assert x32.grad is not None and w32.grad is not None
    scale_x, scale_w = float(x32.grad.abs().max()), float(w32.grad.abs().max())
    assert (x_ours.grad.float() - x32.grad).abs().max() <= 2**-8 * scale_x
    assert (w_ours.grad - w32.grad).abs().max() <= 2**-6 * scale_w


def test_conv_block_uses_the_bf16_depthwise_op_only_when_training_under_bf16_autocast() -> None:
    from activescrew.detection.models.network_blocks import ConvBNAct

    strided = ConvBNAct(8, 8, 3, stride=2, groups=8)
    plain = ConvBNAct(8, 8, 3, stride=1, groups=8)
    seen: list[str] = []

    def record(_module: nn.Module, args: tuple[torch.Tensor, ...]) -> None:
        seen.append(type(args[0].grad_fn).__name__ if args[0].grad_fn is not None else "none")

    strided.bn.register_forward_pre_hook(record)
    plain.bn.register_forward_pre_hook(record)
    x = torch.randn(2, 8, 16, 16, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        strided(x)
        plain(x)
        with torch.no_grad():
            strided(x)
    strided(x)  # float32
    assert seen[0] == "StridedDepthwiseConvBF16Backward"
    assert seen[1] != "StridedDepthwiseConvBF16Backward" and seen[1] != "none"
    assert seen[2] == "none"
    assert seen[3] != "StridedDepthwiseConvBF16Backward"
    # gradients reach the input and the weight through the custom op, in their own dtypes
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = strided(x)
    out.float().sum().backward()
    assert x.grad is not None and x.grad.dtype == torch.float32 and bool(torch.isfinite(x.grad).all())
    assert strided.conv.weight.grad is not None and strided.conv.weight.grad.dtype == torch.float32


def test_silu_is_in_place_only_without_autograd() -> None:
    from activescrew.detection.models.network_blocks import SiLU

    act = SiLU()
    x = torch.randn(4, 3)
    expected = torch.nn.functional.silu(x.clone())
    with torch.no_grad():
        y = act(x)
    assert y.data_ptr() == x.data_ptr() and torch.equal(y, expected)
    leaf = torch.randn(4, 3, requires_grad=True)
    before = leaf.detach().clone()
    z = leaf * 1.0
    out = act(z)
    assert out.data_ptr() != z.data_ptr() and torch.equal(z.detach(), before)
    out.sum().backward()
    assert leaf.grad is not None
    torch.testing.assert_close(leaf.grad, torch.sigmoid(before) * (1 + before * (1 - torch.sigmoid(before))))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_spp_repeated_pools_equal_the_separate_pools(dtype: torch.dtype) -> None:
    from activescrew.detection.models.network_blocks import SPPBottleneck

    spp = SPPBottleneck(16, 16).eval()
    assert spp._chain_pool is not None
    x = torch.randn(2, 8, 13, 11, generator=torch.Generator().manual_seed(0)).to(dtype)
    x[0, 0, 6, 5] = 50.0  # one peak, spread to a 13 x 13 window by the largest pool
    chained = [x]
    for _ in spp.m:
        chained.append(spp._chain_pool(chained[-1]))
    separate = [x, *(pool(x) for pool in spp.m)]
    assert all(torch.equal(a, b) for a, b in zip(chained, separate, strict=True))
    assert SPPBottleneck(16, 16, kernel_sizes=(3, 7))._chain_pool is None  # 7 is not 3 twice
    # the module's forward uses the chain and matches the separate pools through conv2
    x16 = torch.randn(2, 16, 13, 11, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        hidden = spp.conv1(x16)
        ref = spp.conv2(torch.cat([hidden, *(pool(hidden) for pool in spp.m)], dim=1))
        assert torch.equal(spp(x16), ref)


def _separate_branches_forward(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """CSPLayer's forward with its two 1x1 branches run one after the other, as the official model does."""
    return layer.conv3(torch.cat((layer.m(layer.conv1(x)), layer.conv2(x)), dim=1))  # type: ignore[operator]


@pytest.mark.parametrize("bf16", [False, True])
def test_csp_layer_stacked_branches_equal_the_separate_branches_in_training(
    bf16: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    import copy

    from activescrew.detection.models.network_blocks import CSPLayer, _can_stack

    g = torch.Generator().manual_seed(0)
    stacked = CSPLayer(16, 24, n=1).train()
    for bn in (m for m in stacked.modules() if isinstance(m, nn.BatchNorm2d)):
        with torch.no_grad():  # give every channel its own statistics and affine values
            bn.weight.uniform_(0.5, 1.5, generator=g)
            bn.bias.uniform_(-0.5, 0.5, generator=g)
            bn.running_mean.uniform_(-1, 1, generator=g)  # type: ignore[union-attr]
            bn.running_var.uniform_(0.5, 2, generator=g)  # type: ignore[union-attr]
    separate = copy.deepcopy(stacked)
    assert _can_stack(stacked.conv1, stacked.conv2)
    x = torch.randn(4, 16, 12, 10, generator=g)
    grad_out = torch.randn(4, 24, 12, 10, generator=g)
    if bf16:
        x = x.to(memory_format=torch.channels_last)
        stacked, separate = (m.to(memory_format=torch.channels_last) for m in (stacked, separate))
    outs, grads_x = [], []
    def separate_forward(t: torch.Tensor) -> torch.Tensor:
        return _separate_branches_forward(separate, t)

    for fn in (stacked.forward, separate_forward):
        xin = x.clone().requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = fn(xin)
        y.float().backward(grad_out)
        outs.append(y.detach().float())
        grads_x.append(xin.grad)
    tol = {"rtol": 2e-2, "atol": 2e-2} if bf16 else {"rtol": 1e-5, "atol": 1e-5}
    torch.testing.assert_close(outs[0], outs[1], **tol)
    torch.testing.assert_close(grads_x[0], grads_x[1], **tol)
    for (name, p1), (_, p2) in zip(stacked.named_parameters(), separate.named_parameters(), strict=True):
        assert p1.grad is not None and p2.grad is not None, name
        scale = float(p2.grad.abs().max()) + 1e-6
        torch.testing.assert_close(p1.grad / scale, p2.grad / scale, **tol, msg=name)
    for (name, b1), (_, b2) in zip(stacked.named_buffers(), separate.named_buffers(), strict=True):
        if b1.dtype == torch.long:
            assert torch.equal(b1, b2), name  # num_batches_tracked: one step each
        else:
            torch.testing.assert_close(b1, b2, rtol=1e-4 if bf16 else 1e-6, atol=1e-5 if bf16 else 1e-7, msg=name)
    # with the opt-in CPU kernels running, each block keeps its own fused BatchNorm + SiLU
    from activescrew.detection.models import network_blocks

    with monkeypatch.context() as m:
        m.setattr(network_blocks, "load_kernels", lambda: object())
        assert not _can_stack(stacked.conv1, stacked.conv2)
    # eval mode (inference, export, parity with the official model) runs the branches separately
    stacked.eval()
    assert not _can_stack(stacked.conv1, stacked.conv2)
