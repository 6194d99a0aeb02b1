#!/usr/bin/env python3
"""COCO mAP of `rpeod detect` on a YOLO-format image set, scored with pycocotools.

usage: detector_map.py [--rpeod BIN] [--model ONNX] [--images DIR] [--labels DIR] [--out DETS.json]
                       [--threads N] [--reference reference.json] [--max-diff D]

Runs `rpeod detect --json` with YOLOv5 val.py settings (conf 0.001, IoU 0.6, max 300), converts the
labels to COCO ground truth exactly as shared/tools/detector_ref.py does (same image ids: the sorted
file list), writes the detections as a COCO results JSON and prints one JSON line with mAP50 and
mAP50-95 (and the reference figures and differences when --reference is given). With --max-diff
it exits 1 when either mAP differs from the reference by more than D (CI runs it with 0.001, the
agreement README states). Needs numpy and pycocotools (install them into a throwaway venv, e.g.
/tmp/venv).
"""
import argparse
import glob
import json
import os
import struct
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_env import ensure  # noqa: E402

ensure(["numpy", "pycocotools"], ["numpy", "pycocotools"])
from pycocotools.coco import COCO  # noqa: E402
from pycocotools.cocoeval import COCOeval  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SHARED = os.environ.get('RPEOD_SHARED', os.path.join(ROOT, '..', 'shared'))


def image_size(path):
    """(width, height) from the PNG or JPEG header (no image library needed)."""
    with open(path, 'rb') as f:
        head = f.read(26)
        if head[:8] == b'\x89PNG\r\n\x1a\n':
            w, h = struct.unpack('>II', head[16:24])
            return w, h
        f.seek(2)
        while True:
            marker = f.read(2)
            if len(marker) < 2 or marker[0] != 0xFF:
                raise ValueError(f'{path}: not a JPEG or PNG')
            length = struct.unpack('>H', f.read(2))[0]
            if marker[1] in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                f.read(1)
                h, w = struct.unpack('>HH', f.read(4))
                return w, h
            f.seek(length - 2, 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--rpeod', default=os.path.join(ROOT, 'target', 'release', 'rpeod'))
    ap.add_argument('--model', default=os.path.join(SHARED, 'models', 'yolov5n', 'yolov5n.onnx'))
    ap.add_argument('--images', default=os.path.join(SHARED, 'data', 'coco128', 'images', 'val2017'))
    ap.add_argument('--labels', default=os.path.join(SHARED, 'data', 'coco128', 'labels', 'val2017'))
    ap.add_argument('--reference', default=os.path.join(SHARED, 'models', 'yolov5n', 'reference.json'))
    ap.add_argument('--out', default=None, help='write the COCO-format detections here')
    ap.add_argument('--threads', type=int, default=0)
    ap.add_argument('--max-diff', type=float, default=None,
                    help='fail unless |mAP - reference| <= this for mAP50 and mAP50-95')
    a = ap.parse_args()

    images = sorted(glob.glob(os.path.join(a.images, '*.jpg')) + glob.glob(os.path.join(a.images, '*.png')))
    if not images:
        sys.exit(f'no images in {a.images}')
    ids = {os.path.basename(f): k for k, f in enumerate(images)}
    gt = {'images': [], 'annotations': [], 'categories': [{'id': c} for c in range(80)]}
    aid = 1
    for k, f in enumerate(images):
        w, h = image_size(f)
        gt['images'].append({'id': k, 'width': w, 'height': h, 'file_name': os.path.basename(f)})
        lf = os.path.join(a.labels, os.path.splitext(os.path.basename(f))[0] + '.txt')
        if os.path.exists(lf):
            for line in open(lf):
                q = line.split()
                if len(q) < 5:
                    continue
                c, cx, cy, bw, bh = int(q[0]), *map(float, q[1:5])
                bx = [(cx - bw / 2) * w, (cy - bh / 2) * h, bw * w, bh * h]
                gt['annotations'].append({'id': aid, 'image_id': k, 'category_id': c, 'bbox': bx,
                                          'area': bx[2] * bx[3], 'iscrowd': 0})
                aid += 1

    cmd = [a.rpeod, '-q', 'detect', '--model', a.model, '--conf', '0.001', '--iou', '0.6', '--max-det', '300',
           '--threads', str(a.threads), '--json', *images]
    run = subprocess.run(cmd, capture_output=True, text=True)
    if run.returncode != 0:
        sys.exit(f'rpeod failed ({run.returncode}):\n{run.stderr}')
    dets = []
    for line in run.stdout.splitlines():
        r = json.loads(line)
        k = ids[os.path.basename(r['image'])]
        for x1, y1, x2, y2, s, c in r['detections']:
            dets.append({'image_id': k, 'category_id': int(c), 'bbox': [x1, y1, x2 - x1, y2 - y1], 'score': s})
    if a.out:
        json.dump(dets, open(a.out, 'w'))

    cg = COCO()
    cg.dataset = gt
    cg.createIndex()
    cd = cg.loadRes(dets)
    E = COCOeval(cg, cd, 'bbox')
    E.evaluate()
    E.accumulate()
    E.summarize()
    res = {'images': len(images), 'annotations': aid - 1, 'detections': len(dets),
           'mAP50': float(E.stats[1]), 'mAP50_95': float(E.stats[0])}
    if a.reference and os.path.exists(a.reference):
        ref = json.load(open(a.reference))
        res.update({'ref_mAP50': ref['mAP50'], 'ref_mAP50_95': ref['mAP50_95'],
                    'diff_mAP50': res['mAP50'] - ref['mAP50'], 'diff_mAP50_95': res['mAP50_95'] - ref['mAP50_95']})
    print(json.dumps(res))
    if a.max_diff is not None:
        if 'ref_mAP50' not in res:
            sys.exit(f'--max-diff needs the reference figures ({a.reference} not found)')
        off = {k: res[f'diff_{k}'] for k in ('mAP50', 'mAP50_95') if not abs(res[f'diff_{k}']) <= a.max_diff}
        if off:
            sys.exit(f'mAP differs from the reference by more than {a.max_diff}: {off}')
        print(f'mAP within {a.max_diff} of the reference')


if __name__ == '__main__':
    main()
