import os
import sys

import numpy as np
import pytest
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
REPO = os.path.abspath(os.path.join(HERE, "..", "..", ".."))


def write_dataset(root, n=12, size=64, val_every=4, seed=0):
    """A tiny YOLO dataset: a bright rectangle (the object) on a noisy dark background."""
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    os.makedirs(os.path.join(root, "labels"), exist_ok=True)
    train, val = [], []
    for i in range(n):
        img = rng.integers(0, 60, (size, size, 3), dtype=np.uint8)
        w, h = rng.integers(size // 5, size // 2, 2)
        x0, y0 = rng.integers(0, size - w), rng.integers(0, size - h)
        img[y0 : y0 + h, x0 : x0 + w] = (230, 200, 40)
        name = f"{i:04d}"
        Image.fromarray(img).save(os.path.join(root, "images", name + ".png"))
        with open(os.path.join(root, "labels", name + ".txt"), "w") as f:
            f.write(f"0 {(x0 + w / 2) / size:.6f} {(y0 + h / 2) / size:.6f} {w / size:.6f} {h / size:.6f}\n")
        (val if i % val_every == val_every - 1 else train).append(f"images/{name}.png")
    for fn, items in (("train.txt", train), ("val.txt", val)):
        with open(os.path.join(root, fn), "w") as f:
            f.write("".join(s + "\n" for s in items))
    with open(os.path.join(root, "data.yaml"), "w") as f:
        f.write("path: .\ntrain: train.txt\nval: val.txt\nnc: 1\nnames: ['target']\n")
    return os.path.join(root, "data.yaml")


@pytest.fixture
def tiny_dataset(tmp_path):
    return write_dataset(str(tmp_path / "ds"))
