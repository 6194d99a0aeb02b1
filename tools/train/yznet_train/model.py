"""The yznet-yolov5(-tiny) detectors as PyTorch modules, built from data/yznet.toml.

The architecture is written once, as `graph(ops, spec, arch, x)`, a line-by-line port of
src/detector/yznet.rs and src/detector/yolov5_neck.rs that calls `ops.conv(name, ...)` etc.
Three interpreters run it: `Shapes` (construction: creates one Conv+BatchNorm per builder
convolution), `Torch` (the forward pass) and the ONNX writer in export.py. Every convolution
is keyed by the Rust builder's layer name (`backbone.m3.dw`, `neck.17.cv3`, `detect.m.0`), so
the folded weights export under exactly the initializer names the Rust builder asks for
(`{name}.weight`, `{name}.bias`).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


def make_divisible(v: float, d: int) -> int:
    """torchvision's _make_divisible (yznet.rs make_divisible)."""
    n = max(int((v + d / 2) // d) * d, d)
    if n < 0.9 * v:
        n += d
    return n


@dataclass
class GraphSpec:
    spec: dict
    arch: str
    classes: int
    anchors: list  # per level [w0, h0, w1, h1, ...] in input pixels

    @property
    def graph(self) -> dict:
        return self.spec["graphs"][self.arch]


def load_spec(path: str, arch: str, classes: int | None = None) -> tuple[GraphSpec, str]:
    """Reads the spec; `classes` overrides the graph's class count. Returns the spec and the
    text of a spec file with that count (for `rpeod --spec`)."""
    with open(path, "rb") as f:
        text = f.read().decode()
    spec = tomllib.loads(text)
    if arch not in spec.get("graphs", {}):
        raise ValueError(f"{path}: no graph `{arch}` (known: {', '.join(spec.get('graphs', {}))})")
    g = spec["graphs"][arch]
    nc = g["classes"] if classes is None else classes
    g["classes"] = nc
    return GraphSpec(spec, arch, nc, g["anchors"]), spec_with_classes(text, arch, nc)


def spec_with_classes(text: str, arch: str, classes: int) -> str:
    """The spec text with `classes` of `[graphs.<arch>]` set (other graphs untouched)."""
    head = f"[graphs.{arch}]"
    start = text.index(head)
    nxt = text.find("\n[", start + len(head))
    end = len(text) if nxt < 0 else nxt
    section = re.sub(r"(?m)^classes\s*=\s*\d+", f"classes = {classes}", text[start:end])
    return text[:start] + section + text[end:]


def scale_ch(c: int, width: float) -> int:
    return max(math.ceil(c * width / 8) * 8, 8)


def scale_n(n: int, depth: float) -> int:
    return max(round(n * depth), 1)


# ---- the architecture, as the Rust builder writes it --------------------------------------


def backbone(g, spec: dict, x):
    bs = spec["backbone"]
    layers = {}
    st = bs["stem"]
    x = g.conv("backbone.stem", x, st["out"], st["kernel"], st["stride"], 1, "hardswish")
    layers["stem"] = x
    for i, m in enumerate(bs["modules"]):
        name = f"m{i + 1}"
        x = inverted_residual(g, f"backbone.{name}", x, m, bs)
        layers[name] = x
    x = g.conv("backbone.head_conv", x, bs["head_conv"], 1, 1, 1, "hardswish")
    layers["head_conv"] = x
    return layers


def inverted_residual(g, name: str, x, m: dict, bs: dict):
    d = bs["channel_divisor"]
    cin = g.channels(x)
    hidden = make_divisible(cin * m["expansion"], d)
    y = x
    if hidden != cin:
        y = g.conv(f"{name}.expand", y, hidden, 1, 1, 1, "hardswish")
    y = g.conv(f"{name}.dw", y, hidden, m["kernel"], m["stride"], hidden, "hardswish")
    squeeze = make_divisible(hidden / bs["se_reduction"], d)
    p = g.global_avg_pool(f"{name}.se.pool", y)
    s = g.conv(f"{name}.se.fc1", p, squeeze, 1, 1, 1, "relu")
    s = g.conv(f"{name}.se.fc2", s, hidden, 1, 1, 1, "hardsigmoid")
    y = g.binary(f"{name}.se.scale", "Mul", y, s)
    y = g.conv(f"{name}.project", y, m["out"], 1, 1, 1, None)
    if m["stride"] == 1 and cin == m["out"]:
        y = g.binary(f"{name}.add", "Add", x, y)
    return y


def c3(g, name: str, x, c2: int, n: int, shortcut: bool):
    c_ = c2 // 2
    y = g.conv(f"{name}.cv1", x, c_, 1, 1, 1, "silu")
    for i in range(n):
        m = f"{name}.m.{i}"
        t = g.conv(f"{m}.cv1", y, c_, 1, 1, 1, "silu")
        t = g.conv(f"{m}.cv2", t, c_, 3, 1, 1, "silu")
        y = g.binary(f"{m}.add", "Add", y, t) if shortcut else t
    z = g.conv(f"{name}.cv2", x, c_, 1, 1, 1, "silu")
    cat = g.concat(f"{name}.cat", [y, z])
    return g.conv(f"{name}.cv3", cat, c2, 1, 1, 1, "silu")


def sppf(g, name: str, x, c2: int):
    c_ = g.channels(x) // 2
    a = g.conv(f"{name}.cv1", x, c_, 1, 1, 1, "silu")
    y1 = g.max_pool(f"{name}.m1", a, 5)
    y2 = g.max_pool(f"{name}.m2", y1, 5)
    y3 = g.max_pool(f"{name}.m3", y2, 5)
    cat = g.concat(f"{name}.cat", [a, y1, y2, y3])
    return g.conv(f"{name}.cv2", cat, c2, 1, 1, 1, "silu")


def graph(g, gs: GraphSpec, x):
    """The detection graph; returns the three raw head maps (Detect convolutions)."""
    spec, gr = gs.spec, gs.graph
    layers = backbone(g, spec, x)
    p3, p4, p5 = (layers[t] for t in gr["taps"])
    w, dm = gr["width_multiple"], gr["depth_multiple"]
    ch = lambda c: scale_ch(c, w)  # noqa: E731
    n3 = scale_n(3, dm)
    s5 = sppf(g, "neck.sppf", p5, ch(1024))
    h10 = g.conv("neck.10", s5, ch(512), 1, 1, 1, "silu")
    u = g.upsample("neck.11", h10)
    h13 = c3(g, "neck.13", g.concat("neck.12", [u, p4]), ch(512), n3, False)
    h14 = g.conv("neck.14", h13, ch(256), 1, 1, 1, "silu")
    u = g.upsample("neck.15", h14)
    out3 = c3(g, "neck.17", g.concat("neck.16", [u, p3]), ch(256), n3, False)
    d = g.conv("neck.18", out3, ch(256), 3, 2, 1, "silu")
    out4 = c3(g, "neck.20", g.concat("neck.19", [d, h14]), ch(512), n3, False)
    d = g.conv("neck.21", out4, ch(512), 3, 2, 1, "silu")
    out5 = c3(g, "neck.23", g.concat("neck.22", [d, h10]), ch(1024), n3, False)
    no = gs.classes + 5
    return [
        g.conv(f"detect.m.{i}", f, len(gs.anchors[i]) // 2 * no, 1, 1, 1, None, head=True)
        for i, f in enumerate([out3, out4, out5])
    ]


# ---- interpreters ---------------------------------------------------------------------------


class ConvBN(nn.Module):
    """A builder convolution: Conv (no bias) + BatchNorm, folded into one conv at export; the
    Detect convolutions (`head`) have a bias and no BatchNorm, as in YOLOv5."""

    def __init__(self, cin, cout, k, s, groups, act, head=False):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, s, k // 2, groups=groups, bias=head)
        self.bn = None if head else nn.BatchNorm2d(cout, eps=1e-3, momentum=0.03)
        self.act = act

    def forward(self, x):
        x = self.conv(x)
        if self.bn is not None:
            x = self.bn(x)
        return activation(x, self.act)

    def folded(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(weight, bias) of the equivalent single convolution."""
        w = self.conv.weight.detach()
        if self.bn is None:
            return w.clone(), self.conv.bias.detach().clone()
        bn = self.bn
        scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
        return w * scale[:, None, None, None], bn.bias.detach() - bn.running_mean * scale


def activation(x, act):
    if act is None:
        return x
    if act == "hardswish":
        return F.hardswish(x)
    if act == "hardsigmoid":
        return F.hardsigmoid(x)
    if act == "relu":
        return F.relu(x)
    if act == "silu":
        return F.silu(x)
    raise ValueError(act)


def key(name: str) -> str:
    """ModuleDict keys cannot hold dots."""
    return name.replace(".", "__")


class Shapes:
    """Construction: values are channel counts; records each convolution's module."""

    def __init__(self):
        self.convs: dict[str, ConvBN] = {}

    def channels(self, x):
        return x

    def conv(self, name, x, cout, k, s, groups, act, head=False):
        self.convs[name] = ConvBN(x, cout, k, s, groups, act, head)
        return cout

    def global_avg_pool(self, name, x):
        return x

    def binary(self, name, op, a, b):
        return max(a, b)

    def max_pool(self, name, x, k):
        return x

    def concat(self, name, xs):
        return sum(xs)

    def upsample(self, name, x):
        return x


class Torch:
    """The forward pass."""

    def __init__(self, convs: nn.ModuleDict):
        self.convs = convs

    def channels(self, x):
        return x.shape[1]

    def conv(self, name, x, cout, k, s, groups, act, head=False):
        return self.convs[key(name)](x)

    def global_avg_pool(self, name, x):
        return x.mean((2, 3), keepdim=True)

    def binary(self, name, op, a, b):
        return a * b if op == "Mul" else a + b

    def max_pool(self, name, x, k):
        return F.max_pool2d(x, k, 1, k // 2)

    def concat(self, name, xs):
        return torch.cat(xs, 1)

    def upsample(self, name, x):
        return F.interpolate(x, scale_factor=2, mode="nearest")


class Detector(nn.Module):
    """A detection graph of the spec. `forward` returns the raw head maps
    `[b, na, ny, nx, 5 + classes]` per level; `decode` turns them into the exported
    `[b, boxes, 5 + classes]` (xywh in input pixels, sigmoid scores)."""

    strides = (8, 16, 32)

    def __init__(self, gs: GraphSpec):
        super().__init__()
        self.gs = gs
        shapes = Shapes()
        graph(shapes, gs, 3)
        self.convs = nn.ModuleDict({key(n): m for n, m in shapes.convs.items()})
        self.names = list(shapes.convs)
        self.nc = gs.classes
        self.no = gs.classes + 5
        self.na = len(gs.anchors[0]) // 2
        a = torch.tensor(gs.anchors, dtype=torch.float32).view(3, self.na, 2)
        self.register_buffer("anchors", a)
        self._init()

    def _init(self):
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eps, m.momentum = 1e-3, 0.03
        # Detect priors (YOLOv5's, from RetinaNet's): about 8 objects per 640 image in
        # objectness, 0.6 / classes in the class scores, so the first steps are not spent
        # unlearning a 50 % score at every cell.
        for i, s in enumerate(self.strides):
            b = self.convs[key(f"detect.m.{i}")].conv.bias.data.view(self.na, self.no)
            b[:, 4] += math.log(8 / (640 / s) ** 2)
            b[:, 5:] += math.log(0.6 / (self.nc - 0.99)) if self.nc > 1 else 0.0

    def forward(self, x):
        maps = graph(Torch(self.convs), self.gs, x)
        out = []
        for y in maps:
            b, _, ny, nx = y.shape
            out.append(y.view(b, self.na, self.no, ny, nx).permute(0, 1, 3, 4, 2).contiguous())
        return out

    def decode(self, maps):
        res = []
        for i, y in enumerate(maps):
            b, na, ny, nx, no = y.shape
            stride = self.strides[0] * maps[0].shape[2] / ny
            gy, gx = torch.meshgrid(
                torch.arange(ny, device=y.device), torch.arange(nx, device=y.device), indexing="ij"
            )
            grid = torch.stack((gx, gy), -1).view(1, 1, ny, nx, 2).float() - 0.5
            ag = self.anchors[i].view(1, na, 1, 1, 2)
            s = y.sigmoid()
            xy = (s[..., :2] * 2 + grid) * stride
            wh = (s[..., 2:4] * 2) ** 2 * ag
            res.append(torch.cat((xy, wh, s[..., 4:]), -1).view(b, -1, no))
        return torch.cat(res, 1)

    def folded_state(self) -> dict[str, torch.Tensor]:
        """`{name}.weight` / `{name}.bias` of every builder convolution, BatchNorm folded."""
        out = {}
        for n in self.names:
            w, b = self.convs[key(n)].folded()
            out[f"{n}.weight"] = w.float().contiguous()
            out[f"{n}.bias"] = b.float().contiguous()
        return out
