#!/usr/bin/env python3
"""Side-by-side latency of `rpeod detect-bench` and onnxruntime on the same model and machine.

usage: detector_bench.py [--rpeod BIN] [--model ONNX] [--sizes 640,320] [--threads 1,2] [--iters 30]
                         [--rounds 2]

For every (size, threads) both engines run the same golden input (x[i] = ((i*7919) % 256)/255),
3 warm-up runs then --iters timed runs; onnxruntime with intra_op_num_threads = threads,
inter_op_num_threads = 1 and all graph optimisations. The two engines alternate for --rounds
rounds and each reports its best median (the machine may be shared; a round disturbed by another
process is discarded that way). Prints a table and one JSON line per configuration with
ms_median, ms_p95 for both and the ratio rpeod / onnxruntime.

The shared YOLOv5n export has its grid sizes baked in (640 only), so for other sizes a variant is
written to /tmp: input dims, Resize targets, Detect-head reshapes and grid constants rescaled (grid
and anchor-grid constants are sliced; they do not depend on the image size). numpy, onnx and
onnxruntime are installed into target/bench-venv on first use.
"""
import argparse
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_env import ensure  # noqa: E402

ensure(["numpy", "onnx", "onnxruntime"], ["numpy", "onnx", "onnxruntime"])
import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SHARED = os.environ.get('RPEOD_SHARED', os.path.join(ROOT, '..', 'shared'))


def size_variant(model_path, size, base=640):
    """A copy of a fixed-size YOLOv5 export that runs at `size` x `size`."""
    if size == base:
        return model_path
    if size % 32:
        sys.exit('--sizes must be multiples of 32')
    f = size / base
    m = onnx.load(model_path)
    g = m.graph
    for vi in list(g.input) + list(g.output):
        dims = vi.type.tensor_type.shape.dim
        if vi.name == g.input[0].name:
            dims[2].dim_value = size
            dims[3].dim_value = size
        elif len(dims) == 3:  # [1, anchors, 85]: anchors scale with the area
            dims[1].dim_value = int(round(dims[1].dim_value * f * f))
        elif len(dims) == 5:  # [1, 3, h, w, 85] per head level
            dims[2].dim_value = int(dims[2].dim_value * f)
            dims[3].dim_value = int(dims[3].dim_value * f)
    for n in g.node:
        if n.op_type != 'Constant':
            continue
        t = n.attribute[0].t
        v = numpy_helper.to_array(t)
        new = None
        if v.dtype == np.float32 and v.shape == () and n.name.split('/')[-1].startswith('Constant') \
                and any(c.op_type == 'Floor' and n.output[0] in c.input for c in g.node):
            new = np.array(v * f, dtype=np.float32)  # Resize target height / width
        elif v.dtype == np.int64 and v.shape == (5,):
            new = np.array([v[0], v[1], v[2], int(v[3] * f), int(v[4] * f)], dtype=np.int64)
        elif v.dtype == np.int64 and v.shape == (3,) and v[2] > 5:
            new = np.array([v[0], int(round(v[1] * f * f)), v[2]], dtype=np.int64)
        elif v.dtype == np.float32 and v.ndim == 5:
            h, w = int(v.shape[2] * f), int(v.shape[3] * f)
            new = np.ascontiguousarray(v[:, :, :h, :w, :])
        if new is not None:
            t.CopyFrom(numpy_helper.from_array(new, t.name))
    out = f'/tmp/{os.path.splitext(os.path.basename(model_path))[0]}_{size}.onnx'
    onnx.save(m, out)
    return out


def golden(size):
    n = 3 * size * size
    return (((np.arange(n, dtype=np.int64) * 7919) % 256).astype(np.float32) / 255.0).reshape(1, 3, size, size)


def ort_bench(model, size, threads, iters):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(model, so, providers=['CPUExecutionProvider'])
    x = {sess.get_inputs()[0].name: golden(size)}
    for _ in range(3):
        sess.run(None, x)
    ts = []
    for _ in range(iters):
        t = time.perf_counter()
        sess.run(None, x)
        ts.append((time.perf_counter() - t) * 1e3)
    ts.sort()
    return {'ms_median': float(np.median(ts)), 'ms_p95': float(ts[round((len(ts) - 1) * 0.95)])}


def rpeod_bench(binary, model, size, threads, iters):
    cmd = [binary, '-q', 'detect-bench', '--model', model, '--size', str(size), '--threads', str(threads),
           '--iters', str(iters), '--json']
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f'rpeod failed: {r.stderr}')
    return json.loads(r.stdout)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--rpeod', default=os.path.join(ROOT, 'target', 'release', 'rpeod'))
    ap.add_argument('--model', default=os.path.join(SHARED, 'models', 'yolov5n', 'yolov5n.onnx'))
    ap.add_argument('--sizes', default='640,320')
    ap.add_argument('--threads', default='1,2')
    ap.add_argument('--iters', type=int, default=30)
    ap.add_argument('--rounds', type=int, default=2)
    a = ap.parse_args()
    print(f'onnxruntime {ort.__version__}, {os.cpu_count()} CPUs', file=sys.stderr)
    rows = []
    for size in map(int, a.sizes.split(',')):
        model = size_variant(a.model, size)
        for threads in map(int, a.threads.split(',')):
            best_r, best_o = None, None
            for _ in range(a.rounds):
                r = rpeod_bench(a.rpeod, model, size, threads, a.iters)
                o = ort_bench(model, size, threads, a.iters)
                if best_r is None or r['ms_median'] < best_r['ms_median']:
                    best_r = r
                if best_o is None or o['ms_median'] < best_o['ms_median']:
                    best_o = o
            row = {'size': size, 'threads': threads, 'iters': a.iters,
                   'rpeod_ms_median': best_r['ms_median'], 'rpeod_ms_p95': best_r['ms_p95'],
                   'ort_ms_median': best_o['ms_median'], 'ort_ms_p95': best_o['ms_p95'],
                   'ratio': best_r['ms_median'] / best_o['ms_median']}
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f'\n| size | threads | rpeod median / p95 (ms) | onnxruntime median / p95 (ms) | ratio |', file=sys.stderr)
    print('| --- | --- | --- | --- | --- |', file=sys.stderr)
    for r in rows:
        print(f"| {r['size']} | {r['threads']} | {r['rpeod_ms_median']:.1f} / {r['rpeod_ms_p95']:.1f} | "
              f"{r['ort_ms_median']:.1f} / {r['ort_ms_p95']:.1f} | {r['ratio']:.2f} |", file=sys.stderr)


if __name__ == '__main__':
    main()
