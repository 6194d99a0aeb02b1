"""YOLO-format datasets: reading and checking `data.yaml`, image lists and label files, and the
training augmentation (mosaic, random scale and translation, HSV, horizontal flips).

`check_dataset` reads every label file and opens every image before training starts, and
refuses the dataset with each problem's file and line (missing or malformed label files, boxes
outside [0, 1], unknown class ids, unreadable images).
"""

from __future__ import annotations

import ast
import os
import random
from dataclasses import dataclass, field

import numpy as np
import torch
from PIL import Image

IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp")


class DatasetError(ValueError):
    """A dataset that cannot be trained on; the message lists `file:line: reason` entries."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        more = f"\n... and {len(problems) - 20} more" if len(problems) > 20 else ""
        super().__init__("invalid dataset:\n" + "\n".join(problems[:20]) + more)


def read_data_yaml(path: str) -> dict:
    """The keys YOLO's data.yaml uses (`path`, `train`, `val`, `nc`, `names`): one
    `key: value` per line, lists as Python/YAML flow literals."""
    out = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            if ":" not in line:
                raise DatasetError([f"{path}:{n}: expected `key: value`"])
            k, v = (s.strip() for s in line.split(":", 1))
            if k in ("nc",):
                try:
                    out[k] = int(v)
                except ValueError:
                    raise DatasetError([f"{path}:{n}: nc must be an integer, not `{v}`"]) from None
            elif k == "names":
                try:
                    out[k] = list(ast.literal_eval(v))
                except (ValueError, SyntaxError):
                    raise DatasetError([f"{path}:{n}: names must be a list like ['target']"]) from None
            else:
                out[k] = v.strip("'\"")
    for k in ("train", "val"):
        if k not in out:
            raise DatasetError([f"{path}: no `{k}:` entry"])
    if "nc" not in out:
        out["nc"] = len(out.get("names", []))
    if out["nc"] <= 0:
        raise DatasetError([f"{path}: nc (or names) must give at least one class"])
    root = os.path.join(os.path.dirname(os.path.abspath(path)), out.get("path", "."))
    out["root"] = os.path.normpath(root)
    return out


def image_list(root: str, entry: str) -> list[str]:
    """Images of a split: a folder, or a text file listing images (relative to `root`)."""
    p = os.path.join(root, entry)
    if os.path.isdir(p):
        return sorted(os.path.join(p, f) for f in os.listdir(p) if f.lower().endswith(IMAGE_EXT))
    if not os.path.isfile(p):
        raise DatasetError([f"{p}: no such image folder or list"])
    with open(p) as f:
        return [os.path.normpath(os.path.join(root, line.strip())) for line in f if line.strip()]


def label_path(image: str) -> str:
    """YOLO's convention: the last `images` folder of the path becomes `labels`, `.txt`."""
    head, sep, tail = image.rpartition(os.sep + "images" + os.sep)
    base = head + os.sep + "labels" + os.sep + tail if sep else image
    return os.path.splitext(base)[0] + ".txt"


def parse_labels(text: str, path: str, nc: int) -> tuple[np.ndarray, list[str]]:
    """Rows (class, cx, cy, w, h) of a label file and its problems."""
    rows, problems = [], []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        where = f"{path}:{n}"
        if len(parts) != 5:
            problems.append(f"{where}: expected `class cx cy w h`, got {len(parts)} fields")
            continue
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            problems.append(f"{where}: not numbers: `{line.strip()}`")
            continue
        c, cx, cy, w, h = vals
        if c != int(c) or not 0 <= c < nc:
            problems.append(f"{where}: class {parts[0]} is not one of 0..{nc - 1}")
            continue
        eps = 1e-6
        if not (w > 0 and h > 0) or min(cx - w / 2, cy - h / 2) < -eps or max(cx + w / 2, cy + h / 2) > 1 + eps:
            problems.append(f"{where}: box {parts[1:]} is not inside [0, 1]")
            continue
        rows.append(vals)
    return np.array(rows, np.float32).reshape(-1, 5), problems


def format_labels(rows: np.ndarray) -> str:
    return "".join(f"{int(r[0])} {r[1]:.6f} {r[2]:.6f} {r[3]:.6f} {r[4]:.6f}\n" for r in rows)


@dataclass
class Split:
    images: list[str]
    labels: list[np.ndarray] = field(default_factory=list)


def check_dataset(yaml_path: str, nc: int | None = None) -> tuple[dict, Split, Split]:
    """Reads and checks both splits; raises DatasetError naming every problem."""
    cfg = read_data_yaml(yaml_path)
    nc = cfg["nc"] if nc is None else nc
    problems, splits = [], []
    for key in ("train", "val"):
        try:
            imgs = image_list(cfg["root"], cfg[key])
        except DatasetError as e:
            problems += e.problems
            imgs = []
        if not imgs:
            problems.append(f"{yaml_path}: the {key} split has no images")
        split = Split(imgs)
        for im in imgs:
            lp = label_path(im)
            try:
                with open(lp) as f:
                    rows, p = parse_labels(f.read(), lp, nc)
                problems += p
            except OSError as e:
                problems.append(f"{lp}: missing label file for {im} ({e.strerror})")
                rows = np.zeros((0, 5), np.float32)
            try:
                with Image.open(im) as img:
                    img.verify()
            except Exception as e:  # PIL raises many kinds for a bad file
                problems.append(f"{im}: unreadable image ({e})")
            split.labels.append(rows)
        splits.append(split)
    if problems:
        raise DatasetError(problems)
    return cfg, splits[0], splits[1]


def load_rgb(path: str) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def letterbox(img: np.ndarray, size: int) -> tuple[np.ndarray, float, tuple[int, int]]:
    """Resized to fit `size` (long side), centred on grey 114; returns scale and padding."""
    h, w = img.shape[:2]
    r = size / max(h, w)
    nw, nh = round(w * r), round(h * r)
    if (nw, nh) != (w, h):
        img = np.asarray(Image.fromarray(img).resize((nw, nh), Image.BILINEAR))
    out = np.full((size, size, 3), 114, np.uint8)
    left, top = (size - nw) // 2, (size - nh) // 2
    out[top : top + nh, left : left + nw] = img
    return out, r, (left, top)


def hsv_jitter(img: np.ndarray, rng: random.Random, h=0.015, s=0.7, v=0.4) -> np.ndarray:
    hsv = np.asarray(Image.fromarray(img).convert("HSV")).astype(np.float32)
    gains = [1 + rng.uniform(-1, 1) * g for g in (h, s, v)]
    hsv[..., 0] = (hsv[..., 0] * gains[0]) % 256
    hsv[..., 1:] = np.clip(hsv[..., 1:] * gains[1:], 0, 255)
    return np.asarray(Image.fromarray(hsv.astype(np.uint8), "HSV").convert("RGB"))


class YoloDataset(torch.utils.data.Dataset):
    """Images letterboxed to `size`, labels as (class, cx, cy, w, h) in pixels. With `augment`:
    mosaic of four images (probability `mosaic`), a random scale and shift, HSV and flips."""

    def __init__(self, split: Split, size: int, augment: bool, mosaic: float = 1.0, seed: int = 0):
        self.split, self.size, self.augment, self.mosaic = split, size, augment, mosaic
        self.seed, self.epoch = seed, 0

    def __len__(self):
        return len(self.split.images)

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        img, r, (left, top) = letterbox(load_rgb(self.split.images[i]), self.size)
        h, w = load_hw(self.split.images[i])
        lab = self.split.labels[i].copy()
        lab[:, 1] = lab[:, 1] * w * r + left
        lab[:, 2] = lab[:, 2] * h * r + top
        lab[:, 3] *= w * r
        lab[:, 4] *= h * r
        return img, lab

    def __getitem__(self, i):
        if not self.augment:
            img, lab = self._load(i)
            return to_tensor(img), torch.from_numpy(lab)
        rng = random.Random(hash((self.seed, self.epoch, i)))
        s = self.size
        if rng.random() < self.mosaic:
            idx = [i] + [rng.randrange(len(self)) for _ in range(3)]
            canvas = np.full((2 * s, 2 * s, 3), 114, np.uint8)
            labs = []
            for k, j in enumerate(idx):
                im, lab = self._load(j)
                ox, oy = (k % 2) * s, (k // 2) * s
                canvas[oy : oy + s, ox : ox + s] = im
                lab[:, 1] += ox
                lab[:, 2] += oy
                labs.append(lab)
            img, lab = canvas, np.concatenate(labs)
        else:
            img, lab = self._load(i)
        img, lab = random_affine(img, lab, s, rng)
        img = hsv_jitter(img, rng)
        if rng.random() < 0.5:
            img = img[:, ::-1].copy()
            lab[:, 1] = s - lab[:, 1]
        return to_tensor(img), torch.from_numpy(lab)


_HW: dict[str, tuple[int, int]] = {}


def load_hw(path: str) -> tuple[int, int]:
    if path not in _HW:
        with Image.open(path) as im:
            _HW[path] = (im.height, im.width)
    return _HW[path]


def random_affine(img: np.ndarray, lab: np.ndarray, size: int, rng: random.Random, scale=0.5, translate=0.1):
    """Scales the image by 1 +- `scale` (relative to fitting it into `size`), shifts it by up
    to `translate` of the output, crops to `size`; boxes are clipped and tiny remnants
    (under 2 px, or under 20 % of their area) dropped."""
    h, w = img.shape[:2]
    g = size / max(h, w) * rng.uniform(1 - scale, 1 + scale)
    nw, nh = max(1, round(w * g)), max(1, round(h * g))
    im = np.asarray(Image.fromarray(img).resize((nw, nh), Image.BILINEAR))
    cx = (size - nw) / 2 + rng.uniform(-translate, translate) * size
    cy = (size - nh) / 2 + rng.uniform(-translate, translate) * size
    ox, oy = int(round(cx)), int(round(cy))
    out = np.full((size, size, 3), 114, np.uint8)
    x0, y0 = max(ox, 0), max(oy, 0)
    x1, y1 = min(ox + nw, size), min(oy + nh, size)
    if x1 > x0 and y1 > y0:
        out[y0:y1, x0:x1] = im[y0 - oy : y1 - oy, x0 - ox : x1 - ox]
    if len(lab) == 0:
        return out, lab
    b = np.stack(
        [lab[:, 1] - lab[:, 3] / 2, lab[:, 2] - lab[:, 4] / 2, lab[:, 1] + lab[:, 3] / 2, lab[:, 2] + lab[:, 4] / 2], 1
    )
    b = b * g + np.array([ox, oy, ox, oy])
    area0 = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    b = b.clip(0, size)
    bw, bh = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    keep = (bw > 2) & (bh > 2) & (bw * bh > 0.2 * area0)
    b, cls = b[keep], lab[keep, 0]
    out_lab = np.stack([cls, (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2, b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], 1)
    return out, out_lab.astype(np.float32).reshape(-1, 5)


def to_tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float() / 255.0


def collate(batch):
    """Images `[b, 3, s, s]` and targets `[n, 6]` = (image index, class, cx, cy, w, h)."""
    imgs = torch.stack([b[0] for b in batch])
    ts = [torch.cat((torch.full((len(b[1]), 1), float(i)), b[1]), 1) for i, b in enumerate(batch)]
    return imgs, torch.cat(ts) if ts else torch.zeros(0, 6)
