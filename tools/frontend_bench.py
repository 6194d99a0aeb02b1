#!/usr/bin/env python3
"""Side-by-side front-end timing: OpenCV doing VINS-Fusion's tracker work and `rpeod track`, on the
same frames in the same run.

OpenCV work per stereo frame (VINS-Fusion feature_tracker.cpp): calcOpticalFlowPyrLK prev->cur for
the tracked features with a reverse check (0.5 px), findFundamentalMat RANSAC (1 px) on undistorted
points, goodFeaturesToTrack(max 150 - tracked, quality 0.01, min distance 30, mask around tracks),
then cur left -> right LK with a reverse check. Window 21x21, maxLevel 3, 30 iterations, eps 0.01.
Image decoding is excluded on both sides.

usage: frontend_bench.py ASL_DIR [--rpeod target/release/rpeod] [--threads N] [--max-frames N]
numpy and opencv-python-headless are installed into target/bench-venv on first use."""
import argparse, glob, json, os, subprocess, sys, time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_env import ensure  # noqa: E402

ensure(["numpy", "opencv-python-headless"], ["numpy", "cv2"])
import cv2  # noqa: E402
import numpy as np  # noqa: E402


def read_yaml(path):
    # Only two flow lists are needed: parse them directly.
    vals = {}
    for line in open(path):
        if ":" in line and "[" in line:
            key, rest = line.split(":", 1)
            try:
                vals[key.strip()] = [float(x) for x in rest.split("]")[0].strip(" [").split(",")]
            except ValueError:
                pass
    fx, fy, cx, cy = vals["intrinsics"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    D = np.array(vals["distortion_coefficients"])
    return K, D


def list_frames(cam_dir):
    rows = [l.strip().split(",") for l in open(os.path.join(cam_dir, "data.csv")) if not l.startswith("#")]
    return {int(t): os.path.join(cam_dir, "data", f) for t, f in rows if os.path.exists(os.path.join(cam_dir, "data", f))}


def opencv_run(seq, max_frames):
    K0, D0 = read_yaml(os.path.join(seq, "mav0/cam0/sensor.yaml"))
    left, right = list_frames(os.path.join(seq, "mav0/cam0")), list_frames(os.path.join(seq, "mav0/cam1"))
    stamps = sorted(set(left) & set(right))[:max_frames]
    imgs = [(cv2.imread(left[t], cv2.IMREAD_GRAYSCALE), cv2.imread(right[t], cv2.IMREAD_GRAYSCALE)) for t in stamps]
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    prev_img, prev_pts = None, np.zeros((0, 1, 2), np.float32)
    times, feats, stereo = [], [], []
    for l, r in imgs:
        t0 = time.perf_counter()
        cur_pts = np.zeros((0, 1, 2), np.float32)
        if prev_img is not None and len(prev_pts):
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev_img, l, prev_pts, None, **lk)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(l, prev_img, nxt, prev_pts.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
            ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm(back - prev_pts, axis=2)[:, 0] <= 0.5)
            p0, p1 = prev_pts[ok], nxt[ok]
            if len(p1) >= 8:
                u0 = cv2.undistortPoints(p0, K0, D0, P=K0)
                u1 = cv2.undistortPoints(p1, K0, D0, P=K0)
                _, mask = cv2.findFundamentalMat(u0, u1, cv2.FM_RANSAC, 1.0, 0.99)
                if mask is not None:
                    p1 = p1[mask[:, 0] == 1]
            cur_pts = p1.reshape(-1, 1, 2)
        need = 150 - len(cur_pts)
        if need > 0:
            mask = np.full(l.shape, 255, np.uint8)
            for p in cur_pts[:, 0]:
                cv2.circle(mask, (int(p[0]), int(p[1])), 30, 0, -1)
            new = cv2.goodFeaturesToTrack(l, need, 0.01, 30, mask=mask)
            if new is not None:
                cur_pts = np.concatenate([cur_pts, new.astype(np.float32)])
        n_stereo = 0
        if len(cur_pts):
            rp, st, _ = cv2.calcOpticalFlowPyrLK(l, r, cur_pts, None, **lk)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(r, l, rp, cur_pts.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
            n_stereo = int(((st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm(back - cur_pts, axis=2)[:, 0] <= 0.5)).sum())
        times.append((time.perf_counter() - t0) * 1e3)
        feats.append(len(cur_pts))
        stereo.append(n_stereo)
        prev_img, prev_pts = l, cur_pts.astype(np.float32)
    return np.array(times), np.mean(feats), np.mean(stereo)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("seq")
    ap.add_argument("--rpeod", default="target/release/rpeod")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-frames", type=int, default=400)
    a = ap.parse_args()
    cv2.setNumThreads(a.threads)
    ms, f, s = opencv_run(a.seq, a.max_frames)
    env = dict(os.environ, RAYON_NUM_THREADS=str(a.threads))
    out = subprocess.run([a.rpeod, "-q", "track", a.seq, "--max-frames", str(a.max_frames), "--json"],
                         capture_output=True, text=True, env=env, check=True).stdout
    r = json.loads(out)
    ocv_med, ocv_p95 = float(np.median(ms)), float(np.percentile(ms, 95))
    print(f"sequence {os.path.basename(os.path.normpath(a.seq))}, {len(ms)} frames, {a.threads} threads, OpenCV {cv2.__version__}")
    print(f"OpenCV  median {ocv_med:7.2f} ms  p95 {ocv_p95:7.2f} ms  features {f:6.1f}  stereo {s:6.1f}")
    print(f"rpeod   median {r['ms_per_frame_median']:7.2f} ms  p95 {r['ms_per_frame_p95']:7.2f} ms  features {r['features_mean']:6.1f}  stereo {r['stereo_matches_mean']:6.1f}")
    print(f"ratio rpeod/OpenCV (median) {r['ms_per_frame_median'] / ocv_med:.3f}")
    print(json.dumps({"opencv_ms_median": ocv_med, "opencv_ms_p95": ocv_p95, "rpeod_ms_median": r["ms_per_frame_median"],
                      "rpeod_ms_p95": r["ms_per_frame_p95"], "ratio_median": r["ms_per_frame_median"] / ocv_med}))


if __name__ == "__main__":
    sys.exit(main())
