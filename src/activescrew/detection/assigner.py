"""SimOTA label assignment (YOLOX), vectorised over the batch with padded ground truth.

Boxes are in input-image pixels. For each ground-truth box g and anchor a:

* centre prior: candidate anchors are those whose cell centre lies inside g or within
  ``center_radius`` strides of g's centre (``use_box_prior=True``, the YOLOX paper/0.1 code with
  radius 2.5), or only within the radius (``use_box_prior=False``, YOLOX >= 0.3 with radius 1.5,
  which is what the reference package ``pixeltable-yolox`` does);
* cost = BCE(sqrt(sigmoid(cls) * sigmoid(obj)), one-hot) + 3 * (-log IoU) + ``outside_cost`` where
  the anchor is outside the centre region (outside "in box and in centre" with the box prior);
* dynamic k = clamp(int(sum of the 10 largest IoUs of g over candidates), min=1); each g takes its k
  cheapest anchors; an anchor taken by several g keeps the one of least cost (over all g, as YOLOX).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torchvision.ops import box_iou

from activescrew.detection.types import Target


@dataclass
class Assignment:
    """Result of SimOTA for a batch (A anchors, G padded ground-truth slots)."""

    fg_mask: Tensor  # [B, A] bool, anchor is foreground
    matched_gt: Tensor  # [B, A] int64 index into the padded gts (valid where fg_mask)
    matched_iou: Tensor  # [B, A] IoU of the prediction with its matched gt (0 where background)


def pad_targets(targets: list[Target], device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """Stack per-image targets into padded ([B, G, 4] xyxy, [B, G] labels, [B, G] valid) tensors."""
    g_max = max([int(t["boxes"].shape[0]) for t in targets] + [1])
    b = len(targets)
    boxes = torch.zeros((b, g_max, 4), dtype=torch.float32, device=device)
    labels = torch.zeros((b, g_max), dtype=torch.int64, device=device)
    valid = torch.zeros((b, g_max), dtype=torch.bool, device=device)
    for i, t in enumerate(targets):
        n = int(t["boxes"].shape[0])
        if n:
            boxes[i, :n] = t["boxes"].to(device=device, dtype=torch.float32)
            labels[i, :n] = t["labels"].to(device=device, dtype=torch.int64)
            valid[i, :n] = True
    return boxes, labels, valid


class SimOTAAssigner:
    """SimOTA; see the module docstring. Defaults follow the brief/YOLOX paper (box prior, 2.5, 1e5)."""

    def __init__(
        self,
        center_radius: float = 2.5,
        use_box_prior: bool = True,
        outside_cost: float = 1e5,
        iou_weight: float = 3.0,
        topk_candidates: int = 10,
    ) -> None:
        self.center_radius = center_radius
        self.use_box_prior = use_box_prior
        self.outside_cost = outside_cost
        self.iou_weight = iou_weight
        self.topk_candidates = topk_candidates

    @torch.no_grad()
    def __call__(
        self,
        pred_cxcywh: Tensor,
        obj_logits: Tensor,
        cls_logits: Tensor,
        grid_xy: Tensor,
        strides: Tensor,
        gt_xyxy: Tensor,
        gt_labels: Tensor,
        gt_valid: Tensor,
        num_classes: int,
    ) -> Assignment:
        """Assign anchors; predictions [B, A, ...] in float32, gts padded [B, G, ...]."""
        B, A = pred_cxcywh.shape[:2]
        device = pred_cxcywh.device
        empty = Assignment(
            torch.zeros((B, A), dtype=torch.bool, device=device),
            torch.zeros((B, A), dtype=torch.int64, device=device),
            torch.zeros((B, A), dtype=torch.float32, device=device),
        )
        if not bool(gt_valid.any()):
            return empty
        centres = (grid_xy + 0.5) * strides[:, None]  # [A, 2] anchor cell centres, px
        ax, ay = centres[:, 0].view(1, 1, A), centres[:, 1].view(1, 1, A)
        x1, y1, x2, y2 = (gt_xyxy[..., i].unsqueeze(-1) for i in range(4))  # [B, G, 1]
        gcx, gcy = (x1 + x2) / 2, (y1 + y2) / 2
        r = (self.center_radius * strides).view(1, 1, A)
        in_centre = (ax > gcx - r) & (ax < gcx + r) & (ay > gcy - r) & (ay < gcy + r)
        in_centre &= gt_valid.unsqueeze(-1)
        if self.use_box_prior:
            in_box = (ax > x1) & (ax < x2) & (ay > y1) & (ay < y2) & gt_valid.unsqueeze(-1)
            candidate = (in_box | in_centre).any(dim=1)  # [B, A]
            geometry = in_box & in_centre
        else:
            candidate = in_centre.any(dim=1)
            geometry = in_centre
        cand = candidate.unsqueeze(1) & gt_valid.unsqueeze(-1)  # [B, G, A]

        half = pred_cxcywh[..., 2:] / 2
        pred_xyxy = torch.cat([pred_cxcywh[..., :2] - half, pred_cxcywh[..., :2] + half], dim=-1)
        ious = torch.stack([box_iou(gt_xyxy[b], pred_xyxy[b]) for b in range(B)])  # [B, G, A]
        ious = torch.where(cand, ious, torch.zeros_like(ious))

        p = (torch.sigmoid(cls_logits) * torch.sigmoid(obj_logits).unsqueeze(-1)).sqrt()  # [B, A, C]
        log_p = torch.log(p).clamp(min=-100.0)  # clamp as F.binary_cross_entropy does
        log_1mp = torch.log1p(-p).clamp(min=-100.0)
        neg_all = -log_1mp.sum(dim=-1)  # [B, A] cost if every class target were 0
        lbl = gt_labels.clamp(0, num_classes - 1)
        idx = lbl.unsqueeze(-1).expand(B, lbl.shape[1], A)  # [B, G, A]
        lp = torch.gather(log_p.transpose(1, 2), 1, idx)
        l1mp = torch.gather(log_1mp.transpose(1, 2), 1, idx)
        cls_cost = neg_all.unsqueeze(1) + l1mp - lp
        cost = cls_cost + self.iou_weight * (-torch.log(ious + 1e-8)) + self.outside_cost * (~geometry).float()
        cost = torch.where(cand, cost, torch.full_like(cost, float("inf")))

        k_cand = min(self.topk_candidates, A)
        dyn_k = torch.topk(ious, k_cand, dim=-1).values.sum(-1).int().clamp(min=1)  # [B, G]
        dyn_k = torch.minimum(dyn_k, cand.sum(-1).int())  # 0 for padded gts / gts with no candidate
        k_max = int(dyn_k.max().item())
        if k_max == 0:
            return empty
        _, order = torch.topk(cost, k_max, dim=-1, largest=False)  # [B, G, k_max]
        take = torch.arange(k_max, device=device).view(1, 1, k_max) < dyn_k.unsqueeze(-1)
        matching = torch.zeros_like(cost, dtype=torch.bool)
        matching.scatter_(-1, order, take)

        multi = matching.sum(dim=1) > 1  # [B, A]
        if bool(multi.any()):
            # min(dim=1).indices: the same first-occurrence indices as argmin, 7x faster on [B, G, A] here
            best = cost.min(dim=1).indices  # [B, A]
            one_hot = torch.zeros_like(matching)
            one_hot.scatter_(1, best.unsqueeze(1), True)
            matching = torch.where(multi.unsqueeze(1), one_hot, matching)
        fg = matching.any(dim=1)
        matched_gt = matching.float().max(dim=1).indices  # first matched gt (argmax's ties), [B, A]
        matched_iou = torch.gather(ious, 1, matched_gt.unsqueeze(1)).squeeze(1) * fg.float()
        return Assignment(fg, matched_gt, matched_iou)
