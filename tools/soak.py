"""Soak and fault test of `rpeod run` against tools/fake_autopilot.py (issue 16, item 7).

A short closed flight (a periodic Lissajous figure with periodic yaw, at rest for a moment at
the wrap, written as a TUM trajectory and rendered by `rpeod simulate --trajectory`) is replayed
for `--minutes` with `[source] loops`, each loop's time shifted by the flight's span, so the
estimator sees one continuous flight. The IMU is PX4's: the fake autopilot streams the same
(looped) IMU as HIGHRES_IMU, as on the vehicle. Injected faults:
- in the data, every loop (a faulted copy of the folder, unchanged files symlinked): a 2 s
  camera blackout (cam0/cam1 rows removed), 1 s of frozen frames (rows repeating one image),
  a 200 ms IMU gap (imu0 rows removed), IMU spikes (single samples at 8 g and 6 rad/s);
- on the link, once: a 5 s link loss (`--silent-at`) and an autopilot reboot (`--reboot-at`: a
  HEARTBEAT gap, its clock restarting from zero, its HIGHRES_IMU stream forgotten until rpeod
  asks again).
The service's RSS is sampled from /proc/PID/status; one JSON summary is printed: RSS at minute
2 and at the end, IMU sent vs used, ODOMETRY rate and frame->ODOMETRY latency (receipt time
minus `time_usec`, both CLOCK_MONOTONIC) per minute, rpeod's report, and each fault's window
with what the autopilot saw around it. Pass/fail thresholds are the caller's (tests/soak.rs).

    python3 tools/soak.py --minutes 20 --out target/soak     # the benchmark
    python3 tools/soak.py trajectory OUT.tum --period 20     # only the flight
"""
import argparse
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_env  # noqa: E402

bench_env.ensure(["pymavlink==2.4.49"], ["pymavlink"])

# Data faults, seconds from the loop's first frame: (name, start, length).
DATA_FAULTS = [("camera_blackout", 0.25, 2.0), ("frozen_frames", 0.5, 1.0),
               ("imu_gap", 0.7, 0.2), ("imu_spikes", 0.85, 0.3)]
# Where in the loop each starts, as a fraction of the moving part (after the 1 s hover).
REST_START, REST_END = 1.0, 0.5
# The recording's IMU frame (EuRoC: x up, y right, z forward) -> FLU: x<-z, y<- -y, z<-x.
T_FLU_IMU = [[0, 0, 1, 0], [0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]]


def smoothstep(x):
    """C3 septic smoothstep (as src/sim/motion.rs): 0 and 1 with three zero derivatives."""
    x = min(1.0, max(0.0, x))
    return x ** 4 * (35 - 84 * x + 70 * x * x - 20 * x ** 3)


def write_trajectory(path, period, rate_hz=200.0):
    """A closed figure-eight in the Vicon-sized room: at rest for REST_START s, then one lap
    whose phase follows a smoothstep (so velocity, acceleration and jerk are zero at both ends),
    then at rest for REST_END s; level attitude (EuRoC mounting: body x up, z forward) with a
    periodic yaw. Pose, velocity and acceleration at `period` equal those at 0."""
    n = int(round(period * rate_hz))
    move = period - REST_START - REST_END
    size = min(1.0, period / 20.0)  # about 1.5 m/s at the figure's centre
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw (closed periodic flight, tools/soak.py)\n")
        for k in range(n + 1):
            t = k / rate_hz
            ph = 2 * math.pi * smoothstep((t - REST_START) / move)
            x, y, z = size * 1.5 * math.sin(ph), size * 0.7 * math.sin(2 * ph), 1.4 + 0.3 * math.sin(ph)
            yaw = 0.6 * math.sin(ph)
            # R = [x_b y_b z_b] = [(0,0,1), (sin, -cos, 0), (cos, sin, 0)] as a quaternion.
            c, s = math.cos(yaw), math.sin(yaw)
            m = [[0, s, c], [0, -c, s], [1, 0, 0]]
            tr = m[0][0] + m[1][1] + m[2][2]
            if tr > 0:
                r = math.sqrt(tr + 1) * 2
                q = ((m[2][1] - m[1][2]) / r, (m[0][2] - m[2][0]) / r, (m[1][0] - m[0][1]) / r, r / 4)
            else:
                r = math.sqrt(1 + m[2][2] - m[0][0] - m[1][1]) * 2
                q = ((m[0][2] + m[2][0]) / r, (m[1][2] + m[2][1]) / r, r / 4, (m[1][0] - m[0][1]) / r)
            f.write(f"{t:.6f} {x:.9f} {y:.9f} {z:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def rows(path):
    with open(path) as f:
        return [line for line in f if line.strip()]


def data_rows(lines):
    return [ln for ln in lines if not ln.startswith("#")]


def loop_span_ns(cam0_csv):
    """rpeod's span (src/service/looped.rs): cam0's range plus its median frame interval."""
    t = [int(ln.split(",")[0]) for ln in data_rows(rows(cam0_csv))]
    dt = sorted(b - a for a, b in zip(t, t[1:]))
    return t[-1] - t[0] + dt[len(dt) // 2]


def flu_sensor_yaml(src, dst):
    """cam sensor.yaml with T_BS turned into the FLU body (PX4's IMU): T_flu_imu * T_BS."""
    text = open(src).read()
    m = re.search(r"T_BS:.*?data:\s*\[([^\]]*)\]", text, re.S)
    v = [float(x) for x in m.group(1).replace("\n", " ").split(",")]
    t = [v[4 * i:4 * i + 4] for i in range(4)]
    p = [[sum(T_FLU_IMU[i][k] * t[k][j] for k in range(4)) for j in range(4)] for i in range(4)]
    flat = ", ".join(repr(float(x)) for r in p for x in r)
    with open(dst, "w") as f:
        f.write(text[:m.start(1)] + flat + text[m.end(1):])


def faulted_copy(seq, out, faults):
    """`out`: `seq` with the data faults of every loop, in PX4's FLU body (cam T_BS turned);
    images, ground truth and yaml files symlinked. The simulator writes both ends of the
    period (the last frame is the first one's pose again): rows from the last frame's time on
    are left out, so the copy covers [0, period) and loops seamlessly. Returns the faults'
    windows (s from the first frame) and the counts removed."""
    if os.path.exists(out):
        shutil.rmtree(out)
    mav, dst = os.path.join(seq, "mav0"), os.path.join(out, "mav0")
    os.makedirs(dst)
    for name in os.listdir(mav):
        if name not in ("cam0", "cam1", "imu0"):
            os.symlink(os.path.join(mav, name), os.path.join(dst, name))
    cam = data_rows(rows(os.path.join(mav, "cam0/data.csv")))
    t_first = int(cam[0].split(",")[0])
    t_last = int(cam[-1].split(",")[0])
    length = (t_last - t_first) * 1e-9
    move = length - REST_START - REST_END
    windows = {n: (REST_START + frac * move, REST_START + frac * move + d) for n, frac, d in DATA_FAULTS
               if n in faults}

    def rel(line):
        return (int(line.split(",")[0]) - t_first) * 1e-9

    def keep(line):
        return line.startswith("#") or int(line.split(",")[0]) < t_last

    def inside(name, s):
        return name in windows and windows[name][0] <= s < windows[name][1]

    stats = {"frames_removed": 0, "frames_frozen": 0, "imu_removed": 0, "imu_spiked": 0}
    for c in ("cam0", "cam1"):
        os.makedirs(os.path.join(dst, c))
        os.symlink(os.path.join(mav, c, "data"), os.path.join(dst, c, "data"))
        flu_sensor_yaml(os.path.join(mav, c, "sensor.yaml"), os.path.join(dst, c, "sensor.yaml"))
        lines = [ln for ln in rows(os.path.join(mav, c, "data.csv")) if keep(ln)]
        frozen = None
        with open(os.path.join(dst, c, "data.csv"), "w") as f:
            for ln in lines:
                if ln.startswith("#"):
                    f.write(ln)
                    continue
                s = rel(ln)
                if inside("camera_blackout", s):
                    stats["frames_removed"] += c == "cam0"
                    continue
                if inside("frozen_frames", s):
                    frozen = frozen or ln.split(",", 1)[1]
                    ln = ln.split(",")[0] + "," + frozen
                    stats["frames_frozen"] += c == "cam0"
                f.write(ln)
    os.makedirs(os.path.join(dst, "imu0"))
    os.symlink(os.path.join(mav, "imu0/sensor.yaml"), os.path.join(dst, "imu0/sensor.yaml"))
    spikes = []
    if "imu_spikes" in windows:
        a, b = windows["imu_spikes"]
        spikes = [a + (b - a) * k / 3 for k in range(3)]
    with open(os.path.join(dst, "imu0/data.csv"), "w") as f:
        for ln in [ln for ln in rows(os.path.join(mav, "imu0/data.csv")) if keep(ln)]:
            if ln.startswith("#"):
                f.write(ln)
                continue
            s = rel(ln)
            if inside("imu_gap", s):
                stats["imu_removed"] += 1
                continue
            if spikes and s >= spikes[0]:
                spikes.pop(0)
                v = ln.strip().split(",")
                # One sample at 8 g along the body's up axis and 6 rad/s about it (a knock).
                v[1] = repr(float(v[1]) + 6.0)
                v[4] = repr(float(v[4]) + 8 * 9.81)
                ln = ",".join(v) + "\n"
                stats["imu_spiked"] += 1
            f.write(ln)
    return windows, stats, length


def rss_kb(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def pct(v, q):
    if not v:
        return None
    v = sorted(v)
    return v[min(len(v) - 1, int(q * len(v)))]


def window_view(odo, t0, t1, base_ns):
    """What the autopilot saw from 1 s before to 5 s after a fault window (mono s from base)."""
    sel = [o for o in odo if t0 - 1.0 <= (o[0] - base_ns) * 1e-9 <= t1 + 5.0]
    ts = [(o[0] - base_ns) * 1e-9 for o in sel]
    gaps = [b - a for a, b in zip(ts, ts[1:])]
    after = [t for t in ts if t >= t1]
    resets = sorted({o[3] for o in sel})

    def err(lo, hi):
        e = [o[7] for o in sel if o[7] is not None and lo <= (o[0] - base_ns) * 1e-9 < hi]
        return round(pct(e, 0.5), 3) if e else None

    # The state changes as the autopilot sees them: ODOMETRY degraded (quality falling below
    # half its value before the fault), stopped (no ODOMETRY for over 0.5 s: lost), a reset
    # (reset_counter stepping), back (the quality recovered), at s from the window's start.
    events, q_ref, degraded = [], None, False
    for prev, o in zip(sel, sel[1:]):
        t = round((o[0] - base_ns) * 1e-9 - t0, 2)
        q_ref = q_ref or prev[2]
        if (o[0] - prev[0]) * 1e-9 > 0.5:
            events.append([t, f"stopped {round((o[0] - prev[0]) * 1e-9, 2)} s"])
        if o[3] != prev[3]:
            events.append([t, f"reset {prev[3]}->{o[3]}"])
        if not degraded and o[2] < 0.5 * q_ref:
            degraded = True
            events.append([t, f"degraded (quality {o[2]})"])
        elif degraded and o[2] >= 0.5 * q_ref:
            degraded = False
            events.append([t, f"back (quality {o[2]})"])
    return {
        "autopilot_saw": events,
        "pos_err_before_m": err(t0 - 1.0, t0),
        "pos_err_during_max_m": max((o[7] for o in sel if o[7] is not None), default=None),
        "pos_err_after_m": err(t1 + 4.0, t1 + 5.0),
        "window_s": [round(t0, 3), round(t1, 3)],
        "odometry": len(sel),
        "max_gap_s": round(max(gaps), 3) if gaps else None,
        "first_after_end_s": round(after[0] - t1, 3) if after else None,
        "quality_min": min((o[2] for o in sel), default=None),
        "quality_after": [o[2] for o in sel if (o[0] - base_ns) * 1e-9 >= t1 + 4.0][-1:] or None,
        "reset_counters": resets,
    }


def simulate(rpeod, out, period, rate_cam, noise):
    traj = out + ".tum"
    write_trajectory(traj, period)
    t = time.monotonic()
    subprocess.check_call([rpeod, "simulate", "--out", out, "--trajectory", traj, "--seconds",
                           str(period), "--rate-cam", str(rate_cam), "--noise", noise],
                          stdout=subprocess.DEVNULL)
    return time.monotonic() - t


def wrap_discontinuity(seq):
    """The IMU step across the wrap (last sample -> first) against the largest step inside."""
    t_last = int(data_rows(rows(os.path.join(seq, "mav0/cam0/data.csv")))[-1].split(",")[0])
    v = [[float(x) for x in ln.split(",")[1:7]] for ln in data_rows(rows(os.path.join(seq, "mav0/imu0/data.csv")))
         if int(ln.split(",")[0]) < t_last]

    def step(a, b, lo, hi):
        return math.sqrt(sum((b[i] - a[i]) ** 2 for i in range(lo, hi)))
    inner_g = max(step(a, b, 0, 3) for a, b in zip(v, v[1:]))
    inner_a = max(step(a, b, 3, 6) for a, b in zip(v, v[1:]))
    return {"gyro_step_rad_s": step(v[-1], v[0], 0, 3), "gyro_step_max_inside": inner_g,
            "accel_step_m_s2": step(v[-1], v[0], 3, 6), "accel_step_max_inside": inner_a}


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "trajectory":
        ap = argparse.ArgumentParser(prog="soak.py trajectory")
        ap.add_argument("cmd")
        ap.add_argument("out")
        ap.add_argument("--period", type=float, default=20.0)
        a = ap.parse_args()
        write_trajectory(a.out, a.period)
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--seconds", type=float, default=None, help="instead of --minutes")
    ap.add_argument("--period", type=float, default=20.0, help="one lap of the flight, s")
    ap.add_argument("--rate-cam", type=float, default=10.0)
    ap.add_argument("--noise", default="on")
    ap.add_argument("--sequence", default=None, help="reuse a folder simulated by this tool")
    ap.add_argument("--out", default=os.path.join(REPO, "target", "soak"))
    ap.add_argument("--rpeod", default=os.path.join(REPO, "target", "release", "rpeod"))
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--faults", default="camera_blackout,frozen_frames,imu_gap,imu_spikes,link_loss,reboot")
    ap.add_argument("--link-loss-at", type=float, default=None, help="s after start (default 40%%)")
    ap.add_argument("--reboot-at", type=float, default=None, help="s after start (default 70%%)")
    ap.add_argument("--rss-every", type=float, default=5.0)
    ap.add_argument("--rss-from", type=float, default=120.0, help="RSS growth from this s on")
    a = ap.parse_args()
    total = a.seconds if a.seconds is not None else a.minutes * 60.0
    faults = set(f for f in a.faults.split(",") if f)
    os.makedirs(a.out, exist_ok=True)
    summary = {"seconds": total, "period_s": a.period}
    seq = a.sequence or os.path.join(a.out, "seq")
    if a.sequence is None:
        summary["simulate_s"] = round(simulate(a.rpeod, seq, a.period, a.rate_cam, a.noise), 1)
    summary["wrap"] = wrap_discontinuity(seq)
    folder = os.path.join(a.out, "faulted")
    windows, summary["faulted_copy"], length = faulted_copy(seq, folder, faults)
    span = loop_span_ns(os.path.join(folder, "mav0/cam0/data.csv"))
    loops = int(total * 1e9 // span) + 2
    summary.update(loop_span_s=span * 1e-9, loops=loops)

    epoch = time.monotonic_ns() + 4_000_000_000
    cfg = os.path.join(a.out, "config.toml")
    with open(cfg, "w") as f:
        f.write(f"[source]\nimu = \"mavlink\"\nreplay_start_mono_ns = {epoch}\nloops = {loops}\n"
                f"[service]\nstatus_interval_s = 5.0\nduration_s = {total + 6.0}\n")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log_path = os.path.join(a.out, "rpeod.log")
    env = {k: v for k, v in os.environ.items() if k not in ("RUST_LOG", "NOTIFY_SOCKET")}
    rp = subprocess.Popen([a.rpeod, "--config", cfg, "run", "--source", f"euroc:{folder}",
                           "--mavlink", f"udpin:127.0.0.1:{port}"],
                          stdout=subprocess.PIPE, stderr=open(log_path, "w"), env=env)
    fake_dur = total + 4.0
    link_at = a.link_loss_at if a.link_loss_at is not None else 0.4 * fake_dur
    reboot_at = a.reboot_at if a.reboot_at is not None else 0.7 * fake_dur
    odo_log = os.path.join(a.out, "odometry.jsonl")
    cmd = [a.python, os.path.join(REPO, "tools/fake_autopilot.py"), "--port", str(port),
           "--duration", str(fake_dur), "--sequence", folder, "--imu-epoch-mono-ns", str(epoch),
           "--loops", str(loops), "--loop-span-ns", str(span), "--odometry-log", odo_log]
    if "link_loss" in faults:
        cmd += ["--silent-at", str(link_at), "--silent-for", "5"]
    if "reboot" in faults:
        cmd += ["--reboot-at", str(reboot_at), "--reboot-for", "2"]
    fake_start = time.monotonic_ns()
    fake = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    rss = []

    def sample():
        t0 = time.monotonic()
        while rp.poll() is None:
            kb = rss_kb(rp.pid)
            if kb is not None:
                rss.append((time.monotonic() - t0, kb))
            time.sleep(a.rss_every)
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    fo, fe = fake.communicate()
    try:
        out, _ = rp.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        rp.send_signal(signal.SIGTERM)
        out, _ = rp.communicate(timeout=30)
    summary["rpeod_exit"] = rp.returncode
    if fake.returncode != 0:
        summary["fake_error"] = fe.decode()[-2000:]
        print(json.dumps(summary))
        sys.exit(1)
    j = json.loads(fo.decode().strip().splitlines()[-1])
    try:
        r = json.loads(out.decode().strip().splitlines()[-1])
    except (ValueError, IndexError):
        r = None
    log = open(log_path).read()

    at2 = [kb for t, kb in rss if t >= a.rss_from]
    summary["rss_kb"] = {"samples": len(rss), "first": rss[0][1] if rss else None, "from_s": a.rss_from,
                         "at_from": at2[0] if at2 else None, "end": rss[-1][1] if rss else None,
                         "max": max((kb for _, kb in rss), default=None)}
    if at2:
        summary["rss_kb"]["growth_mb"] = round((rss[-1][1] - at2[0]) / 1024.0, 3)
    # Per-minute ODOMETRY: rate and receipt - time_usec (both CLOCK_MONOTONIC), ms.
    odo = [json.loads(ln) for ln in open(odo_log)]
    per, errs = {}, {}
    for o in odo:
        m = int((o[0] - epoch) * 1e-9 // 60)
        per.setdefault(m, []).append((o[0] - o[1] * 1000) * 1e-6)
        if o[7] is not None:
            errs.setdefault(m, []).append(o[7])
    summary["odometry_per_minute"] = [
        {"minute": m, "hz": round(len(v) / 60.0, 2), "latency_ms_p50": round(pct(v, 0.5), 2),
         "latency_ms_p99": round(pct(v, 0.99), 2),
         "pos_err_m_p50": errs.get(m) and round(pct(errs[m], 0.5), 3)} for m, v in sorted(per.items()) if m >= 0]
    stamps = [o[1] for o in odo]
    summary["odometry"] = {"count": len(odo),
                           "non_increasing_time_usec": sum(1 for x, y in zip(stamps, stamps[1:]) if y <= x),
                           "reset_counters": sorted({o[3] for o in odo})}
    summary["imu"] = {"rows_per_loop": len(data_rows(rows(os.path.join(folder, "mav0/imu0/data.csv")))),
                      "sent_by_autopilot": j["imu_sent"], "lost_on_the_silent_link": j["imu_lost_silent"],
                      "rpeod_imu_in": r and r.get("imu_in"), "rpeod_imu_mavlink": r and r.get("imu_mavlink")}
    if r:
        m = r.get("imu_mavlink") or {}
        summary["imu"]["lost_in_transit"] = j["imu_sent"] - m.get("received", 0)  # UDP
        summary["imu"]["unexplained_drops"] = m.get("received", 0) - m.get("used", 0) - sum(
            m.get(k, 0) for k in ("before_timesync", "bad_time", "out_of_order", "non_finite", "not_updated"))
    # Each data fault in every loop, from the autopilot's side.
    # (Occurrences that overlap the link loss or the reboot are left to those.)
    # (A reboot's window runs on until TIMESYNC has restarted and the IMU flows again: 2 s more.)
    link_windows = [(ev["t"], ev["t"] + ev["for"]) for ev in j.get("silences", [])] + [
        (ev["t"], ev["t"] + ev["for"] + 2.0) for ev in j.get("reboots", [])]
    views, overlapped = {}, {}
    for name, (w0, w1) in windows.items():
        for k in range(loops):
            t0 = (epoch + k * span - fake_start) * 1e-9 + w0
            t1 = t0 + (w1 - w0)
            if t1 + 5.0 > total:
                break
            if any(t0 - 1.0 < b and a < t1 + 5.0 for a, b in link_windows):
                overlapped[name] = overlapped.get(name, 0) + 1
                continue
            views.setdefault(name, []).append(window_view(odo, t0, t1, fake_start))
    agg = {}
    for name, vs in views.items():
        agg[name] = {"occurrences": len(vs), "overlapping_link_faults": overlapped.get(name, 0),
                     "max_gap_s": max((v["max_gap_s"] or 0) for v in vs),
                     "max_first_after_end_s": max((v["first_after_end_s"] if v["first_after_end_s"] is not None else 99) for v in vs),
                     "recovered": sum(1 for v in vs if v["first_after_end_s"] is not None and v["first_after_end_s"] < 2.0),
                     "quality_min": min((v["quality_min"] for v in vs if v["quality_min"] is not None), default=None),
                     "pos_err_after_max_m": max((v["pos_err_after_m"] for v in vs if v["pos_err_after_m"] is not None), default=None),
                     "first": vs[0] if vs else None,
                     "each": [{k: v[k] for k in ("window_s", "first_after_end_s", "pos_err_after_m",
                                                  "reset_counters", "autopilot_saw")} for v in vs]}
    for key, name in (("silences", "link_loss"), ("reboots", "reboot")):
        for ev in j.get(key, []):
            t0, t1 = ev["t"], ev["t"] + ev["for"]
            v = window_view(odo, t0, t1, fake_start)
            if name == "reboot":
                v["interval_requests_after"] = [round(q["t"] - t1, 3) for q in j["interval_requests"] if q["t"] > t1]
                v["heartbeats_seen_within_3s_after"] = sum(1 for h in j["heartbeats"] if t1 <= h["t"] < t1 + 3)
            agg[name] = v
    summary["faults"] = agg
    # The wraps: a seamless loop shows no reset (reset_counter unchanged) and no ODOMETRY gap.
    wraps = []
    for k in range(1, loops):
        t = (epoch + k * span - fake_start) * 1e-9
        if t + 2.0 > total:
            break
        wraps.append(window_view(odo, t, t, fake_start))
    summary["wraps"] = {"count": len(wraps),
                        "with_reset": sum(1 for w in wraps if len(w["reset_counters"]) > 1),
                        "max_gap_s": max((w["max_gap_s"] or 0 for w in wraps), default=None)}
    summary["autopilot"] = {k: j.get(k) for k in ("odometry", "odometry_hz", "heartbeat_hz", "timesync_replies",
                                                 "timesync_bad_replies", "dropped_silent", "quality_min",
                                                 "pos_err_time_median", "pos_err_time_p90", "pos_err_time_max",
                                                 "att_err_time_median_deg", "silences", "reboots")}
    summary["autopilot"]["interval_requests"] = [round(q["t"], 2) for q in j["interval_requests"]]
    summary["rpeod_log"] = {
        "warnings": sum(1 for ln in log.splitlines() if " WARN " in ln),
        "clock_jumps": log.count("clock jumped"),
        "interval_restarts": log.count("asking again"),
        "panicked": "panicked" in log,
        "last_status": [ln for ln in log.splitlines() if "status:" in ln][-1:],
    }
    summary["report"] = r
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
