"""The exports agree with the Rust builder: `rpeod detect-bench --arch ... --weights` (the
safetensors through src/detector/yznet.rs) and `--model` (the ONNX export) give the PyTorch
model's output on the same input, per output column within the detector parity tests'
tolerance (1e-3 of the column's scale)."""

import json
import os
import subprocess

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from conftest import REPO
from yznet_train.export import export_onnx, export_safetensors
from yznet_train.model import Detector, load_spec

BIN = os.environ.get("RPEOD_BIN", os.path.join(REPO, "target", "release", "rpeod"))
SIZE = 96


def randomised(classes):
    gs, text = load_spec(os.path.join(REPO, "data", "yznet.toml"), "yznet-yolov5-tiny", classes)
    torch.manual_seed(5)
    det = Detector(gs)
    # Non-trivial BatchNorm statistics, so the folding is exercised.
    for m in det.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    return det.eval(), text


def bench_input():
    """The input `rpeod detect-bench` fills: x[i] = (i * 7919 mod 256) / 255."""
    n = 3 * SIZE * SIZE
    return ((np.arange(n, dtype=np.uint64) * 7919) % 256).astype(np.float32).reshape(1, 3, SIZE, SIZE) / 255


def run_bench(out, *args):
    r = subprocess.run([BIN, "-q", "detect-bench", "--size", str(SIZE), "--iters", "1", "--threads", "1", "--json", "--save-output", out, *args], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    shape = json.loads(r.stdout)["output_shape"]
    return np.fromfile(out, dtype="<f4").reshape(shape)


def assert_columns_close(got, want):
    got, want = got.reshape(-1, got.shape[-1]), want.reshape(-1, want.shape[-1])
    assert got.shape == want.shape
    worst = 0.0
    for c in range(want.shape[1]):
        scale = max(1.0, float(np.abs(want[:, c]).max()))
        err = float(np.abs(got[:, c] - want[:, c]).max())
        assert err <= 1e-3 * scale, f"column {c}: max error {err} (scale {scale})"
        worst = max(worst, err / scale)
    print(f"worst column error / scale: {worst:.2e}")


def test_safetensors_names_are_the_builders(tmp_path):
    det, _ = randomised(1)
    p = str(tmp_path / "w.safetensors")
    export_safetensors(det, p)
    names = set(load_file(p))
    assert "backbone.stem.weight" in names and "backbone.m3.se.fc2.bias" in names
    assert "neck.sppf.cv2.weight" in names and "detect.m.2.bias" in names
    assert not any("bn" in n or "running" in n for n in names)


@pytest.mark.skipif(not os.path.exists(BIN), reason=f"no rpeod binary at {BIN} (cargo build --release, or set RPEOD_BIN)")
def test_exports_agree_with_the_rust_builder(tmp_path):
    det, text = randomised(1)
    spec = tmp_path / "spec.toml"
    spec.write_text(text)
    st, onnx_path = str(tmp_path / "w.safetensors"), str(tmp_path / "m.onnx")
    export_safetensors(det, st)
    export_onnx(det, onnx_path, SIZE)
    with torch.no_grad():
        want = det.decode(det(torch.from_numpy(bench_input()))).numpy()
    built = run_bench(str(tmp_path / "a.bin"), "--arch", "yznet-yolov5-tiny", "--spec", str(spec), "--weights", st)
    loaded = run_bench(str(tmp_path / "b.bin"), "--model", onnx_path)
    assert built.shape == (1, 3 * (12 * 12 + 6 * 6 + 3 * 3), 6)
    assert_columns_close(built, want)
    assert_columns_close(loaded, want)
    assert_columns_close(loaded, built)
    # The scores are not all saturated or constant (a degenerate comparison).
    assert want[..., 4].std() > 1e-3
