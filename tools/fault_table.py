"""The fault table (issue 18): short flights rendered by `rpeod simulate` with one realistic fault
each, run through `rpeod euroc --json` in stereo and in mono; prints one markdown table of ATE,
rotation RMSE, resets and position NEES (writes it to OUT/fault_table.md too), with progress on
stderr.

Every case flies the first SECONDS of V1_02's real trajectory (the ground truth of
shared/data/imu/V1_02_40s) with a simulated IMU, except the real-IMU cases, which copy the
recorded IMU of V1_01 or V1_02 and fly their own ground truth. Rendered folders are kept under
OUT and reused when present (delete one to render it again).

    python3 tools/fault_table.py --out target/faults --seconds 20
    python3 tools/fault_table.py --cases clean,repeated_texture   # a subset
"""
import argparse
import json
import os
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cases(shared, seconds):
    """(name, simulate flags, config text or None): the flight and the estimator settings."""
    v102 = os.path.join(shared, "data/imu/V1_02_40s")
    v102_gt = os.path.join(v102, "mav0/state_groundtruth_estimate0/data.csv")
    v101 = os.path.join(shared, "data/euroc/V1_01_micro")
    v101_gt = os.path.join(shared, "data/imu/V1_01_full/groundtruth.tum")
    base = ["--trajectory", v102_gt]
    extr = ["--extrinsic-error-deg", "0.3", "--extrinsic-error-m", "0.002"]
    refine = "[estimator]\nestimate_extrinsics = true\n"
    return [
        ("clean", base, None),
        ("blur_8ms", base + ["--exposure-ms", "8"], None),
        ("gain_30pct", base + ["--gain-drift", "0.3"], None),
        ("extrinsics_off_fixed", base + extr, None),
        ("extrinsics_off_refined", base + extr, refine),
        # V1_01's first ~5 s are at rest: a longer span gives as much motion as the others.
        ("real_imu_v1_01", ["--trajectory", v101_gt, "--imu-from", v101], None),
        ("real_imu_v1_02", base + ["--imu-from", v102], None),
        ("repeated_texture", base + ["--repeated-texture"], None),
        ("drop_10pct", base + ["--drop-frames", "0.1"], None),
        ("blackout_1s", base + ["--blackout", f"{seconds / 2:g}:1"], None),
    ]


# Folders shared by cases that differ only in the estimator's settings.
FOLDER = {"extrinsics_off_refined": "extrinsics_off_fixed"}


def log(msg):
    print(f"[fault_table {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def fmt(v, scale=1.0, digits=2):
    return "-" if v is None else f"{v * scale:.{digits}f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(REPO, "target/faults"))
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--shared", default=os.environ.get("RPEOD_SHARED", os.path.join(REPO, "../shared")))
    ap.add_argument("--bin", default=os.path.join(REPO, "target/release/rpeod"))
    ap.add_argument("--cases", help="comma-separated subset of the case names")
    ap.add_argument("--modes", default="stereo,mono")
    a = ap.parse_args()
    if not os.path.isdir(os.path.join(a.shared, "data/imu/V1_02_40s")):
        sys.exit(f"fault_table: the shared data is needed ({a.shared}/data/imu/V1_02_40s not found)")
    if not os.access(a.bin, os.X_OK):
        sys.exit(f"fault_table: {a.bin} not found (cargo build --release)")
    os.makedirs(a.out, exist_ok=True)
    todo = cases(a.shared, a.seconds)
    if a.cases:
        want = a.cases.split(",")
        unknown = set(want) - {c[0] for c in todo}
        if unknown:
            sys.exit(f"fault_table: unknown cases {sorted(unknown)}; known: {[c[0] for c in todo]}")
        todo = [c for c in todo if c[0] in want]
    modes = a.modes.split(",")
    rows = []
    for i, (name, flags, config) in enumerate(todo):
        folder = os.path.join(a.out, FOLDER.get(name, name))
        if not os.path.isdir(os.path.join(folder, "mav0")):
            log(f"({i + 1}/{len(todo)}) {name}: rendering {a.seconds:g} s")
            t = time.time()
            subprocess.run([a.bin, "-q", "simulate", "--out", folder, "--seconds", str(a.seconds),
                            "--seed", str(a.seed)] + flags, check=True)
            log(f"  rendered in {time.time() - t:.0f} s")
        cfg = []
        if config:
            path = os.path.join(a.out, f"{name}.toml")
            with open(path, "w") as f:
                f.write(config)
            cfg = ["--config", path]
        for mode in modes:
            log(f"({i + 1}/{len(todo)}) {name}: {mode} VIO")
            t = time.time()
            cmd = [a.bin, "-q"] + cfg + ["euroc", folder, "--json"] + (["--mono"] if mode == "mono" else [])
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0:
                log(f"  FAILED (rc {p.returncode}): {p.stderr.strip()[-300:]}")
                rows.append((name, mode, None))
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            log(f"  ATE {fmt(r.get('ate_rmse_m'), 100)} cm, rot {fmt(r.get('rot_rmse_deg'))} deg, "
                f"resets {r.get('resets')}, NEES {fmt(r.get('position_nees_mean'), 1, 1)} "
                f"({time.time() - t:.0f} s)")
            rows.append((name, mode, r))
    lines = ["| case | mode | ATE [cm] | rot RMSE [deg] | resets | position NEES mean | within 3 sigma | estimated / frames |",
             "|---|---|---|---|---|---|---|---|"]
    for name, mode, r in rows:
        if r is None:
            lines.append(f"| {name} | {mode} | failed | | | | | |")
            continue
        lines.append(
            f"| {name} | {mode} | {fmt(r.get('ate_rmse_m'), 100)} | {fmt(r.get('rot_rmse_deg'))} | "
            f"{r.get('resets')} | {fmt(r.get('position_nees_mean'), 1, 1)} | "
            f"{fmt(r.get('position_within_3_sigma'), 100, 0)} % | {r.get('estimated_frames')} / {r.get('frames')} |")
    table = "\n".join(lines)
    with open(os.path.join(a.out, "fault_table.md"), "w") as f:
        f.write(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
