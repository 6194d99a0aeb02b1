#!/usr/bin/env python3
"""YOLOv5n vs yznet-yolov5 vs yznet-yolov5-tiny on the rpeod CPU engine, side by side, plus
onnxruntime on the same graphs as a check of both parity and speed.

usage: yznet_bench.py [--rpeod BIN] [--sizes 640,320] [--threads 1,2] [--iters 20] [--rounds 2]

For every (size, threads) the three models run in turn for --rounds rounds (best median kept, the
machine may be shared): YOLOv5n from shared/models/yolov5n/yolov5n.onnx (other sizes through
detector_bench.size_variant), the YZNet graphs through `rpeod detect-bench --arch` (random seeded
weights). Each YZNet graph is also saved as ONNX (`rpeod model-info --arch A --save-onnx`) and run
by onnxruntime 1.32 on the same golden input: the max abs difference of the raw outputs relative
to their scale is printed (the parity check for the built graphs), and onnxruntime's latency.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from detector_bench import SHARED, ROOT, golden, ort_bench, size_variant  # noqa: E402
import numpy as np  # noqa: E402
import onnxruntime as ort  # noqa: E402

ARCHS = ['yznet-yolov5', 'yznet-yolov5-tiny']


def run(cmd):
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f'{" ".join(cmd)} failed: {r.stderr}')
    return r.stdout


def bench(binary, what, size, threads, iters, save=None):
    src = ['--arch', what] if what in ARCHS else ['--model', what]
    cmd = [binary, '-q', 'detect-bench', *src, '--size', str(size), '--threads', str(threads),
           '--iters', str(iters), '--json']
    if save:
        cmd += ['--save-output', save]
    return json.loads(run(cmd))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--rpeod', default=os.path.join(ROOT, 'target', 'release', 'rpeod'))
    ap.add_argument('--sizes', default='640,320')
    ap.add_argument('--threads', default='1,2')
    ap.add_argument('--iters', type=int, default=20)
    ap.add_argument('--rounds', type=int, default=2)
    a = ap.parse_args()
    tmp = tempfile.mkdtemp()
    yolo = os.path.join(SHARED, 'models', 'yolov5n', 'yolov5n.onnx')
    rows = []
    for size in map(int, a.sizes.split(',')):
        models = {'yolov5n': size_variant(yolo, size)}
        for arch in ARCHS:
            path = os.path.join(tmp, f'{arch}_{size}.onnx')
            run([a.rpeod, '-q', 'model-info', '--arch', arch, '--size', str(size), '--save-onnx', path])
            models[arch] = path
            # Parity of the built graph: rpeod vs onnxruntime on the golden input.
            out = os.path.join(tmp, f'{arch}_{size}.bin')
            r = bench(a.rpeod, arch, size, 1, 1, save=out)
            mine = np.fromfile(out, dtype='<f4').reshape(r['output_shape'])
            sess = ort.InferenceSession(path, providers=['CPUExecutionProvider'])
            theirs = sess.run(None, {sess.get_inputs()[0].name: golden(size)})[0]
            scale = float(np.abs(theirs).max())
            err = float(np.abs(mine - theirs).max())
            print(json.dumps({'parity': arch, 'size': size, 'max_abs_err': err, 'scale': scale,
                              'rel': err / scale}), flush=True)
        for threads in map(int, a.threads.split(',')):
            best = {}
            for _ in range(a.rounds):
                for name, path in models.items():
                    what = path if name == 'yolov5n' else name
                    r = bench(a.rpeod, what, size, threads, a.iters)
                    if name not in best or r['ms_median'] < best[name]['ms_median']:
                        best[name] = r
                    o = ort_bench(path, size, threads, a.iters)
                    key = name + ' (onnxruntime)'
                    if key not in best or o['ms_median'] < best[key]['ms_median']:
                        best[key] = o
            for name, r in best.items():
                row = {'model': name, 'size': size, 'threads': threads,
                       'ms_median': r['ms_median'], 'ms_p95': r['ms_p95']}
                rows.append(row)
                print(json.dumps(row), flush=True)
    print('\n| model | size | threads | median / p95 (ms) |', file=sys.stderr)
    print('| --- | --- | --- | --- |', file=sys.stderr)
    for r in rows:
        print(f"| {r['model']} | {r['size']} | {r['threads']} | {r['ms_median']:.1f} / {r['ms_p95']:.1f} |",
              file=sys.stderr)


if __name__ == '__main__':
    main()
