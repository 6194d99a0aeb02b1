"""YOLOv5-style detection loss: anchor matching, CIoU box loss, objectness and class BCE.

Matching (per level): a target goes to every anchor whose width and height ratios to it are
within `anchor_t` (both ways), at its own grid cell and at the two neighbouring cells nearest
to its centre (the predicted offset 2 sigmoid - 0.5 spans (-0.5, 1.5), so those cells can reach
it). Objectness targets are the (detached) IoU of the matched predictions, elsewhere 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn


def ciou(b1: torch.Tensor, b2: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Complete IoU of boxes `[..., 4]` given as (cx, cy, w, h): IoU minus the normalised
    centre distance minus the aspect-ratio consistency term (Zheng et al. 2020)."""
    (x1, y1, w1, h1), (x2, y2, w2, h2) = b1.unbind(-1), b2.unbind(-1)
    l1, r1, t1, d1 = x1 - w1 / 2, x1 + w1 / 2, y1 - h1 / 2, y1 + h1 / 2
    l2, r2, t2, d2 = x2 - w2 / 2, x2 + w2 / 2, y2 - h2 / 2, y2 + h2 / 2
    inter = (torch.min(r1, r2) - torch.max(l1, l2)).clamp(0) * (torch.min(d1, d2) - torch.max(t1, t2)).clamp(0)
    union = w1 * h1 + w2 * h2 - inter + eps
    iou = inter / union
    cw = torch.max(r1, r2) - torch.min(l1, l2)
    ch = torch.max(d1, d2) - torch.min(t1, t2)
    c2 = cw**2 + ch**2 + eps
    rho2 = (x2 - x1) ** 2 + (y2 - y1) ** 2
    v = (4 / math.pi**2) * (torch.atan(w2 / (h2 + eps)) - torch.atan(w1 / (h1 + eps))) ** 2
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


@dataclass
class Match:
    """Matched predictions of one level: image, anchor, cell (gy, gx), and the target box in
    grid units relative to the cell's corner, its class and its anchor (grid units)."""

    b: torch.Tensor
    a: torch.Tensor
    gy: torch.Tensor
    gx: torch.Tensor
    box: torch.Tensor
    cls: torch.Tensor
    anchor: torch.Tensor


def match(targets: torch.Tensor, anchors: torch.Tensor, ny: int, nx: int, stride: float, anchor_t: float = 4.0) -> Match:
    """`targets` `[n, 6]` = (image, class, cx, cy, w, h) in input pixels; `anchors` `[na, 2]`
    in pixels."""
    dev = targets.device
    na = anchors.shape[0]
    an = anchors / stride
    t = targets[:, 2:6] / stride
    if targets.shape[0] == 0:
        z = torch.zeros(0, dtype=torch.long, device=dev)
        return Match(z, z, z, z, torch.zeros(0, 4, device=dev), z, torch.zeros(0, 2, device=dev))
    # [na, n]: ratio test per anchor and target.
    r = t[None, :, 2:4] / an[:, None, :]
    ok = torch.max(r, 1 / r).max(2).values < anchor_t
    ai, ti = ok.nonzero(as_tuple=True)
    xy = t[ti, :2]
    cells = [xy.floor()]
    frac = xy - xy.floor()
    # Neighbours: left/up when the centre is in the cell's first half, right/down otherwise.
    off = torch.tensor([[-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [0.0, 1.0]], device=dev)
    masks = [
        (frac[:, 0] < 0.5) & (xy[:, 0] > 1.0),
        (frac[:, 1] < 0.5) & (xy[:, 1] > 1.0),
        (frac[:, 0] > 0.5) & (xy[:, 0] < nx - 1.0),
        (frac[:, 1] > 0.5) & (xy[:, 1] < ny - 1.0),
    ]
    sel_a, sel_t, sel_c = [ai], [ti], [cells[0]]
    for k, m in enumerate(masks):
        sel_a.append(ai[m])
        sel_t.append(ti[m])
        sel_c.append(xy[m].floor() + off[k])
    a, ti, cell = torch.cat(sel_a), torch.cat(sel_t), torch.cat(sel_c)
    gx = cell[:, 0].long().clamp(0, nx - 1)
    gy = cell[:, 1].long().clamp(0, ny - 1)
    box = torch.cat((t[ti, :2] - torch.stack((gx, gy), 1).float(), t[ti, 2:4]), 1)
    return Match(targets[ti, 0].long(), a, gy, gx, box, targets[ti, 1].long(), an[a])


class DetectionLoss(nn.Module):
    """Sum of box, objectness and class losses, scaled like YOLOv5 (per-level objectness
    balance 4 / 1 / 0.4, gains for the input size and class count), times the batch size."""

    def __init__(self, anchors: torch.Tensor, nc: int, img_size: int, box=0.05, obj=1.0, cls=0.5, anchor_t=4.0):
        super().__init__()
        self.register_buffer("anchors", anchors.clone())
        self.nc = nc
        nl = anchors.shape[0]
        self.box_gain = box * 3 / nl
        self.obj_gain = obj * (img_size / 640) ** 2 * 3 / nl
        self.cls_gain = cls * nc / 80 * 3 / nl
        self.balance = [4.0, 1.0, 0.4]
        self.anchor_t = anchor_t
        self.bce = nn.BCEWithLogitsLoss()

    def forward(self, maps, targets):
        """`maps`: raw `[b, na, ny, nx, 5 + nc]` per level; `targets` `[n, 6]` in pixels.
        Returns the total and (box, obj, cls) detached."""
        dev = maps[0].device
        lbox, lobj, lcls = (torch.zeros((), device=dev) for _ in range(3))
        stride0 = 8.0
        for i, p in enumerate(maps):
            b, na, ny, nx, _ = p.shape
            stride = stride0 * maps[0].shape[2] / ny
            m = match(targets, self.anchors[i], ny, nx, stride, self.anchor_t)
            tobj = torch.zeros(p.shape[:4], device=dev, dtype=p.dtype)
            if m.b.numel():
                ps = p[m.b, m.a, m.gy, m.gx]
                pxy = ps[:, :2].sigmoid() * 2 - 0.5
                pwh = (ps[:, 2:4].sigmoid() * 2) ** 2 * m.anchor
                iou = ciou(torch.cat((pxy, pwh), 1), m.box)
                lbox = lbox + (1.0 - iou).mean()
                tobj[m.b, m.a, m.gy, m.gx] = iou.detach().clamp(0).to(tobj.dtype)
                if self.nc > 1:
                    t = torch.zeros_like(ps[:, 5:])
                    t[torch.arange(len(m.cls)), m.cls] = 1.0
                    lcls = lcls + self.bce(ps[:, 5:], t)
            lobj = lobj + self.bce(p[..., 4], tobj) * self.balance[i]
        bs = maps[0].shape[0]
        lbox, lobj, lcls = lbox * self.box_gain, lobj * self.obj_gain, lcls * self.cls_gain
        total = (lbox + lobj + lcls) * bs
        return total, torch.stack((lbox, lobj, lcls)).detach()
