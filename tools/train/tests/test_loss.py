import math

import torch

from yznet_train.loss import DetectionLoss, ciou, match


def test_ciou_hand_computed():
    # Same size, shifted by 1: IoU 2 / 6, enclosing box 3 x 2 (diagonal^2 13), centre
    # distance^2 1, equal aspect (v = 0): 1/3 - 1/13.
    a = torch.tensor([0.0, 0.0, 2.0, 2.0])
    b = torch.tensor([1.0, 0.0, 2.0, 2.0])
    assert abs(ciou(a, b).item() - (1 / 3 - 1 / 13)) < 1e-6
    # Concentric, 2 x 2 inside 4 x 2: IoU 1/2, v = 4/pi^2 (atan 2 - atan 1)^2,
    # alpha = v / (v + 1/2), CIoU = 1/2 - v alpha.
    c = torch.tensor([0.0, 0.0, 4.0, 2.0])
    v = 4 / math.pi**2 * (math.atan(2) - math.atan(1)) ** 2
    want = 0.5 - v * v / (v + 0.5)
    assert abs(ciou(a, c).item() - want) < 1e-6
    assert abs(want - 0.496752) < 1e-5


def test_loss_hand_computed():
    # One anchor per level; only level 0 (stride 8, anchor 16 x 30) matches a 16 x 30 target.
    anchors = torch.tensor([[[16.0, 30.0]], [[200.0, 200.0]], [[400.0, 400.0]]])
    loss = DetectionLoss(anchors, nc=1, img_size=64)
    maps = [torch.zeros(1, 1, n, n, 6, requires_grad=True) for n in (8, 4, 2)]
    t = torch.tensor([[0.0, 0.0, 22.0, 20.0, 16.0, 30.0]])
    total, parts = loss(maps, t)
    # Grid units: centre (2.75, 2.5), size (2, 3.75). Cells (2, 2) and its right neighbour
    # (3, 2) (x fraction 0.75 > 0.5; y fraction exactly 0.5 adds none). Zero logits predict
    # offset 0.5 and the anchor's size: the target is 0.25 and 0.75 cells to the side.
    def ciou_same_size(dx, w=2.0, h=3.75):
        inter = (w - dx) * h
        iou = inter / (2 * w * h - inter)
        return iou - dx**2 / ((w + dx) ** 2 + h**2)

    lbox = 0.05 * ((1 - ciou_same_size(0.25)) + (1 - ciou_same_size(0.75))) / 2
    # BCE of a zero logit is log 2 whatever the target; levels weighted 4, 1, 0.4; gain
    # (64 / 640)^2.
    lobj = math.log(2) * (4 + 1 + 0.4) * 0.01
    assert abs(parts[0].item() - lbox) < 1e-6, (parts, lbox)
    assert abs(parts[1].item() - lobj) < 1e-6
    assert parts[2].item() == 0.0
    assert abs(total.item() - (lbox + lobj)) < 1e-6
    assert abs(lbox - 0.0199239) < 1e-6
    total.backward()
    assert maps[0].grad.abs().sum() > 0


def test_anchor_matching():
    anchors = torch.tensor([[10.0, 13.0], [16.0, 30.0], [33.0, 23.0]])
    # 40 x 52 is exactly 4x the first anchor: the ratio test (< 4) rejects it; the other two
    # match. Centre (99, 60) px = (12.375, 7.5) cells: its own cell and the left neighbour.
    t = torch.tensor([[0.0, 0.0, 99.0, 60.0, 40.0, 52.0]])
    m = match(t, anchors, 80, 80, 8.0)
    got = sorted(zip(m.a.tolist(), m.gy.tolist(), m.gx.tolist()))
    assert got == [(1, 7, 11), (1, 7, 12), (2, 7, 11), (2, 7, 12)]
    # Boxes are relative to each cell's corner, sizes in cells.
    for a, gx, box in zip(m.a.tolist(), m.gx.tolist(), m.box):
        assert torch.allclose(box, torch.tensor([12.375 - gx, 0.5, 5.0, 6.5]))
    assert torch.allclose(m.anchor[m.a == 1][0], torch.tensor([2.0, 3.75]))
    # Near the border the outward neighbour is not used; no targets, no matches.
    # (3, 636) px = (0.375, 79.5) cells: no left neighbour at x < 1, none in y.
    t = torch.tensor([[0.0, 0.0, 3.0, 636.0, 16.0, 30.0]])
    m = match(t, anchors, 80, 80, 8.0)
    assert m.gx.tolist() == [0, 0, 0] and m.gy.tolist() == [79, 79, 79]
    assert len(match(torch.zeros(0, 6), anchors, 80, 80, 8.0).b) == 0
