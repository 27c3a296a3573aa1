"""The YOLOX detector module: neck (with its backbone) + decoupled head."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn

from activescrew.detection.models.head import YOLOXHead
from activescrew.detection.types import HeadOutputs, Target

LossFn = Callable[[HeadOutputs, Sequence[Target]], dict[str, torch.Tensor]]


class YOLOX(nn.Module):
    """YOLOX with the official parameter layout (``backbone.backbone.*`` for the CSPDarknet/Darknet-53,
    ``backbone.*`` for the neck, ``head.*``).

    * eval mode, ``model(images)``: decoded ``[B, A, 5 + C]`` tensor, as the official implementation returns
      (cx, cy, w, h in input pixels, sigmoid objectness, sigmoid class scores).
    * train mode, ``model(images, targets)``: ``self.loss_fn(head_outputs, targets)``, a dict with
      ``"total_loss"``; ``model(images)`` without targets returns the ``HeadOutputs``.

    ``images`` are ``[B, 3, H, W]`` float pixel values 0..255 (no normalisation), H and W multiples of 32.
    ``loss_fn`` is any callable (usually ``activescrew.detection.losses.YOLOXLoss``); it is kept out of the
    module tree so that it never enters the state dict; by default a ``YOLOXLoss(num_classes)`` is created
    on first use.
    """

    backbone: nn.Module
    head: YOLOXHead
    loss_fn: LossFn | None

    def __init__(
        self, backbone: nn.Module, head: YOLOXHead, name: str, loss_fn: LossFn | None = None
    ) -> None:
        super().__init__()
        self.backbone = backbone
        self.head = head
        self.name = name
        self.loss_fn = loss_fn

    def __setattr__(self, key: str, value: Any) -> None:
        if key == "loss_fn":
            # Not a registered submodule: a loss with buffers must not change the checkpoint layout.
            self.__dict__["loss_fn"] = value
            return
        super().__setattr__(key, value)

    @property
    def num_classes(self) -> int:
        return int(self.head.num_classes)

    def head_outputs(self, images: torch.Tensor) -> HeadOutputs:
        """Training-time head outputs regardless of the module's mode."""
        return self.head.head_outputs(self.backbone(images))

    def forward(
        self, images: torch.Tensor, targets: Sequence[Target] | None = None
    ) -> torch.Tensor | HeadOutputs | dict[str, torch.Tensor]:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be [B, 3, H, W], got shape {tuple(images.shape)}")
        if images.shape[-1] % 32 or images.shape[-2] % 32:
            raise ValueError(
                f"image height and width must be multiples of 32, got {tuple(images.shape[-2:])}"
            )
        feats = self.backbone(images)
        if not self.training:
            return self.head.decoded(feats)
        outputs = self.head.head_outputs(feats)
        if targets is None:
            return outputs
        if len(targets) != images.shape[0]:
            raise ValueError(f"got {len(targets)} targets for a batch of {images.shape[0]} images")
        if self.loss_fn is None:
            from activescrew.detection.losses import YOLOXLoss

            self.loss_fn = YOLOXLoss(self.num_classes)
        assert self.loss_fn is not None
        return self.loss_fn(outputs, targets)
