"""The decoupled YOLOX head: per FPN level a 1x1 stem, then a class branch and a box/objectness branch."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from activescrew.detection.models.network_blocks import Activation, ConvBNAct, make_conv
from activescrew.detection.types import HeadOutputs

PRIOR_PROB = 0.01  # initial sigmoid output of the class and objectness predictions (focal-loss prior)


def _fill_bias(conv: nn.Conv2d, prior_prob: float) -> None:
    if conv.bias is None:
        raise ValueError("prediction conv has no bias")
    nn.init.constant_(conv.bias, -math.log((1 - prior_prob) / prior_prob))


class YOLOXHead(nn.Module):
    """Anchor-free decoupled head over strides 8, 16, 32.

    Per anchor (grid cell) it predicts (dx, dy, log w, log h) in units of the level's stride, an objectness
    logit and ``num_classes`` class logits. Decoded boxes are ``cx = (dx + grid_x) * stride`` and
    ``w = exp(log w) * stride`` in input-image pixels; decoding always runs in float32.
    """

    def __init__(
        self,
        num_classes: int,
        width: float = 1.0,
        strides: Sequence[int] = (8, 16, 32),
        in_channels: Sequence[int] = (256, 512, 1024),
        act: Activation = "silu",
        depthwise: bool = False,
    ) -> None:
        super().__init__()
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        self.num_classes = num_classes
        self.strides = tuple(int(s) for s in strides)
        hidden = int(256 * width)
        self.stems = nn.ModuleList()
        self.cls_convs = nn.ModuleList()
        self.reg_convs = nn.ModuleList()
        self.cls_preds = nn.ModuleList()
        self.reg_preds = nn.ModuleList()
        self.obj_preds = nn.ModuleList()
        for ch in in_channels:
            self.stems.append(ConvBNAct(int(ch * width), hidden, 1, 1, act=act))
            self.cls_convs.append(
                nn.Sequential(
                    make_conv(hidden, hidden, 3, 1, depthwise, act),
                    make_conv(hidden, hidden, 3, 1, depthwise, act),
                )
            )
            self.reg_convs.append(
                nn.Sequential(
                    make_conv(hidden, hidden, 3, 1, depthwise, act),
                    make_conv(hidden, hidden, 3, 1, depthwise, act),
                )
            )
            self.cls_preds.append(nn.Conv2d(hidden, num_classes, 1))
            self.reg_preds.append(nn.Conv2d(hidden, 4, 1))
            self.obj_preds.append(nn.Conv2d(hidden, 1, 1))
        self.initialize_biases()

    @staticmethod
    def _convs(modules: nn.ModuleList) -> list[nn.Conv2d]:
        return [m for m in modules if isinstance(m, nn.Conv2d)]

    def initialize_biases(self, prior_prob: float = PRIOR_PROB) -> None:
        """Set class and objectness biases so that their initial sigmoid is ``prior_prob``."""
        self.reset_class_biases(prior_prob)
        for conv in self._convs(self.obj_preds):
            _fill_bias(conv, prior_prob)

    def reset_class_biases(self, prior_prob: float = PRIOR_PROB) -> None:
        for conv in self._convs(self.cls_preds):
            _fill_bias(conv, prior_prob)

    def reinitialize_class_predictions(self, num_classes: int) -> None:
        """Replace the class-prediction convs (fresh default init, prior bias) for ``num_classes`` classes."""
        self.num_classes = num_classes
        new = nn.ModuleList()
        for old in self._convs(self.cls_preds):
            conv = nn.Conv2d(old.in_channels, num_classes, 1)
            new.append(conv.to(device=old.weight.device, dtype=old.weight.dtype))
        self.cls_preds = new
        self.reset_class_biases()

    def _raw(
        self, feats: Sequence[torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[tuple[int, int]]]:
        """Run the branches; returns reg [B, 4, A], obj [B, 1, A], cls [B, C, A] and each level's (h, w)."""
        regs, objs, clss, sizes = [], [], [], []
        for k, x in enumerate(feats):
            x = self.stems[k](x)
            cls_out = self.cls_preds[k](self.cls_convs[k](x))
            reg_feat = self.reg_convs[k](x)
            regs.append(self.reg_preds[k](reg_feat).flatten(2))
            objs.append(self.obj_preds[k](reg_feat).flatten(2))
            clss.append(cls_out.flatten(2))
            sizes.append((int(x.shape[-2]), int(x.shape[-1])))
        return torch.cat(regs, 2), torch.cat(objs, 2), torch.cat(clss, 2), sizes

    def anchor_grid(
        self, sizes: Sequence[tuple[int, int]], device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Grid cell indices [A, 2] (x, y) and strides [A] (px), float32, in the head's anchor order."""
        grids, strides = [], []
        for (h, w), stride in zip(sizes, self.strides, strict=True):
            yv, xv = torch.meshgrid(
                torch.arange(h, device=device, dtype=torch.float32),
                torch.arange(w, device=device, dtype=torch.float32),
                indexing="ij",
            )
            grids.append(torch.stack((xv, yv), 2).reshape(-1, 2))
            strides.append(torch.full((h * w,), float(stride), device=device, dtype=torch.float32))
        return torch.cat(grids, 0), torch.cat(strides, 0)

    def head_outputs(self, feats: Sequence[torch.Tensor]) -> HeadOutputs:
        """Training-time outputs (logits and float32 decoded boxes), see ``HeadOutputs``."""
        reg, obj, cls, sizes = self._raw(feats)
        grid, stride = self.anchor_grid(sizes, reg.device)
        raw = reg.float().permute(0, 2, 1)
        s = stride[:, None]
        boxes = torch.cat([(raw[..., :2] + grid) * s, torch.exp(raw[..., 2:4]) * s], dim=-1)
        return HeadOutputs(
            boxes_cxcywh=boxes,
            objectness_logits=obj.float()[:, 0, :],
            class_logits=cls.float().permute(0, 2, 1),
            raw_regression=raw,
            grid_xy=grid,
            strides=stride,
        )

    def decoded(self, feats: Sequence[torch.Tensor]) -> torch.Tensor:
        """Inference output [B, A, 5 + C]: cx, cy, w, h (input px), sigmoid(obj), sigmoid(cls), float32."""
        reg, obj, cls, sizes = self._raw(feats)
        grid, stride = self.anchor_grid(sizes, reg.device)
        out = torch.cat([reg, obj, cls], 1).float().permute(0, 2, 1)
        s = stride[:, None]
        return torch.cat(
            [(out[..., :2] + grid) * s, torch.exp(out[..., 2:4]) * s, torch.sigmoid(out[..., 4:])], dim=-1
        )

    def forward(self, feats: Sequence[torch.Tensor]) -> torch.Tensor | HeadOutputs:
        return self.head_outputs(feats) if self.training else self.decoded(feats)
