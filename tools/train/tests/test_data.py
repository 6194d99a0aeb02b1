import os

import numpy as np
import pytest
import torch

from yznet_train.data import DatasetError, YoloDataset, check_dataset, collate, format_labels, parse_labels


def test_label_round_trip(tiny_dataset):
    rows = np.array([[0, 0.5, 0.25, 0.2, 0.1], [2, 0.1, 0.9, 0.2, 0.2]], np.float32)
    back, problems = parse_labels(format_labels(rows), "x.txt", nc=3)
    assert problems == []
    assert np.allclose(back, rows, atol=1e-6)
    # Pixels after loading: a 64 px image, labels back in normalised form agree.
    cfg, tr, va = check_dataset(tiny_dataset)
    assert (len(tr.images), len(va.images)) == (9, 3)
    ds = YoloDataset(tr, 64, augment=False)
    img, lab = ds[0]
    assert img.shape == (3, 64, 64)
    assert np.allclose(lab.numpy()[:, 1:] / 64, tr.labels[0][:, 1:], atol=1e-5)
    # The object's pixels are where the label says.
    c, cx, cy, w, h = lab[0].tolist()
    assert img[0, int(cy), int(cx)] > 0.8
    assert img[0, int(cy), int(cx - w / 2 + 0.5)] > 0.8 and img[0, int(cy), int(cx + w / 2 - 0.5)] > 0.8
    if cx - w / 2 >= 1:
        assert img[0, int(cy), int(cx - w / 2) - 1] < 0.3
    imgs, targets = collate([ds[0], ds[1]])
    assert imgs.shape == (2, 3, 64, 64) and targets.shape[1] == 6
    assert targets[:, 0].tolist() == [0.0, 1.0]


def test_augmented_labels_stay_in_the_image(tiny_dataset):
    _, tr, _ = check_dataset(tiny_dataset)
    ds = YoloDataset(tr, 64, augment=True, mosaic=1.0, seed=1)
    n = 0
    for i in range(len(ds)):
        img, lab = ds[i]
        assert img.shape == (3, 64, 64)
        x0, x1 = lab[:, 1] - lab[:, 3] / 2, lab[:, 1] + lab[:, 3] / 2
        assert (x0 >= -1e-3).all() and (x1 <= 64 + 1e-3).all()
        n += len(lab)
    assert n > 0
    # Same seed and epoch, same sample.
    a, b = ds[3], YoloDataset(tr, 64, augment=True, mosaic=1.0, seed=1)[3]
    assert torch.equal(a[0], b[0])


def _refused(path, *needles):
    with pytest.raises(DatasetError) as e:
        check_dataset(path)
    msg = str(e.value)
    for n in needles:
        assert n in msg, msg
    return msg


def test_bad_datasets_are_refused_with_file_and_line(tiny_dataset):
    root = os.path.dirname(tiny_dataset)
    lab = lambda i: os.path.join(root, "labels", f"{i:04d}.txt")  # noqa: E731
    with open(lab(0), "a") as f:
        f.write("0 0.5 0.5 0.2\n")  # line 2: four fields
    with open(lab(1), "w") as f:
        f.write("0 0.5 0.5 0.2 0.2\n3 0.5 0.5 0.2 0.2\n")  # line 2: unknown class
    with open(lab(2), "w") as f:
        f.write("0 0.95 0.5 0.2 0.2\n")  # line 1: right edge at 1.05
    with open(lab(4), "w") as f:
        f.write("0 a 0.5 0.2 0.2\n")
    os.remove(lab(5))
    with open(os.path.join(root, "images", "0006.png"), "wb") as f:
        f.write(b"not a png")
    _refused(
        tiny_dataset,
        f"{lab(0)}:2: expected `class cx cy w h`",
        f"{lab(1)}:2: class 3 is not one of 0..0",
        f"{lab(2)}:1: box",
        f"{lab(4)}:1: not numbers",
        f"{lab(5)}: missing label file",
        "0006.png: unreadable image",
    )


def test_bad_yaml_is_refused(tmp_path):
    p = tmp_path / "data.yaml"
    p.write_text("train: train.txt\nnc: one\n")
    _refused(str(p), "data.yaml:2: nc must be an integer")
    p.write_text("train: nowhere.txt\nval: nowhere.txt\nnc: 1\n")
    _refused(str(p), "nowhere.txt: no such image folder or list")
