"""Building blocks of the YOLOX networks.

Attribute names (``conv``, ``bn``, ``dconv``, ``pconv``, ``conv1``..``conv3``, ``m``, ``layer1``/``layer2``)
follow the official Megvii checkpoints so that their state dicts load with ``strict=True``.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .cpu_kernels import load_kernels
from .fused_bn_silu import fused_bn_silu, fused_bn_silu_applies

Activation = Literal["silu", "relu", "lrelu"]

# The official models set these on every BatchNorm after construction (yolox/exp/yolox_base.py).
BN_EPS = 1e-3
BN_MOMENTUM = 0.03


class SiLU(nn.SiLU):
    """SiLU, in place only when autograd does not need its input.

    Autograd saves SiLU's input for the backward pass, so an in-place SiLU makes it clone that input
    first (about 5 % of a CPU training step); without gradients, in place is about 10 % faster.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.silu(x, inplace=not (torch.is_grad_enabled() and x.requires_grad))


def make_activation(name: Activation) -> nn.Module:
    """The activation used after each conv + BN."""
    if name == "silu":
        return SiLU()
    if name == "relu":
        return nn.ReLU(inplace=True)
    if name == "lrelu":
        return nn.LeakyReLU(0.1, inplace=True)
    raise ValueError(f"unknown activation {name!r}; expected 'silu', 'relu' or 'lrelu'")


class ConvBNAct(nn.Module):
    """Conv2d (no bias, 'same' padding) -> BatchNorm2d -> activation.

    When training in bf16 on an AVX-512 CPU with channels-last activations, BatchNorm + SiLU run in one
    fused kernel (``fused_bn_silu``); everywhere else they are PyTorch's modules.
    """

    def __init__(
        self, in_ch: int, out_ch: int, ksize: int, stride: int = 1, groups: int = 1, act: Activation = "silu"
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, ksize, stride, (ksize - 1) // 2, groups=groups, bias=False)
        self.bn: nn.Module = nn.BatchNorm2d(out_ch, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.act = make_activation(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv = self.conv
        if _is_strided_depthwise(conv) and _needs_bf16_cpu_backward(x, conv.weight):
            y = StridedDepthwiseConvBF16.apply(x.to(torch.bfloat16), conv.weight, conv.stride, conv.padding)
        else:
            y = conv(x)
        if isinstance(self.act, SiLU) and fused_bn_silu_applies(y, self.bn):
            return fused_bn_silu(y, self.bn)
        return self.act(self.bn(y))

    def fuse_(self) -> None:
        """Fold the (eval-mode) BatchNorm into the conv, in place; for inference copies only."""
        if isinstance(self.bn, nn.BatchNorm2d):
            self.conv = fuse_conv_bn_eval(self.conv, self.bn)
            self.bn = nn.Identity()


def _is_strided_depthwise(conv: nn.Conv2d) -> bool:
    return (conv.groups > 1 and conv.groups == conv.in_channels == conv.out_channels and conv.bias is None
            and max(conv.stride) > 1 and conv.dilation == (1, 1) and isinstance(conv.padding, tuple))


def _needs_bf16_cpu_backward(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """True when this conv runs in bfloat16 on the CPU and autograd will need its gradients."""
    if x.device.type != "cpu" or not torch.is_grad_enabled() or not (x.requires_grad or weight.requires_grad):
        return False
    if x.dtype == torch.bfloat16:
        return True
    return torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16


class StridedDepthwiseConvBF16(torch.autograd.Function):
    """A strided depthwise conv in bfloat16 whose input gradient is computed in float32.

    oneDNN's bfloat16 input-gradient kernel for strided depthwise convs is 10-30x slower on the CPU
    than its float32 one (and than the forward pass): 27 ms against 4 ms for a [8, 16, 208, 208]
    input, a sixth of a YOLOX-nano training step. The forward pass and the weight gradient stay in
    bfloat16 (oneDNN); the input gradient comes from our C kernel (``kernels/dwconv_bf16.c``, float32
    arithmetic on the bf16 values, no conversion passes) or, where it cannot run, from oneDNN's float32
    kernel, and is rounded to bfloat16 once either way.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, x: torch.Tensor, weight: torch.Tensor, stride: tuple[int, int], padding: tuple[int, int]
    ) -> torch.Tensor:
        w = weight.to(torch.bfloat16)
        ctx.save_for_backward(x, w)
        ctx.weight_dtype = weight.dtype
        ctx.conv_args = (list(stride), list(padding))
        with torch.autocast("cpu", enabled=False):
            return F.conv2d(x, w, None, stride, padding, 1, x.shape[1])

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # type: ignore[override]
        x, w = ctx.saved_tensors
        stride, padding = ctx.conv_args
        groups = x.shape[1]
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            grad_x = _depthwise_input_grad_kernel(grad_out, w, x.shape, stride, padding)
            if grad_x is None:
                like_x = torch.empty_like(x, dtype=torch.float32)  # only its shape and layout are used
                grad_x = torch.ops.aten.convolution_backward(
                    grad_out.float(), like_x, w.float(), None, stride, padding, [1, 1], False, [0, 0], groups,
                    [True, False, False],
                )[0].to(torch.bfloat16)
        if ctx.needs_input_grad[1]:
            grad_w = torch.ops.aten.convolution_backward(
                grad_out.to(torch.bfloat16), x, w, None, stride, padding, [1, 1], False, [0, 0], groups,
                [False, True, False],
            )[1].to(ctx.weight_dtype)
        return grad_x, grad_w, None, None


def _depthwise_input_grad_kernel(
    grad_out: torch.Tensor, w: torch.Tensor, x_shape: torch.Size, stride: list[int], padding: list[int]
) -> torch.Tensor | None:
    """The input gradient [N, C, H, W] (bf16, channels last) from our C kernel, float32 inside; None where
    the kernel cannot run here (then the float32 oneDNN route is taken)."""
    lib = load_kernels()
    if lib is None:
        return None
    n, c, h, width = x_shape
    k_h, k_w = w.shape[-2:]
    g = grad_out.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)  # [N, C, Ho, Wo]
    taps = w.float().reshape(c, k_h * k_w).t().contiguous()  # [k_h * k_w, C]
    grad_x = torch.empty((n, c, h, width), dtype=torch.bfloat16, memory_format=torch.channels_last)
    rc = lib.dwconv_input_grad(
        g.data_ptr(), taps.data_ptr(), grad_x.data_ptr(), n, c, h, width, g.shape[2], g.shape[3], k_h, k_w,
        stride[0], stride[1], padding[0], padding[1], torch.get_num_threads(),
    )
    if rc == -2:
        raise MemoryError(f"depthwise input gradient: out of memory for input {tuple(x_shape)}")
    if rc != 0:
        raise ValueError(f"depthwise input gradient: arguments out of range for input {tuple(x_shape)}, "
                         f"weight {tuple(w.shape)}, stride {stride}, padding {padding}")
    return grad_x


class DWConv(nn.Module):
    """Depthwise ksize x ksize conv followed by a pointwise 1x1 conv (both with BN + activation)."""

    def __init__(
        self, in_ch: int, out_ch: int, ksize: int, stride: int = 1, act: Activation = "silu"
    ) -> None:
        super().__init__()
        self.dconv = ConvBNAct(in_ch, in_ch, ksize, stride, groups=in_ch, act=act)
        self.pconv = ConvBNAct(in_ch, out_ch, 1, 1, act=act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pconv(self.dconv(x))


def make_conv(
    in_ch: int, out_ch: int, ksize: int, stride: int, depthwise: bool, act: Activation
) -> nn.Module:
    """A plain conv block or its depthwise-separable version (YOLOX-Nano)."""
    if depthwise:
        return DWConv(in_ch, out_ch, ksize, stride, act=act)
    return ConvBNAct(in_ch, out_ch, ksize, stride, act=act)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 conv, optional residual add (only when shapes agree)."""

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        shortcut: bool = True,
        expansion: float = 0.5,
        depthwise: bool = False,
        act: Activation = "silu",
    ) -> None:
        super().__init__()
        hidden = int(out_ch * expansion)
        self.conv1 = ConvBNAct(in_ch, hidden, 1, 1, act=act)
        self.conv2 = make_conv(hidden, out_ch, 3, 1, depthwise, act)
        self.use_add = shortcut and in_ch == out_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv2(self.conv1(x))
        return y + x if self.use_add else y


class ResLayer(nn.Module):
    """Darknet-53 residual unit: 1x1 halve, 3x3 restore, add (leaky ReLU)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.layer1 = ConvBNAct(channels, channels // 2, 1, 1, act="lrelu")
        self.layer2 = ConvBNAct(channels // 2, channels, 3, 1, act="lrelu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layer2(self.layer1(x))


class SPPBottleneck(nn.Module):
    """Spatial pyramid pooling (max-pools of size 5, 9, 13 concatenated with the input).

    Sizes that grow by a constant step (5, 9, 13: steps of 4) are computed as repeated max-pools of the
    first size (YOLOv5's SPPF): with stride 1 and -inf padding, pool9 = pool5 twice and pool13 = pool5
    three times exactly, for a fraction of the comparisons.
    """

    def __init__(
        self, in_ch: int, out_ch: int, kernel_sizes: tuple[int, ...] = (5, 9, 13), act: Activation = "silu"
    ) -> None:
        super().__init__()
        hidden = in_ch // 2
        self.conv1 = ConvBNAct(in_ch, hidden, 1, 1, act=act)
        self.m = nn.ModuleList([nn.MaxPool2d(k, stride=1, padding=k // 2) for k in kernel_sizes])
        self.conv2 = ConvBNAct(hidden * (len(kernel_sizes) + 1), out_ch, 1, 1, act=act)
        first = kernel_sizes[0] if kernel_sizes else 0
        chained = first % 2 == 1 and all(
            k == first + i * (first - 1) for i, k in enumerate(kernel_sizes)
        )
        self._chain_pool = nn.MaxPool2d(first, stride=1, padding=first // 2) if chained and first > 1 else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x)
        if self._chain_pool is None:
            return self.conv2(torch.cat([x, *(pool(x) for pool in self.m)], dim=1))
        pooled = [x]
        for _ in self.m:
            pooled.append(self._chain_pool(pooled[-1]))
        return self.conv2(torch.cat(pooled, dim=1))


class CSPLayer(nn.Module):
    """Cross-stage partial block (YOLOv5's C3): two 1x1 branches, n bottlenecks on one, 1x1 merge."""

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        n: int = 1,
        shortcut: bool = True,
        expansion: float = 0.5,
        depthwise: bool = False,
        act: Activation = "silu",
    ) -> None:
        super().__init__()
        hidden = int(out_ch * expansion)
        self.conv1 = ConvBNAct(in_ch, hidden, 1, 1, act=act)
        self.conv2 = ConvBNAct(in_ch, hidden, 1, 1, act=act)
        self.conv3 = ConvBNAct(2 * hidden, out_ch, 1, 1, act=act)
        self.m = nn.Sequential(
            *(Bottleneck(hidden, hidden, shortcut, 1.0, depthwise, act=act) for _ in range(n))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _can_stack(self.conv1, self.conv2):
            a, b = _stacked_conv_bn_act(x, self.conv1, self.conv2)
        else:
            a, b = self.conv1(x), self.conv2(x)
        return self.conv3(torch.cat((self.m(a), b), dim=1))


def _can_stack(first: ConvBNAct, second: ConvBNAct) -> bool:
    """Whether two 1x1 blocks on the same input can run as one (training-mode BatchNorms only, and not
    while the opt-in CPU kernels are on: those fuse each block's BatchNorm + SiLU on their own tested path)."""
    if load_kernels() is not None:
        return False
    convs = (first.conv, second.conv)
    if any(c.kernel_size != (1, 1) or c.stride != (1, 1) or c.groups != 1 or c.bias is not None for c in convs):
        return False
    bns = (first.bn, second.bn)
    if not all(
        isinstance(bn, nn.BatchNorm2d) and bn.training and bn.affine and bn.track_running_stats
        and bn.momentum is not None and bn.running_mean is not None for bn in bns
    ):
        return False
    a, b = bns
    return type(first.act) is type(second.act) and (a.eps, a.momentum) == (b.eps, b.momentum)  # type: ignore[union-attr]


def _stacked_conv_bn_act(x: torch.Tensor, first: ConvBNAct, second: ConvBNAct) -> tuple[torch.Tensor, torch.Tensor]:
    """``first(x), second(x)`` for two training-mode 1x1 blocks, as one conv over their stacked weights,
    one BatchNorm and one activation over the stacked channels, split at the end.

    BatchNorm works per channel, so this gives the same values and updates each block's running
    statistics as its own forward would; the input is read once, and autograd gets one input gradient
    instead of two to add (a CSP layer's two branches, about 2 % of a CPU training step).
    """
    bn1, bn2 = first.bn, second.bn
    assert isinstance(bn1, nn.BatchNorm2d) and isinstance(bn2, nn.BatchNorm2d)
    assert bn1.running_mean is not None and bn2.running_mean is not None
    assert bn1.running_var is not None and bn2.running_var is not None and bn1.momentum is not None
    split = first.conv.out_channels
    y = F.conv2d(x, torch.cat((first.conv.weight, second.conv.weight)))  # [B, C1 + C2, H, W]
    weight, bias = torch.cat((bn1.weight, bn2.weight)), torch.cat((bn1.bias, bn2.bias))
    running_mean = torch.cat((bn1.running_mean, bn2.running_mean))
    running_var = torch.cat((bn1.running_var, bn2.running_var))
    y = first.act(F.batch_norm(y, running_mean, running_var, weight, bias, True, bn1.momentum, bn1.eps))
    with torch.no_grad():
        for bn, mean, var in zip(
            (bn1, bn2), running_mean.split(split), running_var.split(split), strict=True
        ):
            bn.running_mean.copy_(mean)  # type: ignore[union-attr]
            bn.running_var.copy_(var)  # type: ignore[union-attr]
            if bn.num_batches_tracked is not None:
                bn.num_batches_tracked.add_(1)
    a, b = y.split(split, dim=1)
    return a, b


class Focus(nn.Module):
    """Space-to-depth (2x2 pixel blocks into channels) followed by a conv."""

    def __init__(
        self, in_ch: int, out_ch: int, ksize: int = 1, stride: int = 1, act: Activation = "silu"
    ) -> None:
        super().__init__()
        self.conv = ConvBNAct(in_ch * 4, out_ch, ksize, stride, act=act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Channel order (top-left, bottom-left, top-right, bottom-right) is what the official weights expect.
        x = torch.cat((x[..., ::2, ::2], x[..., 1::2, ::2], x[..., ::2, 1::2], x[..., 1::2, 1::2]), dim=1)
        return self.conv(x)
