"""SimOTA on crafted anchors and ground truth, and against the reference implementation."""

from __future__ import annotations

import pytest
import torch

from activescrew.detection.assigner import SimOTAAssigner, pad_targets


def grid(n: int, stride: float) -> tuple[torch.Tensor, torch.Tensor]:
    gy, gx = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    g = torch.stack([gx.flatten(), gy.flatten()], 1).float()
    return g, torch.full((n * n,), stride)


def preds_at_anchors(g: torch.Tensor, s: torch.Tensor, size: float) -> torch.Tensor:
    b = torch.zeros(1, g.shape[0], 4)
    b[0, :, :2] = (g + 0.5) * s[:, None]
    b[0, :, 2:] = size
    return b


def run(assigner, boxes, gts, labels, g, s, C=2, obj=None, cls=None):
    A = g.shape[0]
    obj = torch.zeros(1, A) if obj is None else obj
    cls = torch.zeros(1, A, C) if cls is None else cls
    gb, gl, gv = pad_targets([{"boxes": torch.tensor(gts), "labels": torch.tensor(labels)}], torch.device("cpu"))
    return assigner(boxes, obj, cls, g, s, gb, gl, gv, C)


def test_single_gt_takes_dynamic_k_best_anchors_in_centre_region() -> None:
    g, s = grid(10, 8.0)
    boxes = preds_at_anchors(g, s, 16.0)
    out = run(SimOTAAssigner(), boxes, [[20.0, 20.0, 36.0, 36.0]], [0], g, s)
    fg = out.fg_mask[0]
    # IoUs with the gt: 1 at anchor (3,3), 128/384 = 1/3 for the 4 edge neighbours, 64/448 = 1/7 for
    # the 4 diagonals, 0 further out -> top-10 sum = 1 + 4/3 + 4/7 = 2.90 -> k = 2
    assert int(fg.sum()) == 2
    assert bool(fg[3 * 10 + 3])
    # the second is one of the four edge neighbours (equal cost), never a diagonal (lower IoU)
    assert set(fg.nonzero().flatten().tolist()) - {33} <= {23, 32, 34, 43}
    assert torch.allclose(out.matched_iou[0, 33], torch.tensor(1.0))


def test_no_gt_or_no_candidates_gives_background() -> None:
    g, s = grid(4, 8.0)
    boxes = preds_at_anchors(g, s, 8.0)
    A = g.shape[0]
    gb, gl, gv = pad_targets(
        [{"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.long)}], torch.device("cpu")
    )
    out = SimOTAAssigner()(boxes, torch.zeros(1, A), torch.zeros(1, A, 2), g, s, gb, gl, gv, 2)
    assert not out.fg_mask.any()
    far = run(SimOTAAssigner(), boxes, [[500.0, 500.0, 510.0, 510.0]], [1], g, s)
    assert not far.fg_mask.any()


def test_conflicting_anchor_goes_to_cheapest_gt() -> None:
    g, s = grid(10, 8.0)
    boxes = preds_at_anchors(g, s, 16.0)
    # Two gts centred one cell apart: the anchor between them is wanted by both.
    gts = [[20.0, 20.0, 36.0, 36.0], [28.0, 20.0, 44.0, 36.0]]
    out = run(SimOTAAssigner(), boxes, gts, [0, 1], g, s)
    fg = out.fg_mask[0]
    assert bool(fg[33]) and bool(fg[34])
    assert int(out.matched_gt[0, 33]) == 0 and int(out.matched_gt[0, 34]) == 1
    # each anchor belongs to exactly one gt, and it is the gt with the larger IoU (lower cost)
    for a in fg.nonzero().flatten().tolist():
        c = ((g[a] + 0.5) * 8)[0].item()
        assert int(out.matched_gt[0, a]) == (0 if abs(c - 28) < abs(c - 36) else 1) or abs(c - 32) < 1e-6


def test_cls_cost_prefers_confident_anchor() -> None:
    g, s = grid(10, 8.0)
    boxes = preds_at_anchors(g, s, 16.0)
    boxes[0, :, 2:] = 200.0  # every prediction covers the gt equally badly
    C = 2
    cls = torch.full((1, 100, C), -4.0)
    cls[0, 44, 1] = 4.0  # anchor (4,4) is confident in class 1
    out = run(SimOTAAssigner(), boxes, [[20.0, 20.0, 52.0, 52.0]], [1], g, s, cls=cls)
    assert int(out.fg_mask[0].sum()) == 1  # small IoUs -> k = 1
    assert bool(out.fg_mask[0, 44])


def test_box_prior_excludes_anchor_outside_box_when_cheaper_ones_exist() -> None:
    # A wide thin gt: anchors within 2.5 strides of its centre but outside the box pay the 1e5 cost.
    g, s = grid(10, 8.0)
    boxes = preds_at_anchors(g, s, 16.0)
    out = run(SimOTAAssigner(), boxes, [[8.0, 34.0, 72.0, 46.0]], [0], g, s)
    chosen = out.fg_mask[0].nonzero().flatten()
    cy = (g[chosen, 1] + 0.5) * 8
    assert ((cy > 34) & (cy < 46)).all()


def test_batched_equals_per_image() -> None:
    torch.manual_seed(0)
    g, s = grid(8, 8.0)
    A = g.shape[0]
    B = 3
    boxes = torch.rand(B, A, 4) * torch.tensor([64, 64, 30, 30]) + torch.tensor([0, 0, 4, 4])
    obj, cls = torch.randn(B, A), torch.randn(B, A, 2)
    targets = [
        {"boxes": torch.tensor([[5.0, 5.0, 30.0, 25.0], [30.0, 30.0, 60.0, 50.0]]), "labels": torch.tensor([0, 1])},
        {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.long)},
        {"boxes": torch.tensor([[10.0, 40.0, 20.0, 60.0]]), "labels": torch.tensor([1])},
    ]
    asg = SimOTAAssigner()
    gb, gl, gv = pad_targets(targets, torch.device("cpu"))
    batched = asg(boxes, obj, cls, g, s, gb, gl, gv, 2)
    for i, tg in enumerate(targets):
        b1, l1, v1 = pad_targets([tg], torch.device("cpu"))
        single = asg(boxes[i : i + 1], obj[i : i + 1], cls[i : i + 1], g, s, b1, l1, v1, 2)
        assert torch.equal(single.fg_mask[0], batched.fg_mask[i])
        fg = single.fg_mask[0]
        assert torch.equal(single.matched_gt[0][fg], batched.matched_gt[i][fg])
        assert torch.allclose(single.matched_iou[0], batched.matched_iou[i])


# the reference's assignment disables CUDA autocast with torch.cuda.amp.autocast, which torch deprecates
@pytest.mark.filterwarnings("ignore:`torch.cuda.amp.autocast:FutureWarning")
def test_matches_reference_yolox_assignment() -> None:
    head_mod = pytest.importorskip("yolox.models.yolo_head")
    torch.manual_seed(1)
    head = head_mod.YoloxHead(num_classes=2, width=0.25, depthwise=True)
    g, s = grid(13, 16.0)
    A = g.shape[0]
    boxes = torch.rand(1, A, 4) * torch.tensor([208, 208, 60, 60]) + torch.tensor([0, 0, 8, 8])
    obj, cls = torch.randn(1, A), torch.randn(1, A, 2)
    gts_xyxy = torch.tensor([[20.0, 30.0, 80.0, 70.0], [100.0, 100.0, 180.0, 200.0], [60.0, 40.0, 90.0, 75.0]])
    labels = torch.tensor([0, 1, 1])
    gts_cxcywh = torch.cat([(gts_xyxy[:, :2] + gts_xyxy[:, 2:]) / 2, gts_xyxy[:, 2:] - gts_xyxy[:, :2]], 1)
    ref = head.get_assignments(
        0,
        3,
        gts_cxcywh,
        labels.float(),
        boxes[0],
        s[None],
        g[None, :, 0],
        g[None, :, 1],
        cls,
        obj.unsqueeze(-1),
    )
    gt_cls, fg_ref, ious_ref, inds_ref, _ = ref
    asg = SimOTAAssigner(center_radius=1.5, use_box_prior=False, outside_cost=1e6)
    gb, gl, gv = pad_targets([{"boxes": gts_xyxy, "labels": labels}], torch.device("cpu"))
    ours = asg(boxes, obj, cls, g, s, gb, gl, gv, 2)
    assert torch.equal(ours.fg_mask[0], fg_ref)
    assert torch.equal(ours.matched_gt[0][fg_ref], inds_ref)
    assert torch.allclose(ours.matched_iou[0][fg_ref], ious_ref, atol=1e-5)


# the reference's assignment disables CUDA autocast with torch.cuda.amp.autocast, which torch deprecates
@pytest.mark.filterwarnings("ignore:`torch.cuda.amp.autocast:FutureWarning")
@pytest.mark.parametrize("seed", range(24))
def test_matches_reference_on_edge_cases(seed: int) -> None:
    # 1x1 to 5x5 grids, up to 24 gts (more than candidates), every third case with all gts identical (ties)
    head_mod = pytest.importorskip("yolox.models.yolo_head")
    head = head_mod.YoloxHead(num_classes=3, width=0.25, depthwise=True)
    gen = torch.Generator().manual_seed(seed)
    n = 1 + seed % 5
    g, s = grid(n, 16.0)
    A, W = n * n, n * 16.0
    boxes = torch.rand(1, A, 4, generator=gen) * W + torch.tensor([0.0, 0.0, 1.0, 1.0])
    obj, cls = torch.randn(1, A, generator=gen), torch.randn(1, A, 3, generator=gen)
    G = int(torch.randint(1, 25, (1,), generator=gen))
    xy, wh = torch.rand(G, 2, generator=gen) * W, torch.rand(G, 2, generator=gen) * W / 2 + 2
    if seed % 3 == 0:
        xy[:], wh[:] = xy[0], wh[0]
    gts, labels = torch.cat([xy, xy + wh], 1), torch.randint(0, 3, (G,), generator=gen)
    cxcywh = torch.cat([(gts[:, :2] + gts[:, 2:]) / 2, wh], 1)
    _, fg_ref, ious_ref, inds_ref, _ = head.get_assignments(
        0, G, cxcywh, labels.float(), boxes[0], s[None], g[None, :, 0], g[None, :, 1], cls, obj.unsqueeze(-1)
    )
    gb, gl, gv = pad_targets([{"boxes": gts, "labels": labels}], torch.device("cpu"))
    asg = SimOTAAssigner(center_radius=1.5, use_box_prior=False, outside_cost=1e6)
    ours = asg(boxes, obj, cls, g, s, gb, gl, gv, 3)
    assert torch.equal(ours.fg_mask[0], fg_ref)
    assert torch.equal(ours.matched_gt[0][fg_ref], inds_ref)
    assert torch.allclose(ours.matched_iou[0][fg_ref], ious_ref, atol=1e-5)
