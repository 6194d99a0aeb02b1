"""A scripted PX4 stand-in for rpeod's service test: a real MAVLink 2 peer (pymavlink).

It talks to `rpeod run --mavlink udpin:127.0.0.1:PORT` from `udpout`, as PX4 (system 1,
component 1):
- sends HEARTBEATs (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4) at 1 Hz and TIMESYNC requests at 2 Hz
  on a clock `--clock-offset-s` ahead of CLOCK_MONOTONIC (so rpeod's offset estimate is checkable);
- answers rpeod's TIMESYNC requests and acknowledges its COMMAND_LONGs (ACCEPTED);
- keeps a flight mode and armed state as PX4 does: HEARTBEAT `custom_mode` is PX4's
  `px4_custom_mode` (main mode in byte 2, AUTO sub mode in byte 3), `base_mode` has
  SAFETY_ARMED while armed; it starts disarmed in POSCTL; MAV_CMD_DO_SET_MODE (param2 main,
  param3 sub) and MAV_CMD_COMPONENT_ARM_DISARM change them (a HEARTBEAT goes out at once on a
  change, where PX4 waits for its next 1 Hz one: rpeod's `failsafe_wait_s` covers that);
  `--pilot-switch-after-offboard S` plays a pilot switching to POSCTL S seconds after OFFBOARD
  was entered;
- EXTENDED_SYS_STATE at 5 Hz (landed state IN_AIR, or ON_GROUND with `--landed`);
- LOCAL_POSITION_NED at 30 Hz once ODOMETRY arrives: the last ODOMETRY position (EKF2 on our
  frame), moved `--local-position-offset` m north;
- PARAM_VALUE answers to PARAM_REQUEST_READ (EKF2_EV_CTRL 15, EKF2_HGT_REF 3, EKF2_EV_QMIN 1,
  COM_OF_LOSS_T 1.0, COM_OBL_RC_ACT 4 (Land) unless `--param NAME=VALUE`; integers encoded bytewise as PX4 does);
- sends malformed bytes a few times (garbage, a truncated frame, a frame with a bad checksum);
- records everything rpeod sends for `--duration` seconds and prints one JSON object of
  measurements; the Rust test (tests/service.rs) holds the pass/fail thresholds.

With `--imu-epoch-mono-ns T` it is also rpeod's IMU (`rpeod run --imu mavlink`): on
MAV_CMD_SET_MESSAGE_INTERVAL for HIGHRES_IMU (105) it streams the sequence's imu0/data.csv as
HIGHRES_IMU at the requested interval, in PX4's FRD body frame, stamped on its own clock (the
same `--clock-offset-s` clock as its TIMESYNC). Sample `t` of the recording is due at
CLOCK_MONOTONIC `T + (t - t_cam0)`, `t_cam0` the first cam0 timestamp: the same timeline rpeod's
replayed camera is given by `[source] replay_start_mono_ns = T`. `--ignore-interval-requests N`
leaves the first N such commands unanswered (rpeod must retry); `--nan-imu K` injects K extra
HIGHRES_IMU with NaN fields (rpeod must skip and count them). rpeod then stamps ODOMETRY with the
estimate's time on its clock, so positions are also compared with the ground truth AT THAT TIME
(`pos_err_time_*`), which the space-nearest comparison below cannot see.

`--signing-key HEX` signs everything it sends (pymavlink's MAVLink 2 signing) and refuses what
rpeod sends unsigned or badly signed (`rpeod_unsigned_or_bad`, `rpeod_signed_ok`); with it,
`--inject-unsigned N` sends N unsigned TIMESYNC requests and `--replay N` re-sends N earlier signed
ones byte for byte: rpeod must answer none of them (`unsigned_answered`, `replay_answered`).
`--foreign` adds a second sender on its own port: a ground station (system 42, MAV_TYPE_GCS)
sending HEARTBEATs and TIMESYNC requests at 5 Hz and random garbage datagrams at 10 Hz; whatever
rpeod sends to it is counted (`foreign_received`, which must stay 0).

ODOMETRY goes through EKF2's external-vision acceptance rule (PX4's
`src/modules/ekf2/EKF/estimator_interface.cpp`, `setExtVisionData`): a sample is buffered only
when its time is at least the minimum observation interval (`--ev-min-interval-us`, one EKF2
update period: 10 ms by default) after the newest buffered one; the rest are counted as not
newer (`ev_rejected_not_newer`) or too close (`ev_rejected_too_close`). With EKF2_EV_QMIN = 1
(the README's advice) samples of quality < 1 are counted as `ev_quality_rejected`, and those with
an unknown (NaN) covariance as `ev_nan_covariance`. `odometry_log` lists every ODOMETRY as
[receipt CLOCK_MONOTONIC ns, time_usec, quality, first pose variance] and `odometry_gaps` the
receipt gaps over 0.2 s as [start s, length s], so the test can see the stream's state changes.

Soak options (tools/soak.py): `--loops N --loop-span-ns S` streams the IMU recording N times,
loop k shifted by k*S (as rpeod's `[source] loops`); `--silent-at T --silent-for D` is a link
loss (nothing sent, everything received dropped, from T s after start for D s);
`--reboot-at T` is an autopilot reboot: silent for `--reboot-for` s, then its clock restarts
from zero (a TIMESYNC jump), its HIGHRES_IMU stream is forgotten until asked for again;
`--odometry-log FILE` writes every ODOMETRY as a JSON line (receipt time on CLOCK_MONOTONIC).

ODOMETRY positions are compared with the sequence's ground truth converted to NED/FRD by the
nearest ground-truth sample (rpeod stamps ODOMETRY with its own clock, not the dataset's), after
the initial alignment PX4's EKF2 would also make: the first ODOMETRY (the simulated vehicle hovers
at rest for its first second) is put on the first ground-truth pose by a yaw rotation and a
translation (VIO's world has its own origin and yaw; ground-truth replay needs none).
"""
import argparse
import bisect
import json
import math
import os
import random
import struct
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_env  # noqa: E402

bench_env.ensure(["pymavlink==2.4.49"], ["pymavlink"])

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402


def qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    )


def mat_to_q(m):
    tr = m[0][0] + m[1][1] + m[2][2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        return (0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s)
    if m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]) * 2
        return ((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s)
    if m[1][1] > m[2][2]:
        s = math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]) * 2
        return ((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s)
    s = math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]) * 2
    return ((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s)


def q_angle(a, b):
    d = abs(sum(x * y for x, y in zip(a, b)))
    return 2 * math.acos(min(1.0, d))


# R_ned_enu * R_enu_imu * R_imu_flu * R_flu_frd, with the default (EuRoC) mounting.
Q_NED_ENU = mat_to_q([[0, 1, 0], [1, 0, 0], [0, 0, -1]])
Q_FLU_IMU = mat_to_q([[0, 0, 1], [0, -1, 0], [1, 0, 0]])
Q_IMU_FLU = (Q_FLU_IMU[0], -Q_FLU_IMU[1], -Q_FLU_IMU[2], -Q_FLU_IMU[3])
Q_FLU_FRD = mat_to_q([[1, 0, 0], [0, -1, 0], [0, 0, -1]])


def yaw_of(q):
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def read_csv(path):
    rows = []
    with open(path) as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            rows.append([float(x) for x in line.split(",")])
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--sequence", required=True, help="the ASL folder rpeod replays")
    ap.add_argument("--clock-offset-s", type=float, default=5.0)
    ap.add_argument("--standoff", type=float, default=2.5)
    ap.add_argument("--height", type=float, default=1.0)
    ap.add_argument("--imu-epoch-mono-ns", type=int, default=None,
                    help="stream HIGHRES_IMU: CLOCK_MONOTONIC time of the first cam0 frame")
    ap.add_argument("--ignore-interval-requests", type=int, default=0)
    ap.add_argument("--nan-imu", type=int, default=0)
    ap.add_argument("--signing-key", default=None, help="64 hex digits: sign, and require signatures")
    ap.add_argument("--signing-link-id", type=int, default=0)
    ap.add_argument("--inject-unsigned", type=int, default=0)
    ap.add_argument("--replay", type=int, default=0)
    ap.add_argument("--foreign", action="store_true")
    ap.add_argument("--ev-min-interval-us", type=int, default=10000)
    ap.add_argument("--loops", type=int, default=1)
    ap.add_argument("--loop-span-ns", type=int, default=0)
    ap.add_argument("--silent-at", type=float, default=None)
    ap.add_argument("--silent-for", type=float, default=5.0)
    ap.add_argument("--reboot-at", type=float, default=None)
    ap.add_argument("--reboot-for", type=float, default=2.0)
    ap.add_argument("--odometry-log", default=None)
    ap.add_argument("--landed", action="store_true", help="EXTENDED_SYS_STATE says ON_GROUND")
    ap.add_argument("--local-position-offset", type=float, default=0.0)
    ap.add_argument("--pilot-switch-after-offboard", type=float, default=None)
    ap.add_argument("--param", action="append", default=[], help="NAME=VALUE answered")
    ap.add_argument("--ready-file", default=None,
                    help="first wait for rpeod's first message (sending only HEARTBEATs), then "
                         "create this file and run --duration from there")
    a = ap.parse_args()
    odo_log = open(a.odometry_log, "w") if a.odometry_log else None
    params = {"EKF2_EV_CTRL": (15, "i"), "EKF2_HGT_REF": (3, "i"), "EKF2_EV_QMIN": (1, "i"),
              "COM_OF_LOSS_T": (1.0, "f"), "COM_OBL_RC_ACT": (4, "i")}
    for kv in a.param:
        k, v = kv.split("=")
        kind = params.get(k, (0, "f"))[1]
        params[k] = (int(v) if kind == "i" else float(v), kind)

    gt = read_csv(os.path.join(a.sequence, "mav0/state_groundtruth_estimate0/data.csv"))
    gt_ned = [(r[2], r[1], -r[3]) for r in gt]
    gt_q = [qmul(qmul(qmul(Q_NED_ENU, (r[4], r[5], r[6], r[7])), Q_IMU_FLU), Q_FLU_FRD) for r in gt]
    tpath = os.path.join(a.sequence, "mav0/target0/data.csv")
    target = read_csv(tpath) if os.path.exists(tpath) else []
    target_t = [r[0] for r in target]

    def nearest_gt(p, hint):
        # Local search around the previous match (the trajectory is sampled at 200 Hz).
        best, best_d = None, float("inf")
        lo = 0 if hint is None else max(0, hint - 400)
        hi = len(gt_ned) if hint is None else min(len(gt_ned), hint + 400)
        for i in range(lo, hi):
            g = gt_ned[i]
            d = (g[0] - p[0]) ** 2 + (g[1] - p[1]) ** 2 + (g[2] - p[2]) ** 2
            if d < best_d:
                best, best_d = i, d
        return best, math.sqrt(best_d)

    imu_mode = a.imu_epoch_mono_ns is not None
    imu_rows, t_cam0 = [], 0
    if imu_mode:
        imu_rows = read_csv(os.path.join(a.sequence, "mav0/imu0/data.csv"))
        with open(os.path.join(a.sequence, "mav0/cam0/data.csv")) as fh:
            t_cam0 = next(int(line.split(",")[0]) for line in fh
                          if line.strip() and not line.startswith("#"))
    # The recording's nanoseconds as floats lose < 1 us at 1e9 s; read the integer stamps.
    imu_t = []
    if imu_mode:
        with open(os.path.join(a.sequence, "mav0/imu0/data.csv")) as fh:
            imu_t = [int(line.split(",")[0]) for line in fh if line.strip() and not line.startswith("#")]
    gt_t = []
    with open(os.path.join(a.sequence, "mav0/state_groundtruth_estimate0/data.csv")) as fh:
        gt_t = [int(line.split(",")[0]) for line in fh if line.strip() and not line.startswith("#")]

    def gt_at(t_ns):
        """Ground truth (NED position, q_ned_frd) interpolated linearly to t_ns (nearest q)."""
        k = bisect.bisect_left(gt_t, t_ns)
        if k <= 0 or k >= len(gt_t):
            return None
        t0, t1 = gt_t[k - 1], gt_t[k]
        w = (t_ns - t0) / (t1 - t0)
        p = tuple(gt_ned[k - 1][i] + w * (gt_ned[k][i] - gt_ned[k - 1][i]) for i in range(3))
        return p, gt_q[k if w >= 0.5 else k - 1]

    conn = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{a.port}", source_system=1, source_component=1, dialect="common"
    )
    if a.signing_key is not None:
        conn.setup_signing(bytes.fromhex(a.signing_key), sign_outgoing=True,
                           link_id=a.signing_link_id)
    foreign = None
    if a.foreign:
        foreign = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{a.port}", source_system=42, source_component=190, dialect="common"
        )
    rnd = random.Random(16)
    off_ns = int(a.clock_offset_s * 1e9)

    def our_clock():
        return time.monotonic_ns() + off_ns

    res = {
        "heartbeats": [], "odometry": 0, "odometry_times": [], "quat_norm_err_max": 0.0,
        "bad_frames": 0, "bad_estimator_type": 0, "pos_err_max": 0.0, "att_err_max_deg": 0.0,
        "pos_err_samples": 0, "gt_progress": 0, "reset_counters": [], "quality": [],
        "timesync_requests_sent": 0, "timesync_replies": 0, "timesync_bad_replies": 0,
        "timesync_requests_from_rpeod": 0, "setpoints": 0, "setpoint_times": [],
        "setpoint_bad": 0, "setpoint_following": 0, "setpoint_dist_err": [], "setpoint_holds": 0, "holds_after_following": 0,
        "setpoint_yaw_err_max_deg": 0.0, "commands": [], "garbage_sent": 0,
        "sysid_compid": [], "header_ok": True, "replies_after_garbage": 0,
        "odometry_after_garbage": 0,
        "imu_sent": 0, "imu_nan_sent": 0, "interval_requests": [], "imu_stride": None,
        "odometry_time_matched": 0,
        "rpeod_signed_ok": 0, "rpeod_unsigned_or_bad": 0, "unsigned_sent": 0, "unsigned_answered": 0,
        "replay_sent": 0, "replay_answered": 0, "foreign_sent": 0, "foreign_garbage_sent": 0,
        "foreign_received": 0, "foreign_sent_heard": 0, "foreign_garbage_bytes_heard": 0,
        "ev_accepted": 0, "ev_rejected_not_newer": 0, "ev_rejected_too_close": 0,
        "ev_quality_rejected": 0, "ev_nan_covariance": 0, "time_usec_non_increasing": 0,
        "odometry_log": [], "odometry_gaps": [],
        "imu_lost_silent": 0, "dropped_silent": 0, "silences": [], "reboots": [],
        "mode_changes": [], "param_requests": [], "setpoints_above_vehicle": 0,
        "setpoint_max_climb_m": None, "following_after_pilot_switch": 0,
        "offboard_requests": 0, "arm_requests": 0, "failsafe_requests": 0, "acks_sent": 0,
    }
    # PX4's state: POSCTL, disarmed.
    mode = [3, 0]
    armed = [False]
    entered_offboard = [None]
    pilot_switched = [False]
    last_odo = [None]
    next_ess = [0.0]
    next_lpos = [0.0]

    def send_heartbeat():
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed[0] else 0)
        conn.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                                (mode[0] << 16) | (mode[1] << 24), mav.MAV_STATE_STANDBY)

    def set_mode(main, sub, t, by):
        if [main, sub] != mode:
            mode[0], mode[1] = main, sub
            res["mode_changes"].append({"t": t, "main": main, "sub": sub, "by": by})
            entered_offboard[0] = t if main == 6 else None
            send_heartbeat()
    heard_rpeod = False  # rpeod's socket is open: what is sent from now on reaches it
    rpeod_last_rx = None  # when rpeod was last heard (time.monotonic())
    # (time, count) of foreign messages and garbage sent once rpeod was heard: those until 0.1 s
    # before rpeod's last message reached a running rpeod (it may stop before the fake does).
    foreign_heard_at, foreign_garbage_at = [], []
    unsigned_ts = set()  # ts1 of unsigned requests: rpeod must not answer them
    signed_raw = []  # (ts1, bytes) of signed requests, for replays
    replayed_ts = set()  # ts1 whose original was answered and whose copy was sent
    next_inject = time.monotonic() + 1.5
    next_foreign = time.monotonic()
    next_foreign_garbage = time.monotonic()
    ev_last_accepted = None  # time_usec of the newest sample EKF2 buffered
    ev_prev_t = None  # time_usec of the previous ODOMETRY
    ev_prev_rx = None
    imu_next = 0  # the next recorded IMU sample (samples happen whether or not they are sent)
    imu_loop = 0
    silent_until = None  # link loss or reboot in progress: until this time.monotonic()
    silent_at = [(a.silent_at, a.silent_for, False)] if a.silent_at is not None else []
    if a.reboot_at is not None:
        silent_at = sorted(silent_at + [(a.reboot_at, a.reboot_for, True)])
    imu_stride = None  # None until SET_MESSAGE_INTERVAL asked for HIGHRES_IMU
    imu_first_sent = None
    nan_left = a.nan_imu
    ignored_left = a.ignore_interval_requests
    align_t = None  # time-matched alignment: (dyaw, odometry origin, ground-truth origin)
    time_errs, time_att_errs = [], []
    pending_ts = {}
    if a.ready_file:
        # rpeod may still be starting (its udpin learns our address from our first datagram).
        next_wait_hb = 0.0
        while True:
            if time.monotonic() >= next_wait_hb:
                send_heartbeat()
                next_wait_hb = time.monotonic() + 0.5
            m = conn.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_type() != "BAD_DATA":
                break
        open(a.ready_file, "w").close()
    start = time.monotonic()
    next_hb = start
    next_ts = start + 0.25
    garbage_at = [start + 2.0, start + 5.0, start + 8.0]
    last_garbage = start + 8.0
    hint = None
    last_gt_t = None
    align = None  # (dyaw, odometry origin, ground-truth origin)
    prev_sp = None
    while time.monotonic() - start < a.duration:
        now = time.monotonic()
        if imu_mode:
            now_ns = time.monotonic_ns()
            while True:
                if imu_next >= len(imu_rows) and imu_loop + 1 < a.loops and a.loop_span_ns > 0:
                    imu_next, imu_loop = 0, imu_loop + 1
                if not (imu_next < len(imu_rows) and a.imu_epoch_mono_ns + (imu_t[imu_next] - t_cam0) + imu_loop * a.loop_span_ns <= now_ns):
                    break
                k = imu_next
                imu_next += 1
                if imu_stride is None or k % imu_stride:
                    continue
                if silent_until is not None:
                    res["imu_lost_silent"] += 1
                    continue
                r = imu_rows[k]
                due = a.imu_epoch_mono_ns + (imu_t[k] - t_cam0) + imu_loop * a.loop_span_ns
                t_us = (due + off_ns) // 1000
                # The recording's IMU (x up, y right, z forward) in PX4's FRD body: (z, y, -x).
                gx, gy, gz, ax, ay, az = r[1], r[2], r[3], r[4], r[5], r[6]
                conn.mav.highres_imu_send(t_us, az, ay, -ax, gz, gy, -gx, 0.0, 0.0, 0.0,
                                          0.0, 0.0, 0.0, 20.0, 0x3F | 0x1000)
                res["imu_sent"] += 1
                if imu_first_sent is None:
                    imu_first_sent = now
                if nan_left > 0 and now - imu_first_sent > 2.0 * (a.nan_imu - nan_left + 1):
                    # A broken sample between two good ones (its time would be acceptable).
                    conn.mav.highres_imu_send(t_us + 1, float("nan"), ay, -ax, gz, float("nan"), -gx,
                                              0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 20.0, 0x3F)
                    res["imu_nan_sent"] += 1
                    nan_left -= 1
        if silent_at and now - start >= silent_at[0][0]:
            t_s, d_s, reboot = silent_at.pop(0)
            silent_until = now + d_s
            res["reboots" if reboot else "silences"].append({"t": now - start, "for": d_s})
            if reboot:
                # The boot clock restarts at zero when the silence ends; streams are forgotten.
                off_ns = -int((now + d_s) * 1e9)
                imu_stride = None
                pending_ts.clear()
        if silent_until is not None:
            if now < silent_until:
                if conn.recv_match(blocking=True, timeout=0.001) is not None:
                    res["dropped_silent"] += 1
                continue
            silent_until = None
            next_hb = next_ts = now
        if now >= next_hb:
            send_heartbeat()
            next_hb += 1.0
        t_now = now - start
        if t_now >= next_ess[0]:
            landed = mav.MAV_LANDED_STATE_ON_GROUND if a.landed else mav.MAV_LANDED_STATE_IN_AIR
            conn.mav.extended_sys_state_send(mav.MAV_VTOL_STATE_UNDEFINED, landed)
            next_ess[0] += 0.2
        if last_odo[0] is not None and t_now >= next_lpos[0]:
            ox, oy, oz = last_odo[0]
            conn.mav.local_position_ned_send(int(t_now * 1000), ox + a.local_position_offset,
                                             oy, oz, 0.0, 0.0, 0.0)
            next_lpos[0] = t_now + 1.0 / 30.0
        if (a.pilot_switch_after_offboard is not None and not pilot_switched[0]
                and entered_offboard[0] is not None
                and t_now - entered_offboard[0] >= a.pilot_switch_after_offboard):
            pilot_switched[0] = True
            res["pilot_switch_t"] = t_now
            set_mode(3, 0, t_now, "pilot")
        if now >= next_ts:
            ts1 = our_clock()
            pending_ts[ts1] = time.monotonic_ns()
            if a.signing_key is not None and len(signed_raw) < a.replay:
                buf = conn.mav.timesync_encode(0, ts1).pack(conn.mav)
                conn.write(buf)
                signed_raw.append((ts1, bytes(buf)))
            else:
                conn.mav.timesync_send(0, ts1)
            res["timesync_requests_sent"] += 1
            next_ts += 0.5
        if a.signing_key is not None and now >= next_inject:
            next_inject += 0.5
            if res["unsigned_sent"] < a.inject_unsigned:
                ts1 = our_clock() + 1  # never a pending request's
                unsigned_ts.add(ts1)
                conn.mav.signing.sign_outgoing = False
                conn.mav.timesync_send(0, ts1)
                conn.mav.signing.sign_outgoing = True
                res["unsigned_sent"] += 1
            answered = [(t, b) for t, b in signed_raw if t not in pending_ts and t not in replayed_ts]
            if answered and res["replay_sent"] < a.replay:
                t, b = answered[0]
                replayed_ts.add(t)
                conn.write(b)
                res["replay_sent"] += 1
        if foreign is not None:
            if now >= next_foreign:
                next_foreign += 0.2
                foreign.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                foreign.mav.timesync_send(0, our_clock())
                res["foreign_sent"] += 2
                if heard_rpeod:
                    foreign_heard_at.append((now, 2))
            if now >= next_foreign_garbage:
                next_foreign_garbage += 0.1
                junk = bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 300)))
                foreign.write(junk)
                res["foreign_garbage_sent"] += 1
                if heard_rpeod:
                    foreign_garbage_at.append((now, len(junk)))
            while True:
                fm = foreign.recv_match(blocking=False)
                if fm is None:
                    break
                if fm.get_type() != "BAD_DATA":
                    res["foreign_received"] += 1
        if garbage_at and now >= garbage_at[0]:
            garbage_at.pop(0)
            # Random bytes, a truncated MAVLink 2 frame, and a heartbeat with a broken CRC.
            conn.write(bytes(range(7, 200, 3)))
            conn.write(b"\xfd\x09\x00\x00\x05\x01\x01\x00\x00")
            hb = conn.mav.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0)
            buf = bytearray(hb.pack(conn.mav))
            buf[-1] ^= 0xFF
            conn.write(bytes(buf))
            res["garbage_sent"] += 1
        m = conn.recv_match(blocking=True, timeout=0.001 if imu_mode else 0.01)
        if m is None:
            continue
        t_rx = time.monotonic() - start
        heard_rpeod = True
        rpeod_last_rx = time.monotonic()
        typ = m.get_type()
        if typ == "BAD_DATA":
            if "signature" in str(getattr(m, "reason", "")):
                res["rpeod_unsigned_or_bad"] += 1
            continue
        if a.signing_key is not None and getattr(m, "_signed", False):
            res["rpeod_signed_ok"] += 1
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src not in res["sysid_compid"]:
            res["sysid_compid"].append(src)
        if src != (1, 197):
            res["header_ok"] = False
        if typ == "HEARTBEAT":
            res["heartbeats"].append({"t": t_rx, "type": m.type, "autopilot": m.autopilot,
                                      "status": m.system_status})
        elif typ == "ODOMETRY":
            res["odometry"] += 1
            last_odo[0] = (m.x, m.y, m.z)
            if time.monotonic() > last_garbage:
                res["odometry_after_garbage"] += 1
            res["odometry_times"].append(t_rx)
            n = math.sqrt(sum(x * x for x in m.q))
            res["quat_norm_err_max"] = max(res["quat_norm_err_max"], abs(n - 1.0))
            if m.frame_id != mav.MAV_FRAME_LOCAL_FRD or m.child_frame_id != mav.MAV_FRAME_BODY_FRD:
                res["bad_frames"] += 1
            if m.estimator_type != mav.MAV_ESTIMATOR_TYPE_VIO:
                res["bad_estimator_type"] += 1
            res["reset_counters"].append(m.reset_counter)

            res["quality"].append(m.quality)
            rx_ns = time.monotonic_ns()
            pv = m.pose_covariance[0]
            res["odometry_log"].append([rx_ns, m.time_usec, m.quality, None if math.isnan(pv) else pv])
            if ev_prev_rx is not None and rx_ns - ev_prev_rx > 200_000_000:
                res["odometry_gaps"].append([round((ev_prev_rx / 1e9) - start, 3),
                                             round((rx_ns - ev_prev_rx) / 1e9, 3)])
            ev_prev_rx = rx_ns
            if ev_prev_t is not None and m.time_usec <= ev_prev_t:
                res["time_usec_non_increasing"] += 1
            ev_prev_t = m.time_usec
            if math.isnan(m.pose_covariance[0]):
                res["ev_nan_covariance"] += 1
            if m.quality < 1:
                res["ev_quality_rejected"] += 1
            if ev_last_accepted is not None and m.time_usec <= ev_last_accepted:
                res["ev_rejected_not_newer"] += 1
            elif ev_last_accepted is not None and m.time_usec < ev_last_accepted + a.ev_min_interval_us:
                res["ev_rejected_too_close"] += 1
            else:
                res["ev_accepted"] += 1
                ev_last_accepted = m.time_usec
            q_odo = tuple(m.q)
            if imu_mode:
                # rpeod stamps ODOMETRY with the estimate's time on its clock (CLOCK_MONOTONIC).
                t_rec = m.time_usec * 1000 - a.imu_epoch_mono_ns
                if a.loop_span_ns > 0:
                    t_rec %= a.loop_span_ns  # a periodic flight: the same ground truth each loop
                g = gt_at(t_rec + t_cam0)
                if g is not None:
                    gp, gq = g
                    if align_t is None:
                        align_t = (yaw_of(gq) - yaw_of(q_odo), (m.x, m.y, m.z), gp)
                    dyaw, o0, g0 = align_t
                    c, sn = math.cos(dyaw), math.sin(dyaw)
                    dx, dy, dz = m.x - o0[0], m.y - o0[1], m.z - o0[2]
                    p = (g0[0] + c * dx - sn * dy, g0[1] + sn * dx + c * dy, g0[2] + dz)
                    time_errs.append(math.dist(p, gp))
                    q_al = qmul((math.cos(dyaw / 2), 0.0, 0.0, math.sin(dyaw / 2)), q_odo)
                    time_att_errs.append(math.degrees(q_angle(q_al, gq)))
                    res["odometry_time_matched"] += 1
            if odo_log:  # with the position error at its own time when matched, else None
                err = time_errs[-1] if imu_mode and g is not None else None
                odo_log.write(json.dumps([time.monotonic_ns(), m.time_usec, m.quality, m.reset_counter,
                                          m.x, m.y, m.z, err]) + "\n")
            if align is None:
                align = (yaw_of(gt_q[0]) - yaw_of(q_odo), (m.x, m.y, m.z), gt_ned[0])
                res["align_yaw_deg"] = math.degrees(align[0])
            dyaw, o0, g0 = align
            c, sn = math.cos(dyaw), math.sin(dyaw)
            dx, dy, dz = m.x - o0[0], m.y - o0[1], m.z - o0[2]
            p = (g0[0] + c * dx - sn * dy, g0[1] + sn * dx + c * dy, g0[2] + dz)
            q_al = qmul((math.cos(dyaw / 2), 0.0, 0.0, math.sin(dyaw / 2)), q_odo)
            i, d = nearest_gt(p, hint)
            if i is not None:
                hint = i
                res["pos_err_max"] = max(res["pos_err_max"], d)
                res.setdefault("pos_errs", []).append(d)
                att = math.degrees(q_angle(q_al, gt_q[i]))
                res["att_err_max_deg"] = max(res["att_err_max_deg"], att)
                res.setdefault("att_errs", []).append(att)
                res["pos_err_samples"] += 1
                if last_gt_t is not None and gt[i][0] > last_gt_t:
                    res["gt_progress"] += 1
                last_gt_t = gt[i][0]
        elif typ == "TIMESYNC":
            if m.tc1 == 0:
                res["timesync_requests_from_rpeod"] += 1
                conn.mav.timesync_send(our_clock(), m.ts1)
            elif m.ts1 in unsigned_ts:
                res["unsigned_answered"] += 1
            elif m.ts1 in replayed_ts:
                res["replay_answered"] += 1
            elif m.ts1 in pending_ts:
                sent = pending_ts.pop(m.ts1)
                got = time.monotonic_ns()
                # rpeod's clock is CLOCK_MONOTONIC: its tc1 lies between our send and receipt.
                if sent - 1_000_000 <= m.tc1 <= got + 1_000_000:
                    res["timesync_replies"] += 1
                    if time.monotonic() > last_garbage:
                        res["replies_after_garbage"] += 1
                else:
                    res["timesync_bad_replies"] += 1
        elif typ == "SET_POSITION_TARGET_LOCAL_NED":
            res["setpoints"] += 1
            res["setpoint_times"].append(t_rx)
            if (m.type_mask != 2552 or m.coordinate_frame != mav.MAV_FRAME_LOCAL_NED
                    or (m.target_system, m.target_component) != (1, 1)):
                res["setpoint_bad"] += 1
            sp = (m.x, m.y, m.z)
            if last_odo[0] is not None:
                # NED: up is -z. How far above the vehicle's last ODOMETRY is the setpoint?
                climb = last_odo[0][2] - m.z
                prev_climb = res["setpoint_max_climb_m"]
                res["setpoint_max_climb_m"] = climb if prev_climb is None else max(prev_climb, climb)
                if climb > 0.1:
                    res["setpoints_above_vehicle"] += 1
            # Setpoints are in rpeod's frame: move them with the same alignment as ODOMETRY.
            sx, sy, sz, syaw = m.x, m.y, m.z, m.yaw
            if align is not None:
                dyaw, o0, g0 = align
                c, sn = math.cos(dyaw), math.sin(dyaw)
                dx, dy, dz = m.x - o0[0], m.y - o0[1], m.z - o0[2]
                sx, sy, sz = g0[0] + c * dx - sn * dy, g0[1] + sn * dx + c * dy, g0[2] + dz
                syaw = m.yaw + dyaw
            if prev_sp == sp:
                res["setpoint_holds"] += 1
                if res["setpoint_following"] > 0:
                    # Holding after having followed: the target was lost.
                    res["holds_after_following"] += 1
            prev_sp = sp
            if target and last_gt_t is not None:
                k = min(bisect.bisect_left(target_t, last_gt_t), len(target) - 1)
                tn, te, td = target[k][2], target[k][1], -target[k][3]
                horiz = math.hypot(sx - tn, sy - te)
                dz = -(sz - td)
                err = abs(horiz - a.standoff) + abs(dz - a.height)
                res["setpoint_dist_err"].append(round(err, 3))
                if abs(horiz - a.standoff) < 0.5 and abs(dz - a.height) < 0.4:
                    res["setpoint_following"] += 1
                    if pilot_switched[0]:
                        res["following_after_pilot_switch"] += 1
                    want = math.atan2(te - sy, tn - sx)
                    e = abs((syaw - want + math.pi) % (2 * math.pi) - math.pi)
                    res["setpoint_yaw_err_max_deg"] = max(res["setpoint_yaw_err_max_deg"], math.degrees(e))
        elif typ == "COMMAND_LONG":
            if m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                res["interval_requests"].append({"t": t_rx, "param1": m.param1, "param2": m.param2,
                                                 "confirmation": m.confirmation,
                                                 "target": [m.target_system, m.target_component]})
                if ignored_left > 0:
                    ignored_left -= 1  # lost, as UDP may: rpeod must send it again
                    continue
                if imu_mode and int(m.param1) == 105 and m.param2 > 0 and len(imu_t) > 1:
                    dt_us = (imu_t[-1] - imu_t[0]) / (len(imu_t) - 1) / 1000.0
                    imu_stride = max(1, round(m.param2 / dt_us))
                    res["imu_stride"] = imu_stride
                conn.mav.command_ack_send(m.command, mav.MAV_RESULT_ACCEPTED, 0, 0, src[0], src[1])
                continue
            res["commands"].append({"t": t_rx, "command": m.command, "param1": m.param1,
                                    "param2": m.param2, "param3": m.param3,
                                    "confirmation": m.confirmation,
                                    "target": [m.target_system, m.target_component]})
            conn.mav.command_ack_send(m.command, mav.MAV_RESULT_ACCEPTED, 0, 0, src[0], src[1])
            res["acks_sent"] += 1
            if m.command == mav.MAV_CMD_DO_SET_MODE:
                main, sub = int(m.param2), int(m.param3)
                if main == 6:
                    res["offboard_requests"] += 1
                else:
                    res["failsafe_requests"] += 1
                set_mode(main, sub if main == 4 else 0, t_rx, "rpeod")
            elif m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                res["arm_requests"] += 1
                if armed[0] != (m.param1 == 1.0):
                    armed[0] = m.param1 == 1.0
                    send_heartbeat()
        elif typ == "PARAM_REQUEST_READ":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            name = name.rstrip("\x00")
            res["param_requests"].append(name)
            if name in params:
                v, kind = params[name]
                if kind == "i":
                    raw, ptype = struct.unpack("<f", struct.pack("<i", v))[0], mav.MAV_PARAM_TYPE_INT32
                else:
                    raw, ptype = float(v), mav.MAV_PARAM_TYPE_REAL32
                conn.mav.param_value_send(name.encode(), raw, ptype, len(params),
                                          sorted(params).index(name))
    res["odometry_hz"] = len(res["odometry_times"]) / max(1e-9, res["odometry_times"][-1] - res["odometry_times"][0]) if len(res["odometry_times"]) > 1 else 0.0
    st = res["setpoint_times"]
    res["setpoint_hz"] = (len(st) - 1) / max(1e-9, st[-1] - st[0]) if len(st) > 1 else 0.0
    hb = res["heartbeats"]
    res["heartbeat_hz"] = (len(hb) - 1) / max(1e-9, hb[-1]["t"] - hb[0]["t"]) if len(hb) > 1 else 0.0
    res["first_setpoint_t"] = st[0] if st else None
    res["final_mode"] = {"main": mode[0], "sub": mode[1], "armed": armed[0]}
    del res["odometry_times"]
    del res["setpoint_times"]
    pe = sorted(res.pop("pos_errs", [])) or [float("nan")]
    res["pos_err_median"] = pe[len(pe) // 2]
    ae = sorted(res.pop("att_errs", [])) or [float("nan")]
    res["att_err_median_deg"] = ae[len(ae) // 2]
    # Only in --imu-epoch-mono-ns mode (None otherwise: JSON has no NaN).
    te, ta = sorted(time_errs), sorted(time_att_errs)
    res["pos_err_time_median"] = te[len(te) // 2] if te else None
    res["pos_err_time_p90"] = te[min(len(te) - 1, int(0.9 * len(te)))] if te else None
    res["pos_err_time_max"] = te[-1] if te else None
    res["att_err_time_median_deg"] = ta[len(ta) // 2] if ta else None
    res["att_err_time_max_deg"] = ta[-1] if ta else None
    res["reset_counter_values"] = sorted(set(res.pop("reset_counters")))
    q = res.pop("quality")
    res["quality_min"] = min(q) if q else None
    e = sorted(res.pop("setpoint_dist_err"))
    res["setpoint_err_median"] = e[len(e) // 2] if e else None
    if rpeod_last_rx is not None:
        until = rpeod_last_rx - 0.1
        res["foreign_sent_heard"] = sum(n for t, n in foreign_heard_at if t <= until)
        res["foreign_garbage_bytes_heard"] = sum(n for t, n in foreign_garbage_at if t <= until)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
