"""Our CPU training kernels (bfloat16, channels last, AVX-512): fused BatchNorm + SiLU, depthwise input gradient."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from activescrew.detection.models import cpu_kernels as ck
from activescrew.detection.models import fused_bn_silu as fb
from activescrew.detection.models.network_blocks import BN_EPS, BN_MOMENTUM, ConvBNAct

CPU_LACKS = [f for f in ck.REQUIRED_CPU_FLAGS if f not in ck.cpu_flags()]
needs_avx512_bf16 = pytest.mark.skipif(bool(CPU_LACKS), reason=f"this CPU lacks {CPU_LACKS}")


@pytest.fixture(autouse=True)
def kernels_on() -> Iterator[None]:
    """The kernels are off by default; these tests turn them on, and off again afterwards."""
    ck.enable_kernels(True)
    yield
    ck.enable_kernels(False)


@pytest.fixture
def fresh_kernel_state(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A private kernel cache and a forgotten load (kernels turned on), restored afterwards."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    ck._reset_for_tests(enabled=True)
    yield tmp_path / "activescrew" / "kernels"
    ck._reset_for_tests(enabled=True)


def _bn(channels: int, seed: int) -> nn.BatchNorm2d:
    g = torch.Generator().manual_seed(seed)
    bn = nn.BatchNorm2d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)
    with torch.no_grad():
        bn.weight.copy_(torch.rand(channels, generator=g) + 0.5)
        bn.bias.copy_(torch.randn(channels, generator=g) * 0.3)
        bn.running_mean.copy_(torch.randn(channels, generator=g))
        bn.running_var.copy_(torch.rand(channels, generator=g) + 0.5)
    return bn.train()


def _case(shape: tuple[int, int, int, int], seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    # a large mean against the spread, where one-pass variance formulas lose digits
    x = (torch.randn(shape, generator=g) * 1.5 + 3.0).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    grad = torch.randn(shape, generator=g).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    return x, grad


def _float64_reference(
    x: torch.Tensor, grad: torch.Tensor, bn: nn.BatchNorm2d
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """silu(batch_norm(x)) in float64 on the same bf16 values, with the BatchNorm output and the SiLU
    gradient rounded to bf16 where PyTorch's bf16 ops round them: output, input/weight/bias gradients,
    running mean and variance after the step."""
    x64 = x.double().requires_grad_()
    w64 = bn.weight.detach().double().requires_grad_()
    b64 = bn.bias.detach().double().requires_grad_()
    rm, rv = bn.running_mean.double().clone(), bn.running_var.double().clone()  # type: ignore[union-attr]
    y = F.batch_norm(x64, rm, rv, w64, b64, True, BN_MOMENTUM, BN_EPS)
    y_bf16 = y + (y.to(torch.bfloat16).double() - y).detach()  # rounded forward, identity backward
    y_bf16.register_hook(lambda g: g.to(torch.bfloat16).double())  # the SiLU gradient, rounded
    z = F.silu(y_bf16)
    z.backward(grad.double())
    assert x64.grad is not None and w64.grad is not None and b64.grad is not None
    return z.detach(), x64.grad, w64.grad, b64.grad, rm, rv


@needs_avx512_bf16
@pytest.mark.parametrize(
    "shape",
    [(4, 16, 12, 10), (2, 24, 9, 7), (3, 40, 5, 6)],  # 24 and 40 channels: a masked tail of 8 lanes
)
def test_fused_matches_float64_batchnorm_silu(shape: tuple[int, int, int, int]) -> None:
    x, grad = _case(shape, seed=shape[1])
    bn = _bn(shape[1], seed=1)
    z_ref, gx_ref, gw_ref, gb_ref, rm_ref, rv_ref = _float64_reference(x, grad, bn)
    assert bn.num_batches_tracked is not None
    tracked = int(bn.num_batches_tracked)

    xin = x.clone().requires_grad_()
    assert fb.fused_bn_silu_applies(xin, bn)
    z = fb.fused_bn_silu(xin, bn)
    assert z.dtype == torch.bfloat16 and z.is_contiguous(memory_format=torch.channels_last)
    assert type(z.grad_fn).__name__ == "BatchNormSiLUBF16Backward"
    z.backward(grad)
    assert xin.grad is not None and bn.weight.grad is not None and bn.bias.grad is not None

    # against the reference with PyTorch's two roundings: the output and the input gradient are then
    # rounded to bf16 once more (relative 2^-8), from float32 arithmetic
    assert (z.double() - z_ref).abs().max() <= 2**-8 * z_ref.abs().max()
    assert (xin.grad.double() - gx_ref).abs().max() <= 2**-7 * gx_ref.abs().max()
    torch.testing.assert_close(bn.weight.grad.double(), gw_ref, rtol=1e-4, atol=1e-4 * float(gw_ref.abs().max()))
    torch.testing.assert_close(bn.bias.grad.double(), gb_ref, rtol=1e-4, atol=1e-4 * float(gb_ref.abs().max()))
    torch.testing.assert_close(bn.running_mean.double(), rm_ref, rtol=1e-5, atol=1e-6)  # type: ignore[union-attr]
    torch.testing.assert_close(bn.running_var.double(), rv_ref, rtol=1e-5, atol=1e-6)  # type: ignore[union-attr]
    assert int(bn.num_batches_tracked) == tracked + 1


@needs_avx512_bf16
def test_gradient_of_a_channel_slice_is_read_in_place() -> None:
    """The backward of torch.cat hands each branch a channel slice of a wider channels-last gradient."""
    x, _ = _case((2, 16, 6, 5), seed=3)
    wide = torch.randn(2, 48, 6, 5).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    sliced = wide[:, 16:32]
    assert fb._channels_last_row_stride(sliced) == 48
    assert fb._channels_last_row_stride(sliced.contiguous()) is None  # NCHW
    results = []
    for grad in (sliced, sliced.contiguous(memory_format=torch.channels_last)):
        bn = _bn(16, seed=2)
        xin = x.clone().requires_grad_()
        fb.fused_bn_silu(xin, bn).backward(grad)
        assert xin.grad is not None and bn.weight.grad is not None
        results.append((xin.grad.clone(), bn.weight.grad.clone()))
    assert torch.equal(results[0][0], results[1][0]) and torch.equal(results[0][1], results[1][1])


@needs_avx512_bf16
def test_results_repeat_exactly_with_two_threads() -> None:
    x, grad = _case((4, 32, 20, 20), seed=5)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        runs = []
        for _ in range(3):
            bn = _bn(32, seed=4)
            xin = x.clone().requires_grad_()
            z = fb.fused_bn_silu(xin, bn)
            z.backward(grad)
            assert xin.grad is not None and bn.weight.grad is not None and bn.running_var is not None
            runs.append((z.detach(), xin.grad, bn.weight.grad.clone(), bn.running_var.clone()))
    finally:
        torch.set_num_threads(threads)
    for other in runs[1:]:
        assert all(torch.equal(a, b) for a, b in zip(runs[0], other, strict=True))


@needs_avx512_bf16
def test_conv_block_routes_only_bf16_channels_last_training_through_the_kernel() -> None:
    block = ConvBNAct(8, 16, 1).to(memory_format=torch.channels_last).train()
    x = torch.randn(2, 8, 10, 10).contiguous(memory_format=torch.channels_last).requires_grad_()

    def grad_fn_name(out: torch.Tensor) -> str:
        return type(out.grad_fn).__name__

    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert grad_fn_name(block(x)) == "BatchNormSiLUBF16Backward"
        with torch.no_grad():
            assert block(x).grad_fn is None
        nchw_block = ConvBNAct(8, 16, 1).train()
        assert grad_fn_name(nchw_block(x.contiguous())) != "BatchNormSiLUBF16Backward"  # NCHW activations
        block.eval()
        assert grad_fn_name(block(x)) != "BatchNormSiLUBF16Backward"  # running statistics: PyTorch's op
        block.train()
    assert grad_fn_name(block(x)) != "BatchNormSiLUBF16Backward"  # float32
    relu_block = ConvBNAct(8, 16, 1, act="relu").to(memory_format=torch.channels_last).train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert grad_fn_name(relu_block(x)) != "BatchNormSiLUBF16Backward"
    # gradients reach the block's input and parameters through the kernel
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = block(x)
    out.float().square().mean().backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all()) and float(x.grad.abs().max()) > 0
    assert block.bn.weight.grad is not None and block.conv.weight.grad is not None  # type: ignore[union-attr]


@needs_avx512_bf16
def test_kernel_is_compiled_once_into_the_cache(fresh_kernel_state: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fresh_kernel_state.mkdir(parents=True)
    stale = [fresh_kernel_state / "activescrew_kernels-0123456789abcdef.so", fresh_kernel_state / "bn_silu_bf16-0.so"]
    for path in stale:
        path.write_bytes(b"an older version's build")
    keep = fresh_kernel_state / "notes.txt"
    keep.write_text("not ours")
    assert ck.load_kernels() is not None and ck.unavailable_reason() is None
    assert not any(p.exists() for p in stale) and keep.exists()  # older builds pruned, nothing else
    built = sorted(fresh_kernel_state.glob("activescrew_kernels-*.so"))
    assert len(built) == 1
    ck._reset_for_tests(enabled=True)

    def no_build(*_args: object) -> None:
        raise AssertionError("compiled again although the cache holds the library")

    monkeypatch.setattr(ck, "_build", no_build)
    assert ck.load_kernels() is not None


def test_missing_compiler_falls_back_to_pytorch_with_one_warning(
    fresh_kernel_state: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(ck, "cpu_flags", lambda: set(ck.REQUIRED_CPU_FLAGS))
    monkeypatch.setattr(ck, "_compiler", lambda: None)
    with caplog.at_level(logging.WARNING, logger=ck.__name__):
        assert ck.load_kernels() is None
        assert ck.load_kernels() is None
    assert "no C compiler" in str(ck.unavailable_reason())
    assert sum("not used" in r.getMessage() for r in caplog.records) == 1
    # training still works, on PyTorch's BatchNorm and SiLU
    block = ConvBNAct(8, 16, 1).to(memory_format=torch.channels_last).train()
    x = torch.randn(2, 8, 6, 6).contiguous(memory_format=torch.channels_last).requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = block(x)
    assert type(out.grad_fn).__name__ != "BatchNormSiLUBF16Backward"
    out.float().sum().backward()
    assert x.grad is not None


def test_cpu_without_avx512_bf16_is_named(fresh_kernel_state: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ck, "cpu_flags", lambda: {"avx512f", "avx2"})
    assert ck.load_kernels() is None
    assert "avx512bw" in str(ck.unavailable_reason()) and "avx512_bf16" in str(ck.unavailable_reason())


def test_kernels_are_off_unless_turned_on(fresh_kernel_state: Path) -> None:
    ck.enable_kernels(False)
    assert ck.load_kernels() is None
    assert ck.unavailable_reason() == ck.OFF_REASON
    assert not list(fresh_kernel_state.glob("*.so"))  # nothing compiled either
    block = ConvBNAct(8, 16, 1).to(memory_format=torch.channels_last).train()
    x = torch.randn(2, 8, 6, 6).contiguous(memory_format=torch.channels_last).requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert type(block(x).grad_fn).__name__ != "BatchNormSiLUBF16Backward"


@needs_avx512_bf16
@pytest.mark.parametrize("configured", [False, True])
def test_training_uses_the_kernels_only_when_configured(
    configured: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from activescrew.detection.engine.trainer import train

    from .test_det_train import make_squares, small_cfg

    ck.enable_kernels(not configured)  # train() sets it from the config, whatever it was before
    calls = []
    original = fb.BatchNormSiLUBF16.apply
    monkeypatch.setattr(fb.BatchNormSiLUBF16, "apply", lambda *a: calls.append(1) or original(*a))
    data = make_squares(tmp_path / "data", n=2, size=64)
    cfg = small_cfg(data, tmp_path / "run", epochs=1, batch_size=2, img_size=64, precision="bf16",
                    multiscale_range=0, cpu_kernels=configured)
    train(cfg, progress=False)
    assert ck.kernels_enabled() is configured
    assert bool(calls) is configured
    assert '"cpu_kernels": ' + ("true" if configured else "false") in (tmp_path / "run" / "config.json").read_text()


def test_failed_compilation_leaves_no_library_behind(tmp_path: Path) -> None:
    cc = ck._compiler()
    if cc is None:
        pytest.skip("no C compiler")
    out = tmp_path / "kernels" / "broken.so"
    with pytest.raises(RuntimeError, match="broken.c"):
        ck._build(cc, {"broken.c": b"this is not C;\n"}, out)
    assert not out.exists() and not list(out.parent.iterdir())


@needs_avx512_bf16
@pytest.mark.parametrize(
    ("channels", "size", "ksize", "stride", "padding"),
    [
        (16, (13, 12), 3, 2, 1),  # YOLOX's downsampling DWConv, odd height
        (24, (9, 10), 3, 2, 1),  # a masked tail of 8 channels
        (8, (11, 11), 5, 2, 2),
        (32, (8, 7), 3, 1, 1),
        (16, (10, 9), 3, 3, 0),
    ],
)
def test_depthwise_input_gradient_kernel_matches_float32(
    channels: int, size: tuple[int, int], ksize: int, stride: int, padding: int
) -> None:
    from activescrew.detection.models.network_blocks import _depthwise_input_grad_kernel

    g = torch.Generator().manual_seed(channels + ksize)
    x = torch.randn(2, channels, *size, generator=g).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    w = torch.randn(channels, 1, ksize, ksize, generator=g).to(torch.bfloat16)
    y = F.conv2d(x.float(), w.float(), None, stride, padding, 1, channels)
    grad_out = torch.randn(y.shape, generator=g).to(torch.bfloat16)
    x32 = x.float().requires_grad_()
    F.conv2d(x32, w.float(), None, stride, padding, 1, channels).backward(grad_out.float())
    assert x32.grad is not None
    ours = _depthwise_input_grad_kernel(grad_out, w, x.shape, [stride, stride], [padding, padding])
    assert ours is not None and ours.dtype == torch.bfloat16 and ours.shape == x.shape
    # float32 sums of the same bf16 values, rounded to bf16 once
    assert (ours.float() - x32.grad).abs().max() <= 2**-8 * x32.grad.abs().max()
    torch.testing.assert_close(ours.float(), x32.grad.to(torch.bfloat16).float(), rtol=2**-7, atol=1e-2)


@needs_avx512_bf16
def test_depthwise_input_gradient_kernel_refuses_bad_arguments() -> None:
    from activescrew.detection.models.network_blocks import _depthwise_input_grad_kernel

    grad_out = torch.zeros(1, 8, 4, 4, dtype=torch.bfloat16)
    with pytest.raises(ValueError, match="stride"):
        _depthwise_input_grad_kernel(grad_out, torch.zeros(8, 1, 3, 3), torch.Size((1, 8, 8, 8)), [0, 2], [1, 1])


@needs_avx512_bf16
def test_running_statistics_follow_pytorch_over_many_steps() -> None:
    """Eval mode reads the running statistics: after 30 training steps on the same inputs, a block with the
    kernel and one with PyTorch's ops hold the same statistics and give the same eval outputs."""
    from activescrew.detection.models import network_blocks as nb

    torch.manual_seed(0)
    fused_block = ConvBNAct(16, 32, 3).to(memory_format=torch.channels_last).train()
    pytorch_block = ConvBNAct(16, 32, 3).to(memory_format=torch.channels_last).train()
    pytorch_block.load_state_dict(fused_block.state_dict())
    for step in range(30):
        x = torch.randn(4, 16, 12 + step % 5, 14) * (1 + step % 3) + 0.1 * step
        x = x.contiguous(memory_format=torch.channels_last).requires_grad_()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = fused_block(x)
            assert type(out.grad_fn).__name__ == "BatchNormSiLUBF16Backward"
            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(nb, "fused_bn_silu_applies", lambda _x, _bn: False)
                assert type(pytorch_block(x).grad_fn).__name__ != "BatchNormSiLUBF16Backward"
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        torch.testing.assert_close(getattr(fused_block.bn, name), getattr(pytorch_block.bn, name), rtol=1e-5, atol=1e-6)
    fused_block.eval()
    pytorch_block.eval()
    probe = torch.randn(2, 16, 12, 14).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        torch.testing.assert_close(fused_block(probe), pytorch_block(probe), rtol=1e-5, atol=1e-5)
