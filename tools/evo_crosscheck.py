#!/usr/bin/env python3
"""Cross-check `rpeod eval --json` against evo's Python API.

Usage:
    python3 tools/evo_crosscheck.py [--rpeod PATH_TO_BINARY] [--shared PATH]

Needs only numpy and evo (`pip install evo`, ideally in a virtualenv outside
the repository). Cases:

  (a) the real sequence SHARED/data/eval/V1_02_rpg (stamped_groundtruth.txt =
      gt, stamped_traj_estimate.txt = est) with align se3 / sim3 / none and
      RPE delta 10 frames and delta 2 m;
  (b) synthetic trajectories generated into a temporary folder with a fixed
      seed: a smooth 3D gt curve at 200 Hz with dropouts, an estimate at
      ~20 Hz with jittered stamps (some of which association must drop), a
      known rigid / similarity transform, position and orientation noise, a
      case with a nonzero --offset, and cases where the estimate has MORE
      poses than the gt (evo's associate_trajectories swaps roles then).

What evo computes (the reference of each comparison):
  sync.associate_trajectories(gt, est, max_diff=..., offset_2=offset)
  est.align(gt, correct_scale=...)            (se3 / sim3; nothing for none)
  metrics.APE(translation_part) and APE(rotation_angle_deg)
  metrics.RPE(translation_part / rotation_angle_deg, delta, unit,
              all_pairs=False, pairs_from_reference=...) on (gt, aligned est)

RPE pairs for a delta in metres are checked both ways: along the aligned
estimate (evo's default, `evo_rpe` without --pairs_from_reference) and along
the reference (`rpeod eval --rpe-pairs-from-reference`, evo's
pairs_from_reference=True). rpeod follows evo >= 1.37.1, where the first pair
starts at pose 0 (filters.filter_pairs_by_path, all_pairs=False); evo <= 1.37.0
dropped that first segment. CI pins evo 1.38.1.

Prints one row per compared quantity (case, quantity, rpeod, evo, rel diff),
then `N passed, M failed`; exits 1 on any mismatch (or error).
"""

import argparse
import copy
import json
import math
import os
import subprocess
import sys
import tempfile
import time

try:
    import numpy as np
    from evo.core import metrics, sync, trajectory  # noqa: F401
    from evo.tools import file_interface
except ImportError as _e:  # pragma: no cover
    sys.exit(f"evo_crosscheck: cannot import numpy/evo ({_e}); install it into a "
             "virtualenv outside the repo, e.g.\n  python3 -m venv "
             "/tmp/evo-venv && /tmp/evo-venv/bin/pip install evo\nand run "
             "this script with /tmp/evo-venv/bin/python")

REL_TOL = 1e-12
ABS_TOL = 1e-12

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# --------------------------------------------------------------------------
# evo side
# --------------------------------------------------------------------------

def evo_eval(gt_path, est_path, align, max_diff, offset, rpe_delta, rpe_unit,
             pairs_from_reference):
    traj_ref = file_interface.read_tum_trajectory_file(gt_path)
    traj_est = file_interface.read_tum_trajectory_file(est_path)
    traj_ref, traj_est = sync.associate_trajectories(
        traj_ref, traj_est, max_diff=max_diff, offset_2=offset)
    pairs = traj_ref.num_poses
    traj_est = copy.deepcopy(traj_est)
    scale = 1.0
    if align == "se3":
        _, _, scale = traj_est.align(traj_ref, correct_scale=False)
    elif align == "sim3":
        _, _, scale = traj_est.align(traj_ref, correct_scale=True)
    elif align != "none":
        raise ValueError(f"unsupported alignment for evo: {align}")
    data = (traj_ref, traj_est)

    ape_t = metrics.APE(metrics.PoseRelation.translation_part)
    ape_t.process_data(data)
    st = ape_t.get_all_statistics()
    ape_r = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    ape_r.process_data(data)
    sr = ape_r.get_all_statistics()

    unit = metrics.Unit.frames if rpe_unit == "frames" else metrics.Unit.meters
    delta = int(rpe_delta) if rpe_unit == "frames" else float(rpe_delta)
    rpe_t = metrics.RPE(metrics.PoseRelation.translation_part, delta, unit,
                        all_pairs=False,
                        pairs_from_reference=pairs_from_reference)
    rpe_t.process_data(data)
    rt = rpe_t.get_all_statistics()
    rpe_r = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta, unit,
                        all_pairs=False,
                        pairs_from_reference=pairs_from_reference)
    rpe_r.process_data(data)
    rr = rpe_r.get_all_statistics()

    return {
        "pairs": int(pairs),
        "scale": float(scale),
        "ate_rmse_m": float(st["rmse"]),
        "ate_mean_m": float(st["mean"]),
        "ate_median_m": float(st["median"]),
        "ate_std_m": float(st["std"]),
        "ate_min_m": float(st["min"]),
        "ate_max_m": float(st["max"]),
        "rot_rmse_deg": float(sr["rmse"]),
        "rpe.pairs": int(len(rpe_t.error)),
        "rpe.trans_rmse_m": float(rt["rmse"]),
        "rpe.rot_rmse_deg": float(rr["rmse"]),
    }


# --------------------------------------------------------------------------
# rpeod side
# --------------------------------------------------------------------------

def rpeod_eval(binary, gt_path, est_path, align, max_diff, offset, rpe_delta,
               rpe_unit, from_ref, attempts=3, wait_s=5.0):
    cmd = [binary, "eval", "--gt", gt_path, "--est", est_path,
           "--align", align, "--max-diff", repr(float(max_diff)),
           "--offset", repr(float(offset)),
           "--rpe-delta", repr(float(rpe_delta)), "--rpe-unit", rpe_unit,
           "--json", "--quiet"]
    if from_ref:
        cmd.append("--rpe-pairs-from-reference")
    last_err = None
    for attempt in range(attempts):
        # The binary may be replaced by a concurrent `cargo build`: retry a
        # missing / busy / crashing binary a few times before giving up.
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True,
                                  timeout=300)
        except (FileNotFoundError, PermissionError, OSError) as e:
            last_err = f"{type(e).__name__}: {e}"
        else:
            if proc.returncode == 0:
                try:
                    j = json.loads(proc.stdout)
                except json.JSONDecodeError as e:
                    last_err = f"bad JSON ({e}): {proc.stdout[:300]!r}"
                else:
                    return flatten_rpeod(j)
            else:
                last_err = (f"exit {proc.returncode}: "
                            f"{proc.stderr.strip()[-500:]}")
        if attempt + 1 < attempts:
            print(f"  (rpeod failed, retrying in {wait_s:.0f} s: {last_err})",
                  file=sys.stderr)
            time.sleep(wait_s)
    raise RuntimeError(f"rpeod failed: {' '.join(cmd)}\n  {last_err}")


def flatten_rpeod(j):
    out = {}
    for k, v in j.items():
        if isinstance(v, dict):
            for k2, v2 in v.items():
                out[f"{k}.{k2}"] = v2
        else:
            out[k] = v
    return out


# --------------------------------------------------------------------------
# synthetic data
# --------------------------------------------------------------------------

def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rodrigues(v):
    th = float(np.linalg.norm(v))
    if th < 1e-300:
        return np.eye(3)
    k = v / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def quat_xyzw_from_matrix(r):
    """Shepperd's method; returns (qx, qy, qz, qw) with qw >= 0."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w = 0.25 * s
        x = (r[2, 1] - r[1, 2]) / s
        y = (r[0, 2] - r[2, 0]) / s
        z = (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        w = (r[2, 1] - r[1, 2]) / s
        x = 0.25 * s
        y = (r[0, 1] + r[1, 0]) / s
        z = (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        w = (r[0, 2] - r[2, 0]) / s
        x = (r[0, 1] + r[1, 0]) / s
        y = 0.25 * s
        z = (r[1, 2] + r[2, 1]) / s
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        w = (r[1, 0] - r[0, 1]) / s
        x = (r[0, 2] + r[2, 0]) / s
        y = (r[1, 2] + r[2, 1]) / s
        z = 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return q


def curve_pose(t):
    """Smooth 3D curve (position, rotation) at time t (seconds from start)."""
    p = np.array([
        3.0 * math.sin(0.21 * t) + 0.4 * math.sin(0.9 * t + 0.3),
        2.0 * math.sin(0.33 * t + 1.0) + 0.3 * math.cos(1.3 * t),
        1.2 + 0.5 * math.sin(0.47 * t + 0.5) + 0.1 * math.sin(2.1 * t),
    ])
    yaw = 0.8 * t * 0.21 + 0.6 * math.sin(0.4 * t)
    pitch = 0.25 * math.sin(0.55 * t + 0.2)
    roll = 0.2 * math.sin(0.71 * t + 1.1)
    r = rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
    return p, r


def fmt_row(t, p, q):
    return "%.9f %s %s %s %s %s %s %s\n" % (
        t, repr(float(p[0])), repr(float(p[1])), repr(float(p[2])),
        repr(float(q[0])), repr(float(q[1])), repr(float(q[2])),
        repr(float(q[3])))


def write_tum(path, stamps, poses, header=True):
    with open(path, "w") as f:
        if header:
            f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, (p, q) in zip(stamps, poses):
            f.write(fmt_row(t, p, q))


def stamps_with_gaps(rng, t0, duration, rate, jitter, gaps):
    """Regular stamps at `rate` Hz with uniform jitter (+-jitter s) and the
    time intervals in `gaps` (relative to t0) removed."""
    n = int(round(duration * rate)) + 1
    rel = np.arange(n) / rate
    if jitter > 0:
        rel = rel + rng.uniform(-jitter, jitter, size=n)
    keep = np.ones(n, dtype=bool)
    for a, b in gaps:
        keep &= ~((rel >= a) & (rel <= b))
    rel = np.sort(rel[keep])
    return t0 + rel, rel


def make_synthetic(dirpath, name, rng, *, t0, duration, gt_rate, gt_jitter,
                   gt_gaps, est_rate, est_jitter, est_gaps, est_extra,
                   offset, rot, trans, scale, pos_sigma, drift_sigma,
                   rot_sigma_deg, flip_fraction):
    """Writes NAME_gt.txt / NAME_est.txt.

    gt pose at time t is curve_pose(t - t0). The estimate lives in its own
    frame: p_est = R^T (p_gt - t) / s, R_est = R^T R_gt, so that aligning
    est onto gt with Sim(3) recovers (R, t, s). Noise: white position noise,
    a random-walk drift, and a small random rotation per pose. Estimate
    stamps are written in the estimate's clock: stamp = true_time - offset
    (evo adds offset_2 to the estimate's stamps).
    """
    gt_stamps, gt_rel = stamps_with_gaps(rng, t0, duration, gt_rate,
                                         gt_jitter, gt_gaps)
    gt_poses = []
    for tr in gt_rel:
        p, r = curve_pose(tr)
        gt_poses.append((p, quat_xyzw_from_matrix(r)))

    # Estimate covers a slightly longer span, so its first / last poses have
    # no gt stamp within max_diff.
    e_stamps, e_rel = stamps_with_gaps(rng, t0 - est_extra,
                                       duration + 2 * est_extra, est_rate,
                                       est_jitter, [(a + est_extra, b + est_extra)
                                                    for a, b in est_gaps])
    e_rel = e_rel - est_extra  # relative to t0, true clock
    drift = np.zeros(3)
    est_poses = []
    for tr in e_rel:
        p, r = curve_pose(tr)
        drift = drift + rng.normal(0.0, drift_sigma, size=3)
        p_noisy = p + drift + rng.normal(0.0, pos_sigma, size=3)
        r_noisy = r @ rodrigues(np.deg2rad(rng.normal(0.0, rot_sigma_deg,
                                                      size=3)))
        p_est = rot.T @ (p_noisy - trans) / scale
        r_est = rot.T @ r_noisy
        q = quat_xyzw_from_matrix(r_est)
        if rng.uniform() < flip_fraction:
            q = -q  # same rotation, other hemisphere
        est_poses.append((p_est, q))
    est_file_stamps = e_stamps - offset

    gt_path = os.path.join(dirpath, f"{name}_gt.txt")
    est_path = os.path.join(dirpath, f"{name}_est.txt")
    write_tum(gt_path, gt_stamps, gt_poses, header=True)
    write_tum(est_path, est_file_stamps, est_poses, header=False)
    return gt_path, est_path, len(gt_stamps), len(e_stamps)


def synthetic_cases(dirpath):
    rng = np.random.default_rng(20240613)
    r_known = rot_z(0.9) @ rot_y(-0.3) @ rot_x(0.2)
    t_known = np.array([1.5, -0.7, 0.35])
    common_gaps = [(4.0, 4.35), (11.2, 11.9), (19.5, 19.62)]
    cases = []

    # 1: plain SE(3): gt 200 Hz with dropouts, est ~20 Hz jittered.
    g, e, ng, ne = make_synthetic(
        dirpath, "syn_se3", rng, t0=1000.0, duration=30.0, gt_rate=200.0,
        gt_jitter=0.0005, gt_gaps=common_gaps, est_rate=20.0,
        est_jitter=0.015, est_gaps=[], est_extra=0.5, offset=0.0,
        rot=r_known, trans=t_known, scale=1.0, pos_sigma=0.02,
        drift_sigma=0.002, rot_sigma_deg=0.8, flip_fraction=0.2)
    cases.append(dict(name="syn_se3", gt=g, est=e, align="se3",
                      max_diff=0.01, offset=0.0, rpe=[(10, "frames"),
                                                     (1.5, "m")],
                      info=f"gt {ng}, est {ne}"))

    # 2: Sim(3) (monocular-like scale 0.42), Unix-epoch-sized stamps.
    g, e, ng, ne = make_synthetic(
        dirpath, "syn_sim3", rng, t0=1.7e9 + 0.123456789, duration=40.0,
        gt_rate=200.0, gt_jitter=0.0005, gt_gaps=common_gaps + [(30.0, 30.5)],
        est_rate=20.0, est_jitter=0.015, est_gaps=[], est_extra=0.4,
        offset=0.0, rot=r_known, trans=t_known, scale=0.42, pos_sigma=0.015,
        drift_sigma=0.003, rot_sigma_deg=0.5, flip_fraction=0.1)
    cases.append(dict(name="syn_sim3", gt=g, est=e, align="sim3",
                      max_diff=0.01, offset=0.0, rpe=[(7, "frames"),
                                                     (2.0, "m")],
                      info=f"gt {ng}, est {ne}"))

    # 3: estimate clock behind by 0.3 s -> --offset 0.3; also max_diff 0.02.
    g, e, ng, ne = make_synthetic(
        dirpath, "syn_offset", rng, t0=50.0, duration=25.0, gt_rate=200.0,
        gt_jitter=0.0005, gt_gaps=[(3.0, 3.4), (9.0, 9.08), (15.0, 16.0)],
        est_rate=20.0, est_jitter=0.015, est_gaps=[], est_extra=0.6,
        offset=0.3, rot=r_known, trans=t_known, scale=1.0, pos_sigma=0.02,
        drift_sigma=0.002, rot_sigma_deg=1.0, flip_fraction=0.3)
    cases.append(dict(name="syn_offset", gt=g, est=e, align="se3",
                      max_diff=0.02, offset=0.3, rpe=[(5, "frames"),
                                                     (1.0, "m")],
                      info=f"gt {ng}, est {ne}"))

    # 4: estimate LONGER than gt (est 200 Hz, gt ~10 Hz): evo associates
    # from the gt side then. Sim(3), no offset.
    g, e, ng, ne = make_synthetic(
        dirpath, "syn_est_longer", rng, t0=200.0, duration=30.0,
        gt_rate=10.0, gt_jitter=0.02, gt_gaps=[],
        est_rate=200.0, est_jitter=0.0005,
        est_gaps=[(5.0, 5.5), (12.0, 12.3), (21.0, 22.0)], est_extra=0.5,
        offset=0.0, rot=r_known, trans=t_known, scale=1.7, pos_sigma=0.01,
        drift_sigma=0.0005, rot_sigma_deg=0.6, flip_fraction=0.2)
    cases.append(dict(name="syn_est_longer", gt=g, est=e, align="sim3",
                      max_diff=0.01, offset=0.0, rpe=[(4, "frames"),
                                                     (1.0, "m")],
                      info=f"gt {ng}, est {ne}"))

    # 5: estimate longer AND a nonzero offset (evo flips the offset's sign
    # when it swaps the roles), negative offset here.
    g, e, ng, ne = make_synthetic(
        dirpath, "syn_longer_offset", rng, t0=10.0, duration=20.0,
        gt_rate=10.0, gt_jitter=0.02, gt_gaps=[(6.0, 6.6)],
        est_rate=200.0, est_jitter=0.0005,
        est_gaps=[(2.0, 2.3), (14.0, 14.4)], est_extra=0.5,
        offset=-0.137, rot=r_known, trans=t_known, scale=1.0,
        pos_sigma=0.01, drift_sigma=0.001, rot_sigma_deg=0.6,
        flip_fraction=0.2)
    cases.append(dict(name="syn_longer_offset", gt=g, est=e, align="se3",
                      max_diff=0.01, offset=-0.137, rpe=[(3, "frames"),
                                                         (0.8, "m")],
                      info=f"gt {ng}, est {ne}"))

    # 6: no alignment, est already in the gt frame (identity transform).
    g, e, ng, ne = make_synthetic(
        dirpath, "syn_none", rng, t0=0.0, duration=20.0, gt_rate=200.0,
        gt_jitter=0.0005, gt_gaps=[(7.0, 7.5)], est_rate=20.0,
        est_jitter=0.015, est_gaps=[], est_extra=0.3, offset=0.0,
        rot=np.eye(3), trans=np.zeros(3), scale=1.0, pos_sigma=0.03,
        drift_sigma=0.004, rot_sigma_deg=1.5, flip_fraction=0.5)
    cases.append(dict(name="syn_none", gt=g, est=e, align="none",
                      max_diff=0.01, offset=0.0, rpe=[(10, "frames"),
                                                     (2.0, "m")],
                      info=f"gt {ng}, est {ne}"))
    return cases


# --------------------------------------------------------------------------
# comparison
# --------------------------------------------------------------------------

COMPARED = ["pairs", "scale", "ate_rmse_m", "ate_mean_m", "ate_median_m",
            "ate_std_m", "ate_min_m", "ate_max_m", "rot_rmse_deg",
            "rpe.pairs", "rpe.trans_rmse_m", "rpe.rot_rmse_deg"]
EXACT = {"pairs", "rpe.pairs"}


def compare(a, b, exact):
    """Returns (ok, rel_diff)."""
    if a is None or b is None:
        return False, float("nan")
    if exact:
        return int(a) == int(b) and float(a) == int(a), (
            0.0 if int(a) == int(b) else float("inf"))
    a = float(a)
    b = float(b)
    if not (math.isfinite(a) and math.isfinite(b)):
        return a == b, (0.0 if a == b else float("nan"))
    diff = abs(a - b)
    denom = max(abs(a), abs(b))
    rel = diff / denom if denom > 0 else 0.0
    return diff <= max(ABS_TOL, REL_TOL * denom), rel


def fmt_val(v):
    if v is None:
        return "-"
    if isinstance(v, int):
        return str(v)
    return "%.15g" % float(v)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rpeod", default=os.path.join(REPO_ROOT, "target",
                                                    "release", "rpeod"),
                    help="rpeod binary (default: target/release/rpeod)")
    ap.add_argument("--shared", default=None,
                    help="shared data folder (default: $RPEOD_SHARED, else "
                         "../shared relative to the repository root)")
    ap.add_argument("--failures-only", action="store_true",
                    help="print only mismatching rows")
    args = ap.parse_args()

    shared = args.shared or os.environ.get("RPEOD_SHARED") or os.path.join(
        REPO_ROOT, "..", "shared")
    binary = args.rpeod
    if not os.path.isabs(binary):
        binary = os.path.abspath(binary)

    import evo
    print(f"evo {getattr(evo, '__version__', '?')}, numpy {np.__version__}; "
          f"rpeod {binary}")

    runs = []  # (case label, gt, est, align, max_diff, offset, delta, unit)
    real = os.path.join(shared, "data", "eval", "V1_02_rpg")
    real_gt = os.path.join(real, "stamped_groundtruth.txt")
    real_est = os.path.join(real, "stamped_traj_estimate.txt")
    n_failed = 0
    n_passed = 0
    if os.path.isfile(real_gt) and os.path.isfile(real_est):
        for align in ("se3", "sim3", "none"):
            for delta, unit in ((10, "frames"), (2.0, "m")):
                runs.append((f"V1_02/{align}/{delta:g}{unit[0]}", real_gt,
                             real_est, align, 0.01, 0.0, delta, unit))
    else:
        print(f"FAIL: real case missing: {real_gt} / {real_est}")
        n_failed += 1

    tmp = tempfile.TemporaryDirectory(prefix="evo_crosscheck_")
    for c in synthetic_cases(tmp.name):
        print(f"  synthetic {c['name']}: {c['info']} poses, align "
              f"{c['align']}, max_diff {c['max_diff']}, offset {c['offset']}")
        for delta, unit in c["rpe"]:
            runs.append((f"{c['name']}/{delta:g}{unit[0]}", c["gt"], c["est"],
                         c["align"], c["max_diff"], c["offset"], delta, unit))

    # A delta in metres is checked with pairs along the estimate (evo's default) and along the
    # reference (--pairs_from_reference); for frames both give the same pairs.
    expanded = []
    for r in runs:
        if r[7] == "frames":
            expanded.append(r + (False,))
        else:
            expanded.append((r[0] + "/est",) + r[1:] + (False,))
            expanded.append((r[0] + "/ref",) + r[1:] + (True,))
    runs = expanded
    w_case = max(len(r[0]) for r in runs)
    header = (f"{'case':<{w_case}}  {'quantity':<17} {'rpeod':>22} "
              f"{'evo':>22} {'rel diff':>9}")
    print(header)
    print("-" * len(header))
    for label, gt, est, align, max_diff, offset, delta, unit, from_ref in runs:
        try:
            ev = evo_eval(gt, est, align, max_diff, offset, delta,
                          "frames" if unit == "frames" else "m", from_ref)
        except Exception as e:  # noqa: BLE001
            print(f"{label:<{w_case}}  FAIL evo raised {type(e).__name__}: {e}")
            n_failed += 1
            continue
        try:
            rp = rpeod_eval(binary, gt, est, align, max_diff, offset, delta,
                            unit, from_ref)
        except Exception as e:  # noqa: BLE001
            print(f"{label:<{w_case}}  FAIL {e}")
            n_failed += 1
            continue
        for q in COMPARED:
            a = rp.get(q)
            b = ev.get(q)
            ok, rel = compare(a, b, q in EXACT)
            if ok:
                n_passed += 1
            else:
                n_failed += 1
            if ok and args.failures_only:
                continue
            mark = "" if ok else "  <-- MISMATCH"
            print(f"{label:<{w_case}}  {q:<17} {fmt_val(a):>22} "
                  f"{fmt_val(b):>22} {rel:9.1e}{mark}")
    tmp.cleanup()
    print(f"{n_passed} passed, {n_failed} failed")
    return 1 if n_failed else 0


if __name__ == "__main__":
    sys.exit(main())
