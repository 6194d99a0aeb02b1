"""Trains a detection graph of data/yznet.toml from scratch on a YOLO-format dataset.

    python -m yznet_train.train --data DIR/data.yaml --arch yznet-yolov5-tiny --out runs/x

SGD (Nesterov momentum, decay on convolution weights only) with a linear warm-up and a cosine
schedule, an exponential moving average of the weights (evaluated and exported), COCO mAP on
the validation split after every epoch, `last.pt` / `best.pt` checkpoints (`--resume` goes on
from `last.pt`), and at the end `model.onnx`, `model.safetensors` and `spec.toml` (the spec with
the dataset's class count) from the best EMA weights.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import sys
import time

import torch
from tqdm import tqdm

from .data import DatasetError, YoloDataset, check_dataset, collate
from .evaluate import evaluate
from .export import export_onnx, export_safetensors
from .loss import DetectionLoss
from .model import Detector, load_spec

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))


class Ema:
    """Exponential moving average of the weights, decay ramped up over the first updates."""

    def __init__(self, model, decay=0.9999, tau=2000, updates=0):
        self.model = copy.deepcopy(model).eval()
        self.decay, self.tau, self.updates = decay, tau, updates
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model):
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.tau))
        msd = model.state_dict()
        for k, v in self.model.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
            else:
                v.copy_(msd[k])


def optimizer(model, kind, lr, momentum, decay):
    """SGD (Nesterov) or AdamW (beta1 = momentum) over three groups: convolution weights (with
    decay), BatchNorm weights and biases (without)."""
    conv_w, bn_w, biases = [], [], []
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            bn_w.append(m.weight)
            biases.append(m.bias)
        elif isinstance(m, torch.nn.Conv2d):
            conv_w.append(m.weight)
            if m.bias is not None:
                biases.append(m.bias)
    if kind == "adamw":
        opt = torch.optim.AdamW(bn_w, lr=lr, betas=(momentum, 0.999), weight_decay=0.0)
    else:
        opt = torch.optim.SGD(bn_w, lr=lr, momentum=momentum, nesterov=True)
    opt.add_param_group({"params": conv_w, "weight_decay": decay})
    opt.add_param_group({"params": biases})
    return opt


def lr_at(step, total, warmup, lr0, lrf):
    """Linear warm-up then cosine from lr0 to lr0 * lrf."""
    if step < warmup:
        return lr0 * (step + 1) / warmup
    t = (step - warmup) / max(1, total - warmup)
    return lr0 * (lrf + (1 - lrf) * 0.5 * (1 + math.cos(math.pi * t)))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="data.yaml of a YOLO-format dataset")
    p.add_argument("--arch", default="yznet-yolov5-tiny", help="a [graphs.NAME] of the spec")
    p.add_argument("--spec", default=os.path.join(REPO, "data", "yznet.toml"))
    p.add_argument("--out", required=True, help="run folder (checkpoints, exports, results.csv)")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--size", type=int, default=640, help="square input, a multiple of 32")
    p.add_argument("--optimizer", choices=["sgd", "adamw"], default="sgd")
    p.add_argument("--lr", type=float, default=0.01, help="initial learning rate (0.001 suits adamw)")
    p.add_argument("--lrf", type=float, default=0.01, help="final lr as a fraction of --lr")
    p.add_argument("--momentum", type=float, default=0.937)
    p.add_argument("--weight-decay", type=float, default=5e-4)
    p.add_argument("--warmup-epochs", type=float, default=3.0)
    p.add_argument("--mosaic", type=float, default=1.0, help="probability of a mosaic sample")
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (0: all)")
    p.add_argument("--resume", action="store_true", help="go on from OUT/last.pt")
    p.add_argument("--no-export", action="store_true")
    return p.parse_args(argv)


def train(a) -> dict:
    """Runs a training; returns {"losses": per-step totals, "map": per-epoch (mAP50-95, mAP50)}."""
    if a.size % 32:
        raise SystemExit(f"--size {a.size} must be a multiple of 32")
    try:
        cfg, tr, va = check_dataset(a.data)
    except DatasetError as e:
        raise SystemExit(f"error: {a.data}: {e}") from None
    torch.manual_seed(a.seed)
    dev = torch.device("cuda" if a.device == "auto" and torch.cuda.is_available() else ("cpu" if a.device == "auto" else a.device))
    gs, spec_text = load_spec(a.spec, a.arch, cfg["nc"])
    model = Detector(gs).to(dev)
    loss_fn = DetectionLoss(model.anchors, gs.classes, a.size).to(dev)
    opt = optimizer(model, a.optimizer, a.lr, a.momentum, a.weight_decay)
    ema = Ema(model)
    train_ds = YoloDataset(tr, a.size, augment=not a.no_augment, mosaic=a.mosaic, seed=a.seed)
    val_ds = YoloDataset(va, a.size, augment=False)
    g = torch.Generator().manual_seed(a.seed)
    mk = lambda ds, shuffle: torch.utils.data.DataLoader(  # noqa: E731
        ds, batch_size=a.batch, shuffle=shuffle, num_workers=a.workers, collate_fn=collate, generator=g, drop_last=shuffle and len(ds) > a.batch
    )
    train_dl, val_dl = mk(train_ds, True), mk(val_ds, False)
    nb = len(train_dl)
    total = a.epochs * nb if not a.max_steps else min(a.epochs * nb, a.max_steps)
    warmup = min(max(round(a.warmup_epochs * nb), 1), max(total // 3, 1))
    os.makedirs(a.out, exist_ok=True)
    start_epoch, step, best = 0, 0, -1.0
    last = os.path.join(a.out, "last.pt")
    if a.resume:
        ck = torch.load(last, map_location=dev, weights_only=False)
        model.load_state_dict(ck["model"])
        ema.model.load_state_dict(ck["ema"])
        ema.updates = ck["ema_updates"]
        opt.load_state_dict(ck["optimizer"])
        start_epoch, step, best = ck["epoch"] + 1, ck["step"], ck["best"]
        print(f"resumed {last} after epoch {ck['epoch']} (step {step})")
    scaler = torch.amp.GradScaler(enabled=dev.type == "cuda")
    history = {"losses": [], "map": []}
    results = os.path.join(a.out, "results.csv")
    if not a.resume:
        with open(results, "w") as f:
            f.write("epoch,box,obj,cls,map50_95,map50,lr,seconds\n")
    for epoch in range(start_epoch, a.epochs):
        if step >= total:
            break
        model.train()
        train_ds.epoch = epoch
        t0 = time.time()
        mean = torch.zeros(3)
        bar = tqdm(train_dl, desc=f"epoch {epoch + 1}/{a.epochs}", leave=False, file=sys.stderr)
        for k, (imgs, targets) in enumerate(bar):
            lr = lr_at(step, total, warmup, a.lr, a.lrf)
            for pg in opt.param_groups:
                pg["lr"] = lr
            with torch.autocast(dev.type, enabled=dev.type == "cuda"):
                maps = model(imgs.to(dev, non_blocking=True))
            loss, parts = loss_fn([m.float() for m in maps], targets.to(dev))
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            scaler.step(opt)
            scaler.update()
            ema.update(model)
            step += 1
            history["losses"].append(loss.item())
            mean = (mean * k + parts.cpu()) / (k + 1)
            bar.set_postfix(box=f"{mean[0]:.4f}", obj=f"{mean[1]:.4f}", cls=f"{mean[2]:.4f}", lr=f"{lr:.5f}")
            if step >= total:
                break
        bar.close()
        m5095, m50 = evaluate(ema.model, val_dl, dev, gs.classes)
        history["map"].append((m5095, m50))
        dt = time.time() - t0
        print(f"epoch {epoch + 1}/{a.epochs}: box {mean[0]:.4f} obj {mean[1]:.4f} cls {mean[2]:.4f}  val mAP50-95 {m5095:.4f} mAP50 {m50:.4f}  ({dt:.0f} s)")
        with open(results, "a") as f:
            f.write(f"{epoch + 1},{mean[0]:.5f},{mean[1]:.5f},{mean[2]:.5f},{m5095:.5f},{m50:.5f},{lr:.6f},{dt:.1f}\n")
        ck = {
            "model": model.state_dict(), "ema": ema.model.state_dict(), "ema_updates": ema.updates,
            "optimizer": opt.state_dict(), "epoch": epoch, "step": step, "best": max(best, m5095),
            "arch": a.arch, "spec": spec_text, "classes": gs.classes, "size": a.size,
        }
        torch.save(ck, last)
        if m5095 > best:
            best = m5095
            torch.save(ck, os.path.join(a.out, "best.pt"))
    if not a.no_export:
        export_run(a.out, a.spec, dev)
    return history


def load_checkpoint(path: str, spec_path: str | None = None) -> tuple[Detector, str]:
    """The EMA model of a checkpoint (on the CPU) and its spec text."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    spec_file = spec_path
    if spec_file is None:
        import tempfile

        spec_file = os.path.join(tempfile.mkdtemp(), "spec.toml")
        with open(spec_file, "w") as f:
            f.write(ck["spec"])
    gs, text = load_spec(spec_file, ck["arch"], ck["classes"])
    det = Detector(gs)
    det.load_state_dict(ck["ema"])
    return det.eval(), text


def export_run(out: str, spec_path: str, dev) -> None:
    best = os.path.join(out, "best.pt")
    det, text = load_checkpoint(best if os.path.exists(best) else os.path.join(out, "last.pt"), spec_path)
    size = torch.load(os.path.join(out, "last.pt"), map_location="cpu", weights_only=False)["size"]
    with open(os.path.join(out, "spec.toml"), "w") as f:
        f.write(text)
    export_safetensors(det, os.path.join(out, "model.safetensors"))
    export_onnx(det, os.path.join(out, "model.onnx"), size)
    print(f"exported {out}/model.onnx, model.safetensors and spec.toml ({det.gs.arch}, {det.nc} classes, {size}x{size})")


def main(argv=None):
    train(parse_args(argv))


if __name__ == "__main__":
    main()
