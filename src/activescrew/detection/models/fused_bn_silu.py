"""Training-mode BatchNorm + SiLU in one CPU kernel for bfloat16 channels-last tensors.

PyTorch runs BatchNorm and SiLU as separate passes over memory, forward and backward; on the CPU they
took about 45 % of a YOLOX-nano bf16 training step. ``kernels/bn_silu_bf16.c`` does each direction in
two passes and recomputes the BatchNorm output in the backward pass instead of storing it. Where the
kernels cannot run (``cpu_kernels``), PyTorch's modules are used.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .cpu_kernels import load_kernels


def fused_bn_silu_applies(x: torch.Tensor, bn: nn.Module) -> bool:
    """True when ``silu(bn(x))`` can run in the fused kernel: a training-mode BatchNorm2d with running
    statistics and a fixed momentum, a bf16 channels-last CPU input that autograd needs gradients for."""
    if not (isinstance(bn, nn.BatchNorm2d) and bn.training and bn.affine and bn.track_running_stats):
        return False
    if bn.momentum is None or bn.running_mean is None or bn.running_var is None:
        return False
    if x.device.type != "cpu" or x.dtype != torch.bfloat16 or x.dim() != 4:
        return False
    if not (torch.is_grad_enabled() and x.requires_grad) or x.numel() <= x.shape[1]:
        return False  # a single value per channel: let PyTorch raise its own error
    params = (bn.weight, bn.bias, bn.running_mean, bn.running_var)
    if any(t.dtype != torch.float32 or not t.is_contiguous() for t in params):
        return False
    return x.is_contiguous(memory_format=torch.channels_last) and load_kernels() is not None


def fused_bn_silu(x: torch.Tensor, bn: nn.Module) -> torch.Tensor:
    """``silu(bn(x))`` in training mode, updating ``bn``'s running statistics like BatchNorm2d does.

    Call only where ``fused_bn_silu_applies(x, bn)``; x: [N, C, H, W] bf16, channels last. Forward hooks
    on ``bn`` do not run here.
    """
    assert isinstance(bn, nn.BatchNorm2d) and bn.running_mean is not None and bn.running_var is not None
    assert bn.momentum is not None
    if bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
    out: torch.Tensor = BatchNormSiLUBF16.apply(
        x, bn.weight, bn.bias, bn.running_mean, bn.running_var, float(bn.momentum), float(bn.eps)
    )
    return out


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def _channels_last_row_stride(t: torch.Tensor) -> int | None:
    """The distance between pixels (elements) when ``t`` [N, C, H, W] is channels last with rows of C
    values, possibly a channel slice of a wider tensor; None for any other layout."""
    n, c, h, w = t.shape
    sn, sc, sh, sw = t.stride()
    if min(n, c, h, w) < 2 or sc != 1 or sw < c:
        return None
    return sw if (sh == w * sw and sn == h * w * sw) else None


class BatchNormSiLUBF16(torch.autograd.Function):
    """Training-mode BatchNorm followed by SiLU, forward and backward in the fused kernel."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        x: torch.Tensor,
        weight: torch.Tensor,
        bias: torch.Tensor,
        running_mean: torch.Tensor,
        running_var: torch.Tensor,
        momentum: float,
        eps: float,
    ) -> torch.Tensor:
        lib = load_kernels()
        assert lib is not None
        n, c, h, w = x.shape
        z = torch.empty_like(x, memory_format=torch.channels_last)  # [N, C, H, W] bf16
        mean = torch.empty(c, dtype=torch.float32)
        invstd = torch.empty(c, dtype=torch.float32)
        rc = lib.bn_silu_forward(
            _ptr(x), _ptr(z), n * h * w, c, _ptr(weight), _ptr(bias), eps, momentum,
            _ptr(running_mean), _ptr(running_var), _ptr(mean), _ptr(invstd), torch.get_num_threads(),
        )
        if rc != 0:
            raise MemoryError(f"fused BatchNorm+SiLU forward ran out of memory for an input of shape {tuple(x.shape)}")
        ctx.save_for_backward(x, weight, bias, mean, invstd)
        return z

    @staticmethod
    def backward(ctx: Any, grad_z: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # type: ignore[override]
        lib = load_kernels()
        assert lib is not None
        x, weight, bias, mean, invstd = ctx.saved_tensors
        n, c, h, w = x.shape
        grad_z = grad_z.to(torch.bfloat16)
        row_stride = _channels_last_row_stride(grad_z)
        if row_stride is None:
            grad_z = grad_z.contiguous(memory_format=torch.channels_last)
            row_stride = c
        grad_x = torch.empty_like(x, memory_format=torch.channels_last)
        grad_weight = torch.empty(c, dtype=torch.float32)
        grad_bias = torch.empty(c, dtype=torch.float32)
        rc = lib.bn_silu_backward(
            _ptr(x), _ptr(grad_z), row_stride, _ptr(grad_x), n * h * w, c, _ptr(weight), _ptr(bias), _ptr(mean),
            _ptr(invstd), _ptr(grad_weight), _ptr(grad_bias), torch.get_num_threads(),
        )
        if rc != 0:
            raise MemoryError(f"fused BatchNorm+SiLU backward ran out of memory for an input of shape {tuple(x.shape)}")
        return grad_x, grad_weight, grad_bias, None, None, None, None
