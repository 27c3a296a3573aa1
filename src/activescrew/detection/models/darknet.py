"""Backbones: CSPDarknet (YOLOX-Nano..X) and Darknet-53 (YOLOX-Darknet53, paper section 2.2.3)."""

from __future__ import annotations

import torch
from torch import nn

from activescrew.detection.models.network_blocks import (
    Activation,
    ConvBNAct,
    CSPLayer,
    Focus,
    ResLayer,
    SPPBottleneck,
    make_conv,
)


class CSPDarknet(nn.Module):
    """CSPDarknet; returns the stride 8, 16 and 32 features (dark3, dark4, dark5).

    Channels of the outputs are 256, 512, 1024 times ``width``.
    """

    def __init__(self, depth: float, width: float, depthwise: bool = False, act: Activation = "silu") -> None:
        super().__init__()
        c = int(width * 64)
        n = max(round(depth * 3), 1)
        self.stem = Focus(3, c, ksize=3, act=act)
        self.dark2 = nn.Sequential(
            make_conv(c, 2 * c, 3, 2, depthwise, act),
            CSPLayer(2 * c, 2 * c, n=n, depthwise=depthwise, act=act),
        )
        self.dark3 = nn.Sequential(
            make_conv(2 * c, 4 * c, 3, 2, depthwise, act),
            CSPLayer(4 * c, 4 * c, n=3 * n, depthwise=depthwise, act=act),
        )
        self.dark4 = nn.Sequential(
            make_conv(4 * c, 8 * c, 3, 2, depthwise, act),
            CSPLayer(8 * c, 8 * c, n=3 * n, depthwise=depthwise, act=act),
        )
        self.dark5 = nn.Sequential(
            make_conv(8 * c, 16 * c, 3, 2, depthwise, act),
            SPPBottleneck(16 * c, 16 * c, act=act),
            CSPLayer(16 * c, 16 * c, n=n, shortcut=False, depthwise=depthwise, act=act),
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.dark2(self.stem(x))
        c3 = self.dark3(x)
        c4 = self.dark4(c3)
        c5 = self.dark5(c4)
        return c3, c4, c5


def _stage(in_ch: int, num_blocks: int, stride: int) -> list[nn.Module]:
    """A stride-2 3x3 conv doubling the channels, then ``num_blocks`` residual units."""
    return [
        ConvBNAct(in_ch, 2 * in_ch, 3, stride, act="lrelu"),
        *(ResLayer(2 * in_ch) for _ in range(num_blocks)),
    ]


def _spp_block(in_ch: int, mid: int, out: int) -> list[nn.Module]:
    # Flattened into dark5 (keys dark5.5..dark5.9), as in the official checkpoints.
    return [
        ConvBNAct(in_ch, mid, 1, 1, act="lrelu"),
        ConvBNAct(mid, out, 3, 1, act="lrelu"),
        SPPBottleneck(out, mid, act="lrelu"),
        ConvBNAct(mid, out, 3, 1, act="lrelu"),
        ConvBNAct(out, mid, 1, 1, act="lrelu"),
    ]


class Darknet53(nn.Module):
    """Darknet-53 with an SPP block on dark5; outputs dark3 (256 ch), dark4 (512 ch), dark5 (512 ch)."""

    blocks = (2, 8, 8, 4)  # residual units in dark2..dark5

    def __init__(self, stem_channels: int = 32) -> None:
        super().__init__()
        c = stem_channels
        self.stem = nn.Sequential(ConvBNAct(3, c, 3, 1, act="lrelu"), *_stage(c, 1, 2))
        c *= 2
        self.dark2 = nn.Sequential(*_stage(c, self.blocks[0], 2))
        c *= 2
        self.dark3 = nn.Sequential(*_stage(c, self.blocks[1], 2))
        c *= 2
        self.dark4 = nn.Sequential(*_stage(c, self.blocks[2], 2))
        c *= 2
        self.dark5 = nn.Sequential(*_stage(c, self.blocks[3], 2), *_spp_block(2 * c, c, 2 * c))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.dark2(self.stem(x))
        c3 = self.dark3(x)
        c4 = self.dark4(c3)
        c5 = self.dark5(c4)
        return c3, c4, c5
