"""Box losses against hand-computed values and the paper's symmetric cases (Figs. 7, 9, 11, 12)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from activescrew.detection.losses import POLE_SHIFT_PX, YOLOXLoss, box_loss, logpolar_iou
from activescrew.detection.types import HeadOutputs


def t(*boxes: tuple[float, float, float, float]) -> torch.Tensor:
    return torch.tensor(boxes, dtype=torch.float32)


def all_kinds(pred: torch.Tensor, gt: torch.Tensor, radial: str = "log") -> dict[str, torch.Tensor]:
    g = gt.expand(pred.shape[0], 4)
    out = {k: box_loss(pred, g, k) for k in ("iou", "giou", "diou", "ciou")}
    out["logpolar"] = box_loss(pred, g, "logpolar", radial)  # type: ignore[arg-type]
    return out


# float32 noise on these losses is ~1e-6; the log-polar differences below are 2e-4 .. 3e-2
DIFFERS = 1e-4


def test_hand_computed_half_overlap() -> None:
    pred, gt = t((0, 0, 10, 10)), t((5, 0, 15, 10))
    iou = 50 / 150
    assert box_loss(pred, gt, "iou").item() == pytest.approx(1 - iou**2, abs=1e-6)
    assert box_loss(pred, gt, "giou").item() == pytest.approx(1 - iou, abs=1e-6)  # enclosing == union
    diou = iou - 25 / (15**2 + 10**2)
    assert box_loss(pred, gt, "diou").item() == pytest.approx(1 - diou, abs=1e-6)
    assert box_loss(pred, gt, "ciou").item() == pytest.approx(1 - diou, abs=1e-6)  # same aspect: v = 0


def polar(x: float, y: float, radial: str) -> tuple[float, float]:
    x, y = max(x, 0) + POLE_SHIFT_PX, max(y, 0) + POLE_SHIFT_PX
    r = math.hypot(x, y)
    return (math.log(r) if radial == "log" else r), math.atan2(y, x)


@pytest.mark.parametrize("radial", ["log", "linear"])
def test_logpolar_hand_computed(radial: str) -> None:
    pred, gt = (100.0, 50.0, 140.0, 70.0), (110.0, 60.0, 150.0, 100.0)  # 40x20 vs 40x40
    inter = 30 * 10
    iou = inter / (800 + 1600 - inter)
    pc, gc = polar(120, 60, radial), polar(130, 80, radial)
    lt, rb = polar(100, 50, radial), polar(150, 100, radial)
    rho2 = (pc[0] - gc[0]) ** 2 + (pc[1] - gc[1]) ** 2
    c2 = (lt[0] - rb[0]) ** 2 + (lt[1] - rb[1]) ** 2
    v = 4 / math.pi**2 * (math.atan(40 / 40) - math.atan(40 / 20)) ** 2
    alpha = v / (1 - iou + v)
    expected = iou - rho2 / c2 - alpha * v
    got = logpolar_iou(t(pred), t(gt), radial).item()  # type: ignore[arg-type]
    assert got == pytest.approx(expected, rel=1e-4)
    assert box_loss(t(pred), t(gt), "logpolar", radial).item() == pytest.approx(1 - expected, rel=1e-4)  # type: ignore[arg-type]


def test_identical_boxes_give_zero_loss() -> None:
    b = t((10, 20, 50, 60), (0, 0, 5, 5))
    for k, v in all_kinds(b, b[:1]).items():
        assert v[0].item() == pytest.approx(0.0, abs=1e-5), k
    assert box_loss(b, b, "logpolar").abs().max().item() < 1e-5


@pytest.mark.parametrize("radial", ["log", "linear"])
def test_fig12_mirror_symmetric_positions(radial: str) -> None:
    # B to the left and to the right of B_gt, mirror images about its vertical midline.
    gt = t((200, 100, 260, 160))
    pred = t((180, 110, 240, 170), (220, 110, 280, 170))
    losses = all_kinds(pred, gt, radial)
    for k in ("iou", "giou", "diou", "ciou"):
        assert losses[k][0].item() == pytest.approx(losses[k][1].item(), abs=1e-6), k
    assert abs(losses["logpolar"][0].item() - losses["logpolar"][1].item()) > DIFFERS


@pytest.mark.parametrize("radial", ["log", "linear"])
def test_fig7_fig9_contained_box_same_area(radial: str) -> None:
    # Same-area B at different places inside B_gt: IoU and GIoU cannot tell them apart.
    gt = t((100, 100, 200, 200))
    pred = t((100, 100, 140, 140), (130, 130, 170, 170), (160, 100, 200, 140))
    losses = all_kinds(pred, gt, radial)
    for k in ("iou", "giou"):
        assert torch.allclose(losses[k], losses[k][0].expand(3), atol=1e-6), k
    lp = losses["logpolar"]
    assert abs(lp[0] - lp[2]).item() > DIFFERS and abs(lp[0] - lp[1]).item() > DIFFERS
    # and the mirror-image corners (left/right) that also fool DIoU and CIoU:
    mirror = all_kinds(t((100, 130, 140, 170), (160, 130, 200, 170)), gt, radial)
    for k in ("iou", "giou", "diou", "ciou"):
        assert mirror[k][0].item() == pytest.approx(mirror[k][1].item(), abs=1e-6), k
    assert abs(mirror["logpolar"][0] - mirror["logpolar"][1]).item() > DIFFERS


def test_fig11_concentric_boxes() -> None:
    # Concentric, same area, different aspect: DIoU is blind; CIoU and LogPolar see the aspect
    # change. With coinciding centres rho_lp = 0, so LogPolar IoU equals CIoU here (a property).
    gt = t((100, 100, 200, 200))
    pred = t((130, 130, 170, 170), (140, 110, 160, 190))  # 40x40 and 20x80
    losses = all_kinds(pred, gt)
    assert losses["diou"][0].item() == pytest.approx(losses["diou"][1].item(), abs=1e-6)
    assert abs(losses["ciou"][0] - losses["ciou"][1]).item() > DIFFERS
    assert torch.allclose(losses["logpolar"], losses["ciou"], atol=1e-5)


@pytest.mark.parametrize("radial", ["log", "linear"])
def test_logpolar_edge_cases_finite(radial: str) -> None:
    # Enclosing corner exactly at the image origin, a box partly left of the image, a degenerate
    # (zero-size) enclosing box: values and gradients stay finite.
    pred = t((0, 0, 10, 10), (-5, -5, 3, 3), (7, 7, 7, 7)).requires_grad_(True)
    gt = t((0, 0, 12, 12), (0, 0, 4, 4), (7, 7, 7, 7))
    loss = box_loss(pred, gt, "logpolar", radial)  # type: ignore[arg-type]
    assert torch.isfinite(loss).all()
    assert loss[2].item() == pytest.approx(1.0, abs=1e-4)  # zero-area pair: IoU 0, no distance
    loss.sum().backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()


def test_unknown_kind_rejected() -> None:
    with pytest.raises(ValueError, match="unknown box loss"):
        box_loss(t((0, 0, 1, 1)), t((0, 0, 1, 1)), "eiou")


def make_head(num_classes: int = 2) -> tuple[HeadOutputs, list]:
    # One 8x8 level at stride 8 (64 anchors), predictions exactly on the gt near anchor (3, 3).
    gy, gx = torch.meshgrid(torch.arange(8), torch.arange(8), indexing="ij")
    grid = torch.stack([gx.flatten(), gy.flatten()], 1).float()
    strides = torch.full((64,), 8.0)
    boxes = torch.zeros(1, 64, 4)
    boxes[0, :, :2] = (grid + 0.5) * 8
    boxes[0, :, 2:] = 16.0
    obj = torch.full((1, 64), -5.0)
    cls = torch.full((1, 64, num_classes), -5.0)
    raw = torch.zeros(1, 64, 4)
    head = HeadOutputs(boxes, obj, cls, raw, grid, strides)
    targets = [{"boxes": torch.tensor([[20.0, 20.0, 36.0, 36.0]]), "labels": torch.tensor([1])}]
    return head, targets


def test_yolox_loss_terms_by_hand() -> None:
    head, targets = make_head()
    out = YOLOXLoss(2, box_loss_kind="iou")(head, targets)
    assert set(out) == {"total_loss", "box_loss", "obj_loss", "cls_loss", "l1_loss", "num_fg"}
    # Anchor (3, 3) has centre (28, 28) = gt centre and box = gt: IoU 1; its neighbours have IoU 9/23
    # (shift 8 px of a 16 px box), so the top-10 IoU sum is 1 + 4*9/23+... -> k = 2 at least.
    n_fg = out["num_fg"].item()
    assert n_fg >= 1
    total = out["box_loss"] + out["obj_loss"] + out["cls_loss"] + out["l1_loss"]
    assert out["total_loss"].item() == pytest.approx(total.item(), rel=1e-6)
    # obj: BCE(-5 -> 1) on fg anchors and BCE(-5 -> 0) on the rest, divided by num_fg
    sp = math.log1p(math.exp(-5))  # softplus(-5) = -log(1 - sigmoid(-5))
    expected_obj = (n_fg * (5 + sp) + (64 - n_fg) * sp) / n_fg
    assert out["obj_loss"].item() == pytest.approx(expected_obj, rel=1e-5)
    assert out["l1_loss"].item() == 0.0


def test_yolox_loss_l1_zero_for_perfect_raw_offsets() -> None:
    head, targets = make_head()
    # raw offsets that decode exactly to the gt for every anchor would be (cx/s - gx, ..., log(w/s))
    head.raw_regression[0, :, 0] = 28 / 8 - head.grid_xy[:, 0]
    head.raw_regression[0, :, 1] = 28 / 8 - head.grid_xy[:, 1]
    head.raw_regression[0, :, 2:] = math.log(16 / 8)
    out = YOLOXLoss(2, box_loss_kind="iou", use_l1=True)(head, targets)
    assert out["l1_loss"].item() == pytest.approx(0.0, abs=1e-5)


def test_yolox_loss_empty_targets_and_gradients() -> None:
    head, _ = make_head()
    head.objectness_logits.requires_grad_(True)
    out = YOLOXLoss(2)(head, [{"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.long)}])
    assert out["box_loss"].item() == 0.0 and out["cls_loss"].item() == 0.0
    out["total_loss"].backward()
    assert head.objectness_logits.grad is not None
    assert (head.objectness_logits.grad > 0).all()  # every anchor is pushed toward background


def test_yolox_loss_under_bf16_autocast_is_float32() -> None:
    head, targets = make_head()
    head.boxes_cxcywh = head.boxes_cxcywh.bfloat16()
    head.class_logits = head.class_logits.bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = YOLOXLoss(2)(head, targets)
    assert out["total_loss"].dtype == torch.float32


def test_ciou_zero_height_boxes_finite_and_other_pairs_unchanged() -> None:
    from torchvision.ops import complete_box_iou_loss

    # zero-height pred (NaN gradient in torchvision), zero-size pred and gt (NaN value), then an ordinary pair
    pred = t((10, 10, 30, 10), (10, 10, 10, 10), (10, 10, 10, 10), (12, 8, 40, 44)).requires_grad_(True)
    gt = t((5, 5, 20, 20), (5, 5, 20, 20), (10, 10, 10, 10), (10, 10, 38, 40))
    loss = box_loss(pred, gt, "ciou")
    assert torch.isfinite(loss).all()
    assert loss[2].item() == pytest.approx(1.0, abs=1e-6)  # identical points: IoU 0, no distance, no aspect
    loss.sum().backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()
    ordinary = pred.detach()[3:].clone().requires_grad_(True)
    ref = complete_box_iou_loss(ordinary, gt[3:], reduction="none", eps=1e-7)
    ref.sum().backward()
    assert torch.equal(loss[3:].detach(), ref.detach())  # bit-identical to torchvision off the edge case
    assert ordinary.grad is not None and torch.equal(pred.grad[3:], ordinary.grad)


def test_ciou_near_zero_height_gives_finite_gradients() -> None:
    # a height of 1.4e-36 px: w / h^2 overflows in torchvision's gradient (found by the property test below)
    pred = t((0, 0, 1, 1.396167245660091e-36), (0, 0, 1, 1e-8)).requires_grad_(True)
    gt = t((0, 0, 0, 1), (0, 0, 0, 1))
    loss = box_loss(pred, gt, "ciou")
    assert torch.isfinite(loss).all()
    loss.sum().backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()


@pytest.mark.parametrize("radial", ["log", "linear"])
def test_logpolar_huge_coordinates_finite(radial: str) -> None:
    # x^2 + y^2 of a point beyond ~1.3e19 px overflows float32; CIoU stays finite there, so must LogPolar.
    pred = t((1e19, 1e19, 2e19, 2e19)).requires_grad_(True)
    gt = t((1e19, 1e19, 2e19, 3e19))
    loss = box_loss(pred, gt, "logpolar", radial)  # type: ignore[arg-type]
    assert torch.isfinite(loss).all() and torch.isfinite(box_loss(pred, gt, "ciou")).all()
    loss.sum().backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()


def test_to_polar_radius_is_the_plain_formula_for_ordinary_points() -> None:
    from activescrew.detection.losses import to_polar

    pts = (torch.rand(1000, 2, generator=torch.Generator().manual_seed(0)) * 5000 - 100).requires_grad_(True)
    rho = to_polar(pts, "linear")[:, 0]
    p = pts.detach().clamp(min=0.0) + POLE_SHIFT_PX
    assert torch.equal(rho.detach(), torch.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2))


_coord = st.floats(-50, 5000, allow_nan=False, width=32)
_size = st.floats(0, 3000, allow_nan=False, width=32)
_box = st.tuples(_coord, _coord, _size, _size).map(lambda b: (b[0], b[1], b[0] + b[2], b[1] + b[3]))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(_box, _box), min_size=1, max_size=6),
       st.sampled_from(["iou", "giou", "diou", "ciou", "logpolar-log", "logpolar-linear"]),
       st.sampled_from([torch.float32, torch.bfloat16]))
def test_losses_finite_with_finite_gradients_for_valid_boxes(pairs: list, kind: str, dtype: torch.dtype) -> None:
    # valid boxes (x2 >= x1, y2 >= y1), zero-size ones included, partly left of/above the image included
    pred = torch.tensor([a for a, _ in pairs]).to(dtype).requires_grad_(True)
    gt = torch.tensor([b for _, b in pairs]).to(dtype)
    name, _, radial = kind.partition("-")
    loss = box_loss(pred, gt, name, radial or "log")  # type: ignore[arg-type]
    assert loss.dtype == torch.float32 and loss.shape == (len(pairs),)
    assert torch.isfinite(loss).all()
    assert (loss >= -1e-5).all()  # every metric here is at most 1 (IoU), so 1 - metric >= 0
    if name == "iou":
        assert (loss <= 1 + 1e-6).all()
    loss.sum().backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()
