import csv
import os

import numpy as np
import onnxruntime as ort
import torch

from yznet_train.train import load_checkpoint, parse_args, train


def test_twenty_steps_lower_the_loss_then_resume_and_export(tiny_dataset, tmp_path):
    out = str(tmp_path / "run")
    # 9 training images in batches of 3: 3 steps an epoch, the loop stops after step 20
    # (in epoch 7); each epoch sees every training image once, so epoch means compare.
    args = ["--data", tiny_dataset, "--out", out, "--size", "64", "--batch", "3", "--epochs", "10", "--max-steps", "20", "--no-augment", "--workers", "0", "--optimizer", "adamw", "--lr", "0.01", "--warmup-epochs", "0"]
    h = train(parse_args(args))
    losses = h["losses"]
    assert len(losses) == 20
    first, last = np.mean(losses[:3]), np.mean(losses[-3:])
    # The box term falls; objectness rises as its IoU targets grow, so the total falls by less.
    assert last < 0.92 * first, (first, last, losses)
    assert len(h["map"]) == 7 and all(0 <= m <= 1 for pair in h["map"] for m in pair)
    with open(os.path.join(out, "results.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == list(range(1, 8))
    for name in ("last.pt", "best.pt", "model.onnx", "model.safetensors", "spec.toml"):
        assert os.path.isfile(os.path.join(out, name)), name
    # The export is the checkpoint's EMA model.
    det, _ = load_checkpoint(os.path.join(out, "best.pt"))
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        want = det.decode(det(x)).numpy()
    got = ort.InferenceSession(os.path.join(out, "model.onnx")).run(None, {"images": x.numpy()})[0]
    assert np.abs(got - want).max() < 1e-4
    # Resuming goes on from the last epoch's step count.
    ck = torch.load(os.path.join(out, "last.pt"), weights_only=False)
    assert (ck["epoch"], ck["step"]) == (6, 20)
    h2 = train(parse_args(args[:8] + ["--epochs", "8", "--max-steps", "23", "--no-augment", "--workers", "0", "--optimizer", "adamw", "--lr", "0.01", "--resume", "--no-export"]))
    assert len(h2["losses"]) == 3 and len(h2["map"]) == 1
    ck = torch.load(os.path.join(out, "last.pt"), weights_only=False)
    assert (ck["epoch"], ck["step"]) == (7, 23)


def test_augmented_training_runs(tiny_dataset, tmp_path):
    args = ["--data", tiny_dataset, "--out", str(tmp_path / "aug"), "--size", "64", "--batch", "3", "--epochs", "1", "--workers", "0", "--no-export"]
    h = train(parse_args(args))
    assert len(h["losses"]) == 3 and all(np.isfinite(h["losses"]))
