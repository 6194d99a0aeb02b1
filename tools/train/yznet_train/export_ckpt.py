"""Exports a checkpoint's EMA weights: `python -m yznet_train.export_ckpt CKPT OUT_DIR [--size S]`
writes OUT_DIR/model.onnx, model.safetensors and spec.toml."""

import argparse
import os

from .export import export_onnx, export_safetensors
from .train import load_checkpoint


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("ckpt")
    p.add_argument("out")
    p.add_argument("--size", type=int, default=640, help="input size of the ONNX export")
    a = p.parse_args(argv)
    det, text = load_checkpoint(a.ckpt)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "spec.toml"), "w") as f:
        f.write(text)
    export_safetensors(det, os.path.join(a.out, "model.safetensors"))
    export_onnx(det, os.path.join(a.out, "model.onnx"), a.size)
    print(f"exported {a.out}: model.onnx ({a.size}x{a.size}), model.safetensors, spec.toml")


if __name__ == "__main__":
    main()
