#!/usr/bin/env python3
"""How far the gravity direction an IMU at rest reports is from the ground truth's, per bias guess.

At rest the accelerometer measures R_w_b^T g + b_a: a bias across gravity cannot be told from a
tilt, so any estimator that starts still reads its roll/pitch from the mean specific force minus
whatever bias it assumes. This prints, for the first SECONDS of each ASL folder, the angle between
R_w_b (ground truth) times (mean accel - b_a) and the world z axis for b_a = 0, the ground truth's
own b_a estimate, and the b_a of another folder (same sensor, another flight).

Usage: tools/static_tilt.py [SECONDS] ASL_DIR [ASL_DIR ...]   (needs numpy)
"""
import sys

import numpy as np


def rotation(w, x, y, z):
    """Hamilton quaternion (w, x, y, z) to a rotation matrix."""
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def load(root, seconds):
    gt = np.loadtxt(f"{root}/mav0/state_groundtruth_estimate0/data.csv", delimiter=",", comments="#")
    imu = np.loadtxt(f"{root}/mav0/imu0/data.csv", delimiter=",", comments="#")
    t0 = gt[0, 0]
    still = (imu[:, 0] >= t0) & (imu[:, 0] < t0 + seconds * 1e9)
    return {
        "accel": imu[still, 4:7].mean(0),
        "R": rotation(*gt[0, 4:8]),
        "b_a": gt[0, 14:17],
        "speed": np.linalg.norm(gt[gt[:, 0] < t0 + seconds * 1e9, 8:11], axis=1).max(),
    }


def tilt_deg(d, b_a):
    f = d["R"] @ (d["accel"] - b_a)
    return np.degrees(np.arccos(f[2] / np.linalg.norm(f)))


def main():
    args = sys.argv[1:]
    seconds = 1.0
    if args and args[0].replace(".", "", 1).isdigit():
        seconds = float(args.pop(0))
    if not args:
        sys.exit(__doc__)
    data = {root: load(root, seconds) for root in args}
    for root, d in data.items():
        print(f"{root}: first {seconds:g} s, ground-truth speed <= {d['speed']:.3f} m/s, "
              f"ground-truth b_a {np.round(d['b_a'], 4).tolist()} m/s^2")
        print(f"  b_a = 0:                {tilt_deg(d, np.zeros(3)):.3f} deg")
        print(f"  b_a = its ground truth: {tilt_deg(d, d['b_a']):.3f} deg")
        for other, o in data.items():
            if other != root:
                print(f"  b_a = {other}'s: {tilt_deg(d, o['b_a']):.3f} deg")


if __name__ == "__main__":
    main()
