"""Box losses (IoU, GIoU, DIoU, CIoU and the paper's LogPolar IoU) and the YOLOX head loss.

All boxes are xyxy in input-image pixels (origin top-left, x right, y down). Every loss here is
computed in float32, also when called inside an autocast region.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.ops import complete_box_iou_loss, distance_box_iou_loss, generalized_box_iou_loss

from activescrew.detection.assigner import SimOTAAssigner, pad_targets
from activescrew.detection.types import HeadOutputs, Target

BoxLossKind = Literal["iou", "giou", "diou", "ciou", "logpolar"]
Radial = Literal["log", "linear"]
BOX_LOSS_KINDS: tuple[str, ...] = ("iou", "giou", "diou", "ciou", "logpolar")

# The pole of the log-polar frame sits POLE_SHIFT_PX outside the image's top-left corner (and points
# left/above the image are clamped onto its edges), so a point at the image origin has radius
# sqrt(2) px, a defined angle (pi/4) and finite gradients. It moves theta by at most 1/r rad.
POLE_SHIFT_PX = 1.0
# Added to c_lp^2 (and the CIoU denominators) so a degenerate enclosing box cannot divide by zero;
# the same value torchvision uses for CIoU/DIoU.
EPS = 1e-7


def elementwise_iou(a_xyxy: Tensor, b_xyxy: Tensor) -> Tensor:
    """IoU of each pair (a[i], b[i]) of xyxy boxes -> [N]; 0 for disjoint boxes."""
    lt = torch.maximum(a_xyxy[:, :2], b_xyxy[:, :2])
    rb = torch.minimum(a_xyxy[:, 2:], b_xyxy[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=1)
    area_a = (a_xyxy[:, 2:] - a_xyxy[:, :2]).prod(dim=1)
    area_b = (b_xyxy[:, 2:] - b_xyxy[:, :2]).prod(dim=1)
    return inter / (area_a + area_b - inter + 1e-16)


def to_polar(points_xy: Tensor, radial: Radial = "log") -> Tensor:
    """Polar (rho, theta) of image points [..., 2] (px) about the image's top-left corner.

    theta in [0, pi/2] (0 along +x, pi/2 along +y, Eq. 39); rho is the radius in px for
    ``radial="linear"`` (Eq. 38 as printed) or its natural log for ``radial="log"``. See
    ``POLE_SHIFT_PX`` for how the origin itself is handled.
    """
    p = points_xy.clamp(min=0.0) + POLE_SHIFT_PX
    r2 = p[..., 0] ** 2 + p[..., 1] ** 2
    # x^2 + y^2 overflows float32 beyond ~1.3e19 px (a diverging box); hypot does not. Only those points
    # take hypot, so every other value and gradient stays bit-identical to the plain formula.
    r = torch.where(torch.isfinite(r2), torch.sqrt(r2), torch.hypot(p[..., 0], p[..., 1]))
    rho = torch.log(r) if radial == "log" else r
    theta = torch.atan2(p[..., 1], p[..., 0])
    return torch.stack([rho, theta], dim=-1)


def _aspect_term(pred_xyxy: Tensor, target_xyxy: Tensor, iou: Tensor) -> Tensor:
    """CIoU's alpha * v with v = 4/pi^2 (atan(w_gt/h_gt) - atan(w/h))^2 and alpha held constant."""
    w_p = pred_xyxy[:, 2] - pred_xyxy[:, 0]
    h_p = pred_xyxy[:, 3] - pred_xyxy[:, 1]
    w_t = target_xyxy[:, 2] - target_xyxy[:, 0]
    h_t = target_xyxy[:, 3] - target_xyxy[:, 1]
    v = (4.0 / math.pi**2) * (torch.atan(w_t / (h_t + EPS)) - torch.atan(w_p / (h_p + EPS))) ** 2
    with torch.no_grad():
        alpha = v / (1.0 - iou + v + EPS)
    return alpha * v


def logpolar_iou(pred_xyxy: Tensor, target_xyxy: Tensor, radial: Radial = "log") -> Tensor:
    """The paper's LogPolar IoU (Eq. 38-44) of each pair -> [N].

    LogPolarIoU = IoU - rho_lp^2 / c_lp^2 - alpha * v, where rho_lp is the distance
    |(d rho, d theta)| between the two box centres in polar coordinates about the image origin and
    c_lp the same distance between the enclosing box's top-left and bottom-right corners.
    The aspect term follows the CIoU paper (Zheng et al. 2020): the paper's Eq. 35/44 print
    "+ alpha v" and Eq. 36 omits the square in v; both are typos against CIoU, so we subtract alpha*v
    with the squared arctan difference, and hold alpha constant in the gradient as CIoU does.
    Unlike the Cartesian ratio, rho_lp^2 / c_lp^2 is not bounded by 1 (theta is extreme at the other
    two corners of the enclosing box), so the value can fall below -1.
    """
    iou = elementwise_iou(pred_xyxy, target_xyxy)
    c_pred = (pred_xyxy[:, :2] + pred_xyxy[:, 2:]) / 2
    c_tgt = (target_xyxy[:, :2] + target_xyxy[:, 2:]) / 2
    enc_lt = torch.minimum(pred_xyxy[:, :2], target_xyxy[:, :2])
    enc_rb = torch.maximum(pred_xyxy[:, 2:], target_xyxy[:, 2:])
    d_centre = to_polar(c_pred, radial) - to_polar(c_tgt, radial)
    d_corner = to_polar(enc_rb, radial) - to_polar(enc_lt, radial)
    rho2 = (d_centre**2).sum(dim=1)
    c2 = (d_corner**2).sum(dim=1) + EPS
    return iou - rho2 / c2 - _aspect_term(pred_xyxy, target_xyxy, iou)


def box_loss(pred_xyxy: Tensor, target_xyxy: Tensor, kind: str = "logpolar", radial: Radial = "log") -> Tensor:
    """Per-pair box regression loss [N] for xyxy boxes in px.

    ``iou``: 1 - IoU^2 (the YOLOX code's default, paper Eq. 31); ``giou``/``diou``/``ciou``:
    1 - the metric (torchvision.ops); ``logpolar``: 1 - LogPolarIoU (see :func:`logpolar_iou`).
    """
    pred = pred_xyxy.float()
    target = target_xyxy.float()
    if kind == "iou":
        return 1.0 - elementwise_iou(pred, target) ** 2
    if kind == "giou":
        return generalized_box_iou_loss(pred, target, reduction="none")
    if kind == "diou":
        return distance_box_iou_loss(pred, target, reduction="none", eps=EPS)
    if kind == "ciou":
        # torchvision divides by the heights without an epsilon: a zero-height box gives a NaN gradient
        # (and a NaN loss if it is also zero-width), and so does a height so small that w / h^2 overflows
        # (1e-36 px). Pairs with a height below EPS take the same formula with EPS added to the heights
        # (`_aspect_term`); torchvision sees a stand-in for them, so all others are unchanged.
        flat = ((pred[:, 3] - pred[:, 1]) < EPS) | ((target[:, 3] - target[:, 1]) < EPS)
        unit = pred.new_tensor([0.0, 0.0, 1.0, 1.0])
        tv = complete_box_iou_loss(torch.where(flat[:, None], unit, pred), torch.where(flat[:, None], unit, target),
                                   reduction="none", eps=EPS)
        guarded = distance_box_iou_loss(pred, target, reduction="none", eps=EPS) + _aspect_term(
            pred, target, elementwise_iou(pred, target))
        return torch.where(flat, guarded, tv)
    if kind == "logpolar":
        if radial not in ("log", "linear"):
            raise ValueError(f"radial must be 'log' or 'linear', got {radial!r}")
        return 1.0 - logpolar_iou(pred, target, radial)
    raise ValueError(f"unknown box loss kind {kind!r}; choose one of {BOX_LOSS_KINDS}")


def cxcywh_to_xyxy(boxes: Tensor) -> Tensor:
    """[..., 4] (cx, cy, w, h) -> (x1, y1, x2, y2)."""
    half = boxes[..., 2:] / 2
    return torch.cat([boxes[..., :2] - half, boxes[..., :2] + half], dim=-1)


class YOLOXLoss(nn.Module):
    """YOLOX training loss: SimOTA assignment, BCE on cls and obj, weighted box loss, optional L1.

    Follows the official implementation: the obj target is 1 on SimOTA foreground anchors and 0
    elsewhere (the IoU-awareness sits in the cls target, one-hot * IoU of the matched prediction);
    every term is summed and divided by the number of foreground anchors (at least 1), and
    ``total_loss = box_weight * box + obj + cls + l1``. The returned ``box_loss`` already includes
    ``box_weight``; ``num_fg`` is foreground anchors per ground-truth box (as YOLOX logs it).
    """

    def __init__(
        self,
        num_classes: int,
        box_loss_kind: str = "logpolar",
        radial: Radial = "log",
        use_l1: bool = False,
        box_weight: float = 5.0,
        assigner: SimOTAAssigner | None = None,
    ) -> None:
        super().__init__()
        if box_loss_kind not in BOX_LOSS_KINDS:
            raise ValueError(f"unknown box loss kind {box_loss_kind!r}; choose one of {BOX_LOSS_KINDS}")
        self.num_classes = num_classes
        self.box_loss_kind = box_loss_kind
        self.radial: Radial = radial
        self.use_l1 = use_l1
        self.box_weight = box_weight
        self.assigner = assigner or SimOTAAssigner()

    def forward(self, head_outputs: HeadOutputs, targets: list[Target]) -> dict[str, Tensor]:
        device = head_outputs.boxes_cxcywh.device
        with torch.autocast(device_type=device.type, enabled=False):
            return self._forward_fp32(head_outputs, targets)

    def _forward_fp32(self, ho: HeadOutputs, targets: list[Target]) -> dict[str, Tensor]:
        boxes = ho.boxes_cxcywh.float()
        obj = ho.objectness_logits.float()
        cls = ho.class_logits.float()
        strides = ho.strides.float().to(boxes.device)
        grid = ho.grid_xy.float().to(boxes.device)
        gt_boxes, gt_labels, gt_valid = pad_targets(targets, boxes.device)
        assign = self.assigner(
            boxes, obj, cls, grid, strides, gt_boxes, gt_labels, gt_valid, self.num_classes
        )
        fg = assign.fg_mask  # [B, A]
        num_fg = max(float(fg.sum().item()), 1.0)
        num_gts = max(float(gt_valid.sum().item()), 1.0)
        b_idx, a_idx = fg.nonzero(as_tuple=True)
        g_idx = assign.matched_gt[b_idx, a_idx]
        tgt_xyxy = gt_boxes[b_idx, g_idx]
        pred_xyxy = cxcywh_to_xyxy(boxes[b_idx, a_idx])

        loss_box = box_loss(pred_xyxy, tgt_xyxy, self.box_loss_kind, self.radial).sum() / num_fg
        loss_obj = F.binary_cross_entropy_with_logits(obj, fg.float(), reduction="sum") / num_fg
        cls_target = F.one_hot(gt_labels[b_idx, g_idx], self.num_classes).float()
        cls_target = cls_target * assign.matched_iou[b_idx, a_idx].unsqueeze(-1)
        loss_cls = F.binary_cross_entropy_with_logits(cls[b_idx, a_idx], cls_target, reduction="sum") / num_fg
        if self.use_l1:
            s = strides[a_idx].unsqueeze(-1)
            tgt_cxcywh = torch.cat(
                [(tgt_xyxy[:, :2] + tgt_xyxy[:, 2:]) / 2, tgt_xyxy[:, 2:] - tgt_xyxy[:, :2]], dim=1
            )
            l1_target = torch.cat(
                [tgt_cxcywh[:, :2] / s - grid[a_idx], torch.log(tgt_cxcywh[:, 2:] / s + 1e-8)], dim=1
            )
            loss_l1 = F.l1_loss(ho.raw_regression.float()[b_idx, a_idx], l1_target, reduction="sum") / num_fg
        else:
            loss_l1 = boxes.new_zeros(())
        weighted_box = self.box_weight * loss_box
        total = weighted_box + loss_obj + loss_cls + loss_l1
        return {
            "total_loss": total,
            "box_loss": weighted_box,
            "obj_loss": loss_obj,
            "cls_loss": loss_cls,
            "l1_loss": loss_l1,
            "num_fg": boxes.new_tensor(float(fg.sum().item()) / num_gts),
        }
