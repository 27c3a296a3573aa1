"""Necks: PAFPN (YOLOX-Nano..X) and the YOLOv3 FPN used with Darknet-53."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from activescrew.detection.models.darknet import CSPDarknet, Darknet53
from activescrew.detection.models.network_blocks import Activation, ConvBNAct, CSPLayer, make_conv


def _up2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="nearest")


class PAFPN(nn.Module):
    """CSPDarknet + top-down and bottom-up path aggregation.

    Outputs strides 8, 16, 32 with 256, 512, 1024 times ``width`` channels.
    """

    def __init__(self, depth: float, width: float, depthwise: bool = False, act: Activation = "silu") -> None:
        super().__init__()
        self.backbone = CSPDarknet(depth, width, depthwise=depthwise, act=act)
        c3, c4, c5 = (int(ch * width) for ch in (256, 512, 1024))
        n = round(3 * depth)
        self.lateral_conv0 = ConvBNAct(c5, c4, 1, 1, act=act)
        self.C3_p4 = CSPLayer(2 * c4, c4, n, False, depthwise=depthwise, act=act)
        self.reduce_conv1 = ConvBNAct(c4, c3, 1, 1, act=act)
        self.C3_p3 = CSPLayer(2 * c3, c3, n, False, depthwise=depthwise, act=act)
        self.bu_conv2 = make_conv(c3, c3, 3, 2, depthwise, act)
        self.C3_n3 = CSPLayer(2 * c3, c4, n, False, depthwise=depthwise, act=act)
        self.bu_conv1 = make_conv(c4, c4, 3, 2, depthwise, act)
        self.C3_n4 = CSPLayer(2 * c4, c5, n, False, depthwise=depthwise, act=act)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x3, x4, x5 = self.backbone(x)
        top5 = self.lateral_conv0(x5)
        p4 = self.C3_p4(torch.cat([_up2(top5), x4], 1))
        top4 = self.reduce_conv1(p4)
        out3 = self.C3_p3(torch.cat([_up2(top4), x3], 1))
        out4 = self.C3_n3(torch.cat([self.bu_conv2(out3), top4], 1))
        out5 = self.C3_n4(torch.cat([self.bu_conv1(out4), top5], 1))
        return out3, out4, out5


class YOLOFPN(nn.Module):
    """Darknet-53 + the YOLOv3 top-down FPN; outputs strides 8, 16, 32 with 128, 256, 512 channels."""

    def __init__(self) -> None:
        super().__init__()
        self.backbone = Darknet53()
        self.out1_cbl = ConvBNAct(512, 256, 1, 1, act="lrelu")
        self.out1 = self._embedding(512 + 256, 256, 512)
        self.out2_cbl = ConvBNAct(256, 128, 1, 1, act="lrelu")
        self.out2 = self._embedding(256 + 128, 128, 256)

    @staticmethod
    def _embedding(in_ch: int, mid: int, wide: int) -> nn.Sequential:
        return nn.Sequential(
            ConvBNAct(in_ch, mid, 1, 1, act="lrelu"),
            ConvBNAct(mid, wide, 3, 1, act="lrelu"),
            ConvBNAct(wide, mid, 1, 1, act="lrelu"),
            ConvBNAct(mid, wide, 3, 1, act="lrelu"),
            ConvBNAct(wide, mid, 1, 1, act="lrelu"),
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x3, x4, x5 = self.backbone(x)
        out4 = self.out1(torch.cat([_up2(self.out1_cbl(x5)), x4], 1))
        out3 = self.out2(torch.cat([_up2(self.out2_cbl(out4)), x3], 1))
        return out3, out4, x5
