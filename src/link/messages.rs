//! Builders for the MAVLink messages rpeod sends. Pure functions: every field is decided here,
//! and the unit tests below check them one by one.
//!
//! Frames: inputs are in rpeod's conventions (world z-up read as ENU, body = IMU frame, see
//! [`super::frames`]); outputs are PX4's (local NED, body FRD).

use mavlink::dialects::common::{
    COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavEstimatorType, MavFrame,
    MavMessage, MavModeFlag, MavState, MavType, ODOMETRY_DATA, PARAM_REQUEST_READ_DATA,
    PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA, TIMESYNC_DATA,
};
use nalgebra::{Isometry3, Matrix3, Vector3};

use super::autopilot::Px4Mode;
use super::frames::{imu_state_to_ned, r_flu_frd};
use crate::estimator::EstimatorOutput;

/// `POSITION_TARGET_TYPEMASK` for position + yaw: velocity, acceleration and yaw rate ignored
/// (8+16+32 + 64+128+256 + 2048 = 2552).
pub const TYPE_MASK_POSITION_YAW: u16 = 2552;

/// Indices of the diagonal in a row-major upper triangle of a 6x6 matrix (21 entries).
pub const UPPER_TRIANGLE_DIAGONAL: [usize; 6] = [0, 6, 11, 15, 18, 20];

/// HEARTBEAT of an onboard computer: we are not an autopilot, so `MAV_AUTOPILOT_INVALID`.
pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// A 6x6 covariance's upper triangle from its diagonal: unknown (NaN) everywhere else, as the
/// estimator gives marginal variances only. A NaN first entry tells PX4 the whole matrix is
/// unknown (MAVLink's convention), which happens exactly when the first variance is unknown.
pub fn upper_triangle_from_diagonal(diag: [f64; 6]) -> [f32; 21] {
    let mut out = [f32::NAN; 21];
    for (k, &i) in UPPER_TRIANGLE_DIAGONAL.iter().enumerate() {
        out[i] = diag[k] as f32;
    }
    out
}

/// Diagonal of `R diag(v) R^T`: variances of a vector after a rotation (exact when `v` holds
/// the variances of independent components). NaN in, NaN out.
fn rotate_variances(r: &Matrix3<f64>, v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::from_fn(|i, _| (0..3).map(|j| r[(i, j)] * r[(i, j)] * v[j]).sum())
}

/// ODOMETRY for PX4's EKF2 (external vision) from one estimate.
///
/// - `time_usec`: the estimate's time on our clock ([`super::clock::monotonic_ns`]) in us;
/// - `t_flu_imu`: the IMU's mounting on the vehicle (`T_flu_imu`);
/// - pose of the FRD body in `MAV_FRAME_LOCAL_FRD` (our world as NED: x north = world y, ...),
///   velocity and angular rates in `MAV_FRAME_BODY_FRD`;
/// - covariances: world position variances permuted to NED, rotation variances (body-axis,
///   small-angle, read as roll/pitch/yaw) and velocity variances rotated into FRD; NaN where
///   unknown; angular-rate variances unknown;
/// - `reset_counter` follows the estimator's resets (wrapping at 256), `quality` its tracking
///   health, except that 0 (not initialised / lost) is sent as MAVLink's -1 (failed).
pub fn odometry(out: &EstimatorOutput, t_flu_imu: &Isometry3<f64>, time_usec: u64) -> MavMessage {
    let t_w_imu = out.state.pose();
    let s = imu_state_to_ned(
        &t_w_imu,
        &out.state.velocity,
        &out.angular_velocity,
        t_flu_imu,
    );
    let q = s.attitude.quaternion();
    // Rotations of the variances: IMU -> FRD for rotation, world -> FRD for velocity.
    let r_frd_imu =
        r_flu_frd().inverse().matrix() * t_flu_imu.rotation.to_rotation_matrix().matrix();
    let r_frd_w = r_frd_imu * t_w_imu.rotation.inverse().to_rotation_matrix().matrix();
    // Variances permute with the axes (ENU -> NED); signs do not apply.
    let p_var = Vector3::new(out.position_var.y, out.position_var.x, out.position_var.z);
    let r_var = rotate_variances(&r_frd_imu, &out.rotation_var);
    let v_var = rotate_variances(&r_frd_w, &out.velocity_var);
    let quality = match out.quality {
        0 => -1,
        q => q.min(100) as i8,
    };
    MavMessage::ODOMETRY(ODOMETRY_DATA {
        time_usec,
        x: s.position.x as f32,
        y: s.position.y as f32,
        z: s.position.z as f32,
        q: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
        vx: s.velocity_body.x as f32,
        vy: s.velocity_body.y as f32,
        vz: s.velocity_body.z as f32,
        rollspeed: s.rates_body.x as f32,
        pitchspeed: s.rates_body.y as f32,
        yawspeed: s.rates_body.z as f32,
        pose_covariance: upper_triangle_from_diagonal([
            p_var.x, p_var.y, p_var.z, r_var.x, r_var.y, r_var.z,
        ]),
        velocity_covariance: upper_triangle_from_diagonal([
            v_var.x,
            v_var.y,
            v_var.z,
            f64::NAN,
            f64::NAN,
            f64::NAN,
        ]),
        frame_id: MavFrame::MAV_FRAME_LOCAL_FRD,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        reset_counter: (out.resets % 256) as u8,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO,
        quality,
    })
}

/// Our answer to a TIMESYNC request: `tc1` = our clock (ns), `ts1` echoed.
pub fn timesync_reply(request_ts1: i64, now_ns: i64, target: (u8, u8)) -> MavMessage {
    MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: now_ns,
        ts1: request_ts1,
        target_system: target.0,
        target_component: target.1,
    })
}

/// Our TIMESYNC request: `tc1 = 0`, `ts1` = our clock (ns). Target 0/0 = broadcast, as PX4 does.
pub fn timesync_request(now_ns: i64) -> MavMessage {
    MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: 0,
        ts1: now_ns,
        target_system: 0,
        target_component: 0,
    })
}

fn command_long(cmd: MavCmd, params: [f32; 7], target: (u8, u8), confirmation: u8) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: params[0],
        param2: params[1],
        param3: params[2],
        param4: params[3],
        param5: params[4],
        param6: params[5],
        param7: params[6],
        command: cmd,
        target_system: target.0,
        target_component: target.1,
        confirmation,
    })
}

/// `MAV_CMD_DO_SET_MODE` (176) to a PX4 mode: param1 base mode "custom mode enabled", param2
/// the custom main mode, param3 the sub mode (see [`super::autopilot`]). `confirmation` counts
/// retransmissions (0 first).
pub fn set_mode(mode: Px4Mode, target: (u8, u8), confirmation: u8) -> MavMessage {
    let base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32;
    command_long(
        MavCmd::MAV_CMD_DO_SET_MODE,
        [base, mode.main as f32, mode.sub as f32, 0.0, 0.0, 0.0, 0.0],
        target,
        confirmation,
    )
}

/// PARAM_REQUEST_READ of parameter `name` (by name: `param_index` -1).
pub fn param_request_read(name: &str, target: (u8, u8)) -> MavMessage {
    MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
        param_index: -1,
        target_system: target.0,
        target_component: target.1,
        param_id: name.into(),
    })
}

/// `MAV_CMD_COMPONENT_ARM_DISARM` (400): param1 1 = arm, 0 = disarm (never forced).
pub fn arm(arm: bool, target: (u8, u8), confirmation: u8) -> MavMessage {
    command_long(
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [if arm { 1.0 } else { 0.0 }, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        target,
        confirmation,
    )
}

/// `MAV_CMD_SET_MESSAGE_INTERVAL` (511): stream message `message_id` (param1) every
/// `interval_us` microseconds (param2; MAVLink's -1 = stop, 0 = the default rate); param7 = 0
/// sends it to the requester's link. `confirmation` counts retransmissions (0 first).
pub fn set_message_interval(
    message_id: u32,
    interval_us: f32,
    target: (u8, u8),
    confirmation: u8,
) -> MavMessage {
    command_long(
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        [message_id as f32, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
        target,
        confirmation,
    )
}

/// SET_POSITION_TARGET_LOCAL_NED, position + yaw (type_mask 2552) in `MAV_FRAME_LOCAL_NED`.
/// `position_ned` in m, `yaw_ned` in rad (0 = north, positive clockwise seen from above).
pub fn position_target(
    time_boot_ms: u32,
    position_ned: &Vector3<f64>,
    yaw_ned: f64,
    target: (u8, u8),
) -> MavMessage {
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        x: position_ned.x as f32,
        y: position_ned.y as f32,
        z: position_ned.z as f32,
        vx: 0.0,
        vy: 0.0,
        vz: 0.0,
        afx: 0.0,
        afy: 0.0,
        afz: 0.0,
        yaw: yaw_ned as f32,
        yaw_rate: 0.0,
        type_mask: PositionTargetTypemask::from_bits_truncate(TYPE_MASK_POSITION_YAW),
        target_system: target.0,
        target_component: target.1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
    })
}

/// The message's name, for logs and errors.
pub fn name(m: &MavMessage) -> &'static str {
    use mavlink::Message as _;
    m.message_name()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imu::{ImuBias, NavState};
    use crate::link::frames::enu_to_ned;
    use nalgebra::{Quaternion, UnitQuaternion};
    use std::f64::consts::FRAC_PI_2;

    fn euroc_mount() -> Isometry3<f64> {
        crate::calib::isometry_from_row_major(&crate::link::config::EUROC_T_FLU_IMU).unwrap()
    }

    fn output(
        t_w_flu: Isometry3<f64>,
        v: Vector3<f64>,
        omega_flu: Vector3<f64>,
    ) -> EstimatorOutput {
        let m = euroc_mount();
        let t_w_imu = t_w_flu * m;
        EstimatorOutput {
            t_ns: 5,
            state: NavState::from_pose(&t_w_imu, v),
            bias: ImuBias::default(),
            angular_velocity: m.rotation.inverse() * omega_flu,
            position_var: Vector3::new(0.01, 0.04, 0.09),
            rotation_var: Vector3::new(1e-4, 2e-4, 3e-4),
            velocity_var: Vector3::new(0.001, 0.002, 0.003),
            resets: 257,
            quality: 80,
            optimised: true,
        }
    }

    #[test]
    fn heartbeat_fields() {
        let MavMessage::HEARTBEAT(h) = heartbeat() else {
            panic!()
        };
        assert_eq!(h.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
        assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
        assert_eq!(h.system_status, MavState::MAV_STATE_ACTIVE);
        assert_eq!(h.mavlink_version, 3);
    }

    #[test]
    fn odometry_frames_and_fields() {
        // Level, facing north, 2 m up at world (5, 3), flying north at 1 m/s, yawing left.
        let t_w_flu = Isometry3::from_parts(
            Vector3::new(5.0, 3.0, 2.0).into(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2),
        );
        let o = output(
            t_w_flu,
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(0.0, 0.0, 0.2),
        );
        let MavMessage::ODOMETRY(m) = odometry(&o, &euroc_mount(), 1234) else {
            panic!()
        };
        assert_eq!(m.time_usec, 1234);
        assert_eq!(m.frame_id, MavFrame::MAV_FRAME_LOCAL_FRD);
        assert_eq!(m.child_frame_id, MavFrame::MAV_FRAME_BODY_FRD);
        assert_eq!(m.estimator_type, MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO);
        assert_eq!(m.reset_counter, 1);
        assert_eq!(m.quality, 80);
        assert!((m.x - 3.0).abs() < 1e-6 && (m.y - 5.0).abs() < 1e-6 && (m.z + 2.0).abs() < 1e-6);
        let q = Quaternion::new(m.q[0] as f64, m.q[1] as f64, m.q[2] as f64, m.q[3] as f64);
        assert!((q.norm() - 1.0).abs() < 1e-6);
        // Facing north, level: the identity in NED/FRD (up to sign).
        assert!(q.w.abs() > 1.0 - 1e-6, "{q:?}");
        assert!((m.vx - 1.0).abs() < 1e-6 && m.vy.abs() < 1e-6 && m.vz.abs() < 1e-6);
        assert!(m.rollspeed.abs() < 1e-6 && m.pitchspeed.abs() < 1e-6);
        assert!((m.yawspeed + 0.2).abs() < 1e-6);
        // Covariances: diagonal at the upper-triangle diagonal indices, NaN elsewhere.
        let pc = m.pose_covariance;
        assert!((pc[0] - 0.04).abs() < 1e-7 && (pc[6] - 0.01).abs() < 1e-7);
        assert!((pc[11] - 0.09).abs() < 1e-7);
        // IMU x (up) variance 1e-4 is the FRD z (yaw) variance; IMU z (forward) is roll.
        assert!((pc[15] - 3e-4).abs() < 1e-9 && (pc[18] - 2e-4).abs() < 1e-9);
        assert!((pc[20] - 1e-4).abs() < 1e-9);
        for (i, c) in pc.iter().enumerate() {
            assert_eq!(c.is_nan(), !UPPER_TRIANGLE_DIAGONAL.contains(&i), "{i}");
        }
        let vc = m.velocity_covariance;
        // World y (north) is body x here.
        assert!((vc[0] - 0.002).abs() < 1e-8 && (vc[6] - 0.001).abs() < 1e-8);
        assert!((vc[11] - 0.003).abs() < 1e-8 && vc[15].is_nan());
    }

    #[test]
    fn odometry_quaternions_are_unit_and_unknowns_are_nan() {
        for k in 0..40 {
            let a = k as f64 * 0.41;
            let r = UnitQuaternion::from_euler_angles(0.3 * a.sin(), 0.2 * a.cos(), 2.0 * a);
            let mut o = output(
                Isometry3::from_parts(Vector3::new(a, -a, 1.0).into(), r),
                Vector3::new(a.cos(), a.sin(), 0.1),
                Vector3::new(0.1, -0.2, 0.3),
            );
            o.position_var = Vector3::repeat(f64::NAN);
            o.quality = 0;
            let MavMessage::ODOMETRY(m) = odometry(&o, &euroc_mount(), 0) else {
                panic!()
            };
            let n = m.q.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
            assert!((n - 1.0).abs() < 1e-6, "{n}");
            assert!(m.pose_covariance[0].is_nan());
            assert_eq!(m.quality, -1);
            // The attitude maps the FLU forward axis onto the NED direction of ENU forward.
            let q = UnitQuaternion::from_quaternion(Quaternion::new(
                m.q[0] as f64,
                m.q[1] as f64,
                m.q[2] as f64,
                m.q[3] as f64,
            ));
            let fwd_ned = q * Vector3::x();
            let fwd_enu = r * Vector3::x();
            assert!((fwd_ned - enu_to_ned(&fwd_enu)).norm() < 1e-5);
        }
    }

    #[test]
    fn commands_and_setpoints() {
        let MavMessage::COMMAND_LONG(c) = set_mode(Px4Mode::OFFBOARD, (1, 1), 0) else {
            panic!()
        };
        assert_eq!(c.command as u32, 176);
        assert_eq!((c.param1, c.param2, c.param3), (1.0, 6.0, 0.0));
        assert_eq!((c.target_system, c.target_component), (1, 1));
        let MavMessage::COMMAND_LONG(c) = set_mode(Px4Mode::AUTO_LAND, (1, 1), 1) else {
            panic!()
        };
        assert_eq!((c.param2, c.param3, c.confirmation), (4.0, 6.0, 1));
        let MavMessage::PARAM_REQUEST_READ(p) = param_request_read("COM_OF_LOSS_T", (1, 1)) else {
            panic!()
        };
        assert_eq!(p.param_index, -1);
        assert_eq!(
            crate::link::autopilot::param_name(&p.param_id[..]),
            "COM_OF_LOSS_T"
        );
        let MavMessage::COMMAND_LONG(c) = arm(true, (1, 1), 2) else {
            panic!()
        };
        assert_eq!(c.command as u32, 400);
        assert_eq!((c.param1, c.param2, c.confirmation), (1.0, 0.0, 2));
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) =
            position_target(10, &Vector3::new(1.0, 2.0, -3.0), 0.5, (1, 1))
        else {
            panic!()
        };
        assert_eq!(s.type_mask.bits(), 2552);
        assert_eq!(s.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!((s.x, s.y, s.z, s.yaw), (1.0, 2.0, -3.0, 0.5));
        let MavMessage::COMMAND_LONG(c) = set_message_interval(105, 5000.0, (1, 1), 3) else {
            panic!()
        };
        assert_eq!(c.command as u32, 511);
        assert_eq!((c.param1, c.param2, c.param7), (105.0, 5000.0, 0.0));
        assert_eq!(
            (c.target_system, c.target_component, c.confirmation),
            (1, 1, 3)
        );
        let MavMessage::TIMESYNC(t) = timesync_reply(77, 99, (1, 1)) else {
            panic!()
        };
        assert_eq!((t.tc1, t.ts1), (99, 77));
        let MavMessage::TIMESYNC(t) = timesync_request(42) else {
            panic!()
        };
        assert_eq!((t.tc1, t.ts1), (0, 42));
    }
}
