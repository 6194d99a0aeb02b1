"""Post-processing (confidence, class-aware NMS) and COCO mAP with pycocotools."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import torch


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of xyxy boxes `[n, 4]` x `[m, 4]`."""
    lt = torch.max(a[:, None, :2], b[None, :, :2])
    rb = torch.min(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(0).prod(2)
    area = lambda x: (x[:, 2] - x[:, 0]) * (x[:, 3] - x[:, 1])  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter + 1e-9)


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou: float) -> torch.Tensor:
    """Greedy NMS; indices kept, best first."""
    order = scores.argsort(descending=True)
    keep = []
    while order.numel():
        i = order[0]
        keep.append(i)
        if order.numel() == 1:
            break
        ious = box_iou(boxes[i : i + 1], boxes[order[1:]])[0]
        order = order[1:][ious <= iou]
    return torch.stack(keep) if keep else torch.zeros(0, dtype=torch.long)


def postprocess(pred: torch.Tensor, conf: float = 0.001, iou: float = 0.6, max_det: int = 300) -> list[torch.Tensor]:
    """Decoded `[b, n, 5 + nc]` -> per image `[k, 6]` (x1, y1, x2, y2, score, class), with
    score = objectness x class score, every class above `conf` kept, NMS per class."""
    out = []
    for p in pred:
        p = p[p[:, 4] > conf]
        if not len(p):
            out.append(torch.zeros(0, 6))
            continue
        scores = p[:, 5:] * p[:, 4:5]
        xy, wh = p[:, :2], p[:, 2:4]
        boxes = torch.cat((xy - wh / 2, xy + wh / 2), 1)
        i, j = (scores > conf).nonzero(as_tuple=True)
        boxes, s, c = boxes[i], scores[i, j], j.float()
        if len(s) > 30000:
            top = s.topk(30000).indices
            boxes, s, c = boxes[top], s[top], c[top]
        keep = nms(boxes + c[:, None] * 4096, s, iou)[:max_det]
        out.append(torch.cat((boxes[keep], s[keep, None], c[keep, None]), 1).cpu())
    return out


def coco_map(gts: list[np.ndarray], dets: list[torch.Tensor], nc: int) -> tuple[float, float]:
    """mAP50-95 and mAP50 of detections `[k, 6]` against ground truth `[m, 5]`
    (class, x1, y1, x2, y2), both in the same pixels, by pycocotools."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns, results = [], [], []
    for i, (g, d) in enumerate(zip(gts, dets)):
        images.append({"id": i})
        for k, (c, x1, y1, x2, y2) in enumerate(g):
            w, h = float(x2 - x1), float(y2 - y1)
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": int(c), "bbox": [float(x1), float(y1), w, h], "area": w * h, "iscrowd": 0})
        for x1, y1, x2, y2, s, c in d.tolist():
            results.append({"image_id": i, "category_id": int(c), "bbox": [x1, y1, x2 - x1, y2 - y1], "score": s})
    if not anns:
        return 0.0, 0.0
    if not results:
        return 0.0, 0.0
    gt = COCO()
    gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": c} for c in range(nc)]}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        dt = gt.loadRes(results)
        ev = COCOeval(gt, dt, "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return float(ev.stats[0]), float(ev.stats[1])


@torch.no_grad()
def evaluate(model, loader, device, nc: int) -> tuple[float, float]:
    """COCO mAP50-95 and mAP50 of `model` (a Detector) over a non-augmented loader."""
    model.eval()
    gts, dets = [], []
    for imgs, targets in loader:
        pred = model.decode(model(imgs.to(device))).float().cpu()
        for i, d in enumerate(postprocess(pred)):
            t = targets[targets[:, 0] == i]
            g = torch.stack((t[:, 1], t[:, 2] - t[:, 4] / 2, t[:, 3] - t[:, 5] / 2, t[:, 2] + t[:, 4] / 2, t[:, 3] + t[:, 5] / 2), 1)
            gts.append(g.numpy())
            dets.append(d)
    return coco_map(gts, dets, nc)
