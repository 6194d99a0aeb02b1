"""Exports a trained detector: safetensors under the Rust builder's names (for
`rpeod ... --arch NAME --spec SPEC --weights FILE`) and an ONNX model (for `rpeod detect --model`).

The ONNX graph is written by a third interpreter of model.graph that emits the same nodes as
src/detector/graph_builder.rs (opset 17, Conv with folded BatchNorm, HardSwish, Sigmoid + Mul for
SiLU, Resize with `sizes`, Split with a `split` input, the decoded Detect), so the two paths
load the same parameters into the same graph.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper
from safetensors.numpy import save_file

from .model import Detector, graph

OPSET = 17


class OnnxWriter:
    """Values are names; shapes tracked as in the Rust builder."""

    def __init__(self, params: dict[str, np.ndarray], input_shape):
        self.params = params
        self.nodes, self.inits, self.shapes = [], [], {"images": list(input_shape)}

    def _push(self, name, op, inputs, output, shape, **attrs):
        self.nodes.append(helper.make_node(op, inputs, [output], name=name, **attrs))
        self.shapes[output] = shape
        return output

    def constant(self, name, arr):
        arr = np.asarray(arr)
        self.inits.append(numpy_helper.from_array(arr, name))
        self.shapes[name] = list(arr.shape)
        return name

    def channels(self, x):
        return self.shapes[x][1]

    def conv(self, name, x, cout, k, s, groups, act, head=False):
        n, _, h, w = self.shapes[x]
        p = k // 2
        oh, ow = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
        wn, bn = f"{name}.weight", f"{name}.bias"
        self.constant(wn, self.params[wn].astype(np.float32))
        self.constant(bn, self.params[bn].astype(np.float32))
        pre = name if act is None else f"{name}.conv"
        y = self._push(
            name, "Conv", [x, wn, bn], pre, [n, cout, oh, ow],
            kernel_shape=[k, k], strides=[s, s], pads=[p] * 4, group=groups,
        )
        return self.activation(name, y, act)

    def activation(self, name, x, act):
        s = self.shapes[x]
        if act is None:
            return x
        if act == "relu":
            return self._push(f"{name}.relu", "Relu", [x], name, s)
        if act == "hardswish":
            return self._push(f"{name}.hardswish", "HardSwish", [x], name, s)
        if act == "hardsigmoid":
            return self._push(f"{name}.hardsigmoid", "HardSigmoid", [x], name, s, alpha=1 / 6, beta=0.5)
        if act == "silu":
            sig = self._push(f"{name}.sigmoid", "Sigmoid", [x], f"{name}.sigmoid", s)
            return self._push(f"{name}.mul", "Mul", [x, sig], name, s)
        raise ValueError(act)

    def binary(self, name, op, a, b):
        sa, sb = self.shapes[a], self.shapes[b]
        out = sa if np.prod(sa) >= np.prod(sb) else sb
        return self._push(name, op, [a, b], name, out)

    def binary_scalar(self, name, op, x, c):
        k = self.constant(f"{name}.k", np.array([c], np.float32))
        return self.binary(name, op, x, k)

    def global_avg_pool(self, name, x):
        s = self.shapes[x][:2] + [1, 1]
        return self._push(name, "GlobalAveragePool", [x], name, s)

    def max_pool(self, name, x, k):
        p = k // 2
        return self._push(name, "MaxPool", [x], name, self.shapes[x], kernel_shape=[k, k], strides=[1, 1], pads=[p] * 4)

    def concat(self, name, xs, axis=1):
        s = list(self.shapes[xs[0]])
        s[axis] = sum(self.shapes[x][axis] for x in xs)
        return self._push(name, "Concat", xs, name, s, axis=axis)

    def upsample(self, name, x):
        s = list(self.shapes[x])
        s[-2] *= 2
        s[-1] *= 2
        sz = self.constant(f"{name}.sizes", np.array(s, np.int64))
        return self._push(
            name, "Resize", [x, "", "", sz], name, s,
            mode="nearest", coordinate_transformation_mode="asymmetric", nearest_mode="floor",
        )

    def reshape(self, name, x, shape):
        c = self.constant(f"{name}.shape", np.array(shape, np.int64))
        return self._push(name, "Reshape", [x, c], name, list(shape))

    def transpose(self, name, x, perm):
        s = self.shapes[x]
        return self._push(name, "Transpose", [x], name, [s[p] for p in perm], perm=perm)

    def split(self, name, x, axis, sizes):
        c = self.constant(f"{name}.split", np.array(sizes, np.int64))
        outs = [f"{name}.{i}" for i in range(len(sizes))]
        self.nodes.append(helper.make_node("Split", [x, c], outs, name=name, axis=axis))
        for o, k in zip(outs, sizes):
            s = list(self.shapes[x])
            s[axis] = k
            self.shapes[o] = s
        return outs

    def detect(self, maps, det: Detector):
        """YOLOv5's exported Detect decoding, as yolov5_neck.rs `detect` writes it."""
        no, na, nc = det.no, det.na, det.nc
        p3 = self.shapes[maps[0]]
        levels = []
        for i, y in enumerate(maps):
            _, _, ny, nx = self.shapes[y]
            stride = 8.0 * (p3[2] / ny)
            r = self.reshape(f"detect.{i}.view", y, [1, na, no, ny, nx])
            t = self.transpose(f"detect.{i}.permute", r, [0, 1, 3, 4, 2])
            s = self._push(f"detect.{i}.sigmoid", "Sigmoid", [t], f"detect.{i}.sigmoid", self.shapes[t])
            parts = self.split(f"detect.{i}.split", s, 4, [2, 2, nc + 1])
            gy, gx = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
            grid = np.stack((gx, gy), -1).astype(np.float32) - 0.5
            grid = np.broadcast_to(grid, (1, na, ny, nx, 2)).copy()
            anc = det.anchors[i].cpu().numpy().astype(np.float32).reshape(1, na, 1, 1, 2)
            ag = np.broadcast_to(anc, (1, na, ny, nx, 2)).copy()
            g = self.constant(f"detect.{i}.grid", grid)
            a = self.constant(f"detect.{i}.anchor_grid", ag)
            xy = self.binary_scalar(f"detect.{i}.xy2", "Mul", parts[0], 2.0)
            xy = self.binary(f"detect.{i}.xyg", "Add", xy, g)
            xy = self.binary_scalar(f"detect.{i}.xys", "Mul", xy, stride)
            wh = self.binary_scalar(f"detect.{i}.wh2", "Mul", parts[1], 2.0)
            wh = self.binary_scalar(f"detect.{i}.whp", "Pow", wh, 2.0)
            wh = self.binary(f"detect.{i}.wha", "Mul", wh, a)
            cat = self.concat(f"detect.{i}.cat", [xy, wh, parts[2]], 4)
            levels.append(self.reshape(f"detect.{i}.flat", cat, [1, na * ny * nx, no]))
        return self.concat("output0", levels, 1)


def folded_numpy(det: Detector) -> dict[str, np.ndarray]:
    return {k: v.cpu().numpy() for k, v in det.folded_state().items()}


def export_safetensors(det: Detector, path: str) -> None:
    save_file(folded_numpy(det), path)


def export_onnx(det: Detector, path: str, size: int) -> None:
    w = OnnxWriter(folded_numpy(det), [1, 3, size, size])
    maps = graph(w, det.gs, "images")
    out = w.detect(maps, det)
    vi = lambda n, s: helper.make_tensor_value_info(n, TensorProto.FLOAT, s)  # noqa: E731
    g = helper.make_graph(w.nodes, det.gs.arch, [vi("images", [1, 3, size, size])], [vi(out, w.shapes[out])], w.inits)
    m = helper.make_model(g, producer_name="rpeod tools/train", opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    onnx.save(m, path)
