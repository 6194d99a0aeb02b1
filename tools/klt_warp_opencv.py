#!/usr/bin/env python3
"""OpenCV reference for the KLT warp check in tests/frontend.rs: the same 20 real V1_01_micro frames,
the same Catmull-Rom warps (shift + rotation up to 1 deg), goodFeaturesToTrack(150, 0.001, 20) and
calcOpticalFlowPyrLK(21x21, maxLevel 3, 30 iterations, eps 0.01). Prints the median error.
usage: klt_warp_opencv.py [SHARED_DIR] [MAX_ROT_DEG]
(numpy and opencv-python-headless are installed into target/bench-venv on first use)"""
import glob, math, os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_env import ensure  # noqa: E402
ensure(["numpy", "opencv-python-headless"], ["numpy", "cv2"])
import cv2, numpy as np  # noqa: E402
shared = sys.argv[1] if len(sys.argv) > 1 else os.environ.get('RPEOD_SHARED', os.path.join(os.path.dirname(__file__), '..', '..', 'shared'))
max_rot = float(sys.argv[2]) if len(sys.argv) > 2 else 1.0
files = sorted(glob.glob(os.path.join(shared, 'data/euroc/V1_01_micro/mav0/cam0/data/*.png')))
def k(t):
    t2=t*t; t3=t2*t
    return [-0.5*t3+t2-0.5*t, 1.5*t3-2.5*t2+1.0, -1.5*t3+2.0*t2+0.5*t, 0.5*t3-0.5*t2]
errs = []; n_pts=0
for f in range(20):
    img = cv2.imread(files[f*4], cv2.IMREAD_GRAYSCALE)
    h, w = img.shape
    angle = math.sin(f*0.37)*math.radians(max_rot)
    tx, ty = 1.7*math.cos(f*0.91)+0.31, -1.3*math.sin(f*1.3)+0.17
    c, s = math.cos(angle), math.sin(angle)
    cx, cy = w/2, h/2
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = u-cx-tx, v-cy-ty
    sx, sy = c*x+s*y+cx, -s*x+c*y+cy
    x0, y0 = np.floor(sx).astype(int), np.floor(sy).astype(int)
    fx, fy = sx-x0, sy-y0
    wx, wy = k(fx), k(fy)
    acc = np.zeros((h,w))
    imf = img.astype(np.float64)
    for j in range(4):
        for i in range(4):
            xx = np.clip(x0-1+i, 0, w-1); yy = np.clip(y0-1+j, 0, h-1)
            acc += wx[i]*wy[j]*imf[yy, xx]
    warped = np.clip(np.floor(acc+0.5), 0, 255).astype(np.uint8)  # round half up (Rust rounds half away)
    pts = cv2.goodFeaturesToTrack(img, 150, 0.001, 20)
    n_pts += len(pts)
    nxt, st, err = cv2.calcOpticalFlowPyrLK(img, warped, pts, None, winSize=(21,21), maxLevel=3,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    for p, q, ok in zip(pts[:,0], nxt[:,0], st[:,0]):
        X, Y = p[0]-cx, p[1]-cy
        want = (c*X - s*Y + cx + tx, s*X + c*Y + cy + ty)
        if want[0] < 15 or want[1] < 15 or want[0] > w-16 or want[1] > h-16: continue
        if ok: errs.append(math.hypot(q[0]-want[0], q[1]-want[1]))
errs = np.sort(errs)
print('detected', n_pts, 'tracked', len(errs), 'median', np.median(errs), 'p90', errs[int(len(errs)*0.9)])
