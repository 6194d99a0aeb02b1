//! The estimator seam of the pipeline.
//!
//! [`Odometry`] is what the estimator thread drives: IMU samples and front-end frames in time
//! order (a frame comes after every IMU sample up to its timestamp), estimates back in
//! [`EstimatorOutput`] (world z-up, body = IMU frame). The sliding-window VIO will implement
//! it ([`super::VioOdometry`]); [`GroundTruthOdometry`] replays ground truth instead.

use super::error::ServiceError;
use crate::dataset::{EurocSequence, GroundTruthState};
use crate::estimator::EstimatorOutput;
use crate::frontend::FrameFeatures;
use crate::imu::{ImuBias, NavState};
use crate::types::{ImuSample, TimestampNs};
use nalgebra::{Isometry3, Translation3, Vector3};

/// An estimator as the pipeline sees it. Called from one thread; must not block for long (it
/// holds up its own queue, never ingest).
pub trait Odometry: Send {
    /// One IMU sample (body frame). Return an IMU-rate (propagated) estimate, if any.
    fn imu(&mut self, s: &ImuSample) -> Option<EstimatorOutput>;
    /// One front-end frame, after all IMU up to `f.t_ns`. Return the frame's estimate, if any.
    fn frame(&mut self, f: &FrameFeatures) -> Option<EstimatorOutput>;
    /// What this is, for logs and the status line.
    fn name(&self) -> &'static str;
    /// Why running with this estimator deserves a warning at start (None: a normal start).
    fn start_warning(&self) -> Option<&'static str> {
        None
    }
    /// Asks for a re-initialisation (the next estimates count one more reset). Default: none.
    fn request_reset(&mut self) {}
    /// The IMU stream broke from `last_ns` to `next_ns` (`super::imu_guard`): what was measured
    /// across it cannot be integrated. Default: a reset.
    fn imu_gap(&mut self, last_ns: TimestampNs, next_ns: TimestampNs) {
        let _ = (last_ns, next_ns);
        self.request_reset();
    }
}

/// [`GroundTruthOdometry`] over the sequence's ground truth (an error naming the folder when it
/// has none): `[service] odometry = "ground-truth"`.
pub fn ground_truth_odometry(seq: &EurocSequence) -> Result<Box<dyn Odometry>, ServiceError> {
    let gt = seq
        .groundtruth
        .clone()
        .ok_or_else(|| ServiceError::NoGroundTruth(seq.root.clone()))?;
    let o = GroundTruthOdometry::new(gt)
        .ok_or_else(|| ServiceError::NoGroundTruth(seq.root.clone()))?;
    Ok(Box::new(o))
}

/// Replays a sequence's ground truth (`state_groundtruth_estimate0`) as if it were the
/// estimator: at each IMU sample and each frame it returns the ground-truth state interpolated
/// to that time, with the gyro minus the ground-truth bias as the body rate.
///
/// This is NOT visual-inertial odometry: it is what a motion-capture system feeding PX4 would
/// do, and what lets the link, the follow mode and PX4's side be tested end to end before the
/// sliding-window estimator exists. Variances are a motion-capture system's ([`MOCAP_VAR`]:
/// ODOMETRY is sent only with a known covariance); quality 100.
/// The variances [`GroundTruthOdometry`] reports: position (m^2), rotation (rad^2) and
/// velocity (m^2/s^2), a motion-capture system's 1 mm, 0.06 degree and 1 cm/s.
pub const MOCAP_VAR: [f64; 3] = [1e-6, 1e-6, 1e-4];

pub struct GroundTruthOdometry {
    gt: Vec<GroundTruthState>,
    last_gyro: Option<Vector3<f64>>,
    resets: u32,
}

impl GroundTruthOdometry {
    /// From ground-truth rows sorted by time (at least two).
    pub fn new(gt: Vec<GroundTruthState>) -> Option<Self> {
        (gt.len() >= 2).then_some(GroundTruthOdometry {
            gt,
            last_gyro: None,
            resets: 0,
        })
    }

    /// The state interpolated to `t` (slerp, linear position and velocity); `None` outside the
    /// recorded span.
    pub fn state_at(&self, t: TimestampNs) -> Option<(Isometry3<f64>, Vector3<f64>, ImuBias)> {
        let k = self.gt.partition_point(|s| s.t_ns < t);
        let b = self.gt.get(k)?;
        let a = if b.t_ns == t {
            b
        } else {
            self.gt.get(k.checked_sub(1)?)?
        };
        let f = if b.t_ns > a.t_ns {
            (t - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64
        } else {
            0.0
        };
        let lerp = |x: Vector3<f64>, y: Vector3<f64>| x + (y - x) * f;
        let p = lerp(a.pose.translation.vector, b.pose.translation.vector);
        let q = a.pose.rotation.slerp(&b.pose.rotation, f);
        let v = match (a.velocity, b.velocity) {
            (Some(va), Some(vb)) => lerp(va, vb),
            // Without recorded velocity: the finite difference of the bracketing poses.
            _ => {
                let dt = (b.t_ns - a.t_ns) as f64 * 1e-9;
                if dt > 0.0 {
                    (b.pose.translation.vector - a.pose.translation.vector) / dt
                } else {
                    Vector3::zeros()
                }
            }
        };
        let z = Vector3::zeros();
        let bias = ImuBias::new(
            lerp(a.gyro_bias.unwrap_or(z), b.gyro_bias.unwrap_or(z)),
            lerp(a.accel_bias.unwrap_or(z), b.accel_bias.unwrap_or(z)),
        );
        Some((Isometry3::from_parts(Translation3::from(p), q), v, bias))
    }

    fn output(&self, t: TimestampNs, optimised: bool) -> Option<EstimatorOutput> {
        let (pose, v, bias) = self.state_at(t)?;
        let [p_var, r_var, v_var] = MOCAP_VAR.map(Vector3::repeat);
        Some(EstimatorOutput {
            t_ns: t,
            state: NavState::from_pose(&pose, v),
            bias,
            angular_velocity: self.last_gyro.map_or(Vector3::zeros(), |g| g - bias.gyro),
            position_var: p_var,
            rotation_var: r_var,
            velocity_var: v_var,
            resets: self.resets,
            quality: 100,
            optimised,
        })
    }
}

impl Odometry for GroundTruthOdometry {
    fn imu(&mut self, s: &ImuSample) -> Option<EstimatorOutput> {
        self.last_gyro = Some(s.gyro);
        self.output(s.t_ns, false)
    }

    fn frame(&mut self, f: &FrameFeatures) -> Option<EstimatorOutput> {
        self.output(f.t_ns, true)
    }

    fn name(&self) -> &'static str {
        "ground-truth replay (not VIO)"
    }

    fn start_warning(&self) -> Option<&'static str> {
        Some(
            "the recording's ground truth is sent as the estimate: this is not visual-inertial odometry",
        )
    }

    fn request_reset(&mut self) {
        self.resets += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn interpolates_and_reports_the_gyro_minus_bias() {
        let gt = (0..3)
            .map(|k| GroundTruthState {
                t_ns: k * 1_000_000_000,
                pose: Isometry3::from_parts(
                    Vector3::new(k as f64, 0.0, 1.0).into(),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.2 * k as f64),
                ),
                velocity: Some(Vector3::new(1.0, 0.0, 0.0)),
                gyro_bias: Some(Vector3::new(0.0, 0.0, 0.01)),
                accel_bias: None,
            })
            .collect();
        let mut o = GroundTruthOdometry::new(gt).unwrap();
        let e = o
            .imu(&ImuSample {
                t_ns: 1_500_000_000,
                gyro: Vector3::new(0.0, 0.0, 0.21),
                accel: Vector3::zeros(),
            })
            .unwrap();
        assert!((e.state.position - Vector3::new(1.5, 0.0, 1.0)).norm() < 1e-12);
        assert!((e.state.rotation.angle() - 0.3).abs() < 1e-12);
        assert!((e.angular_velocity.z - 0.2).abs() < 1e-12);
        assert!(!e.optimised && e.position_var.x == MOCAP_VAR[0] && e.quality == 100);
        let f = FrameFeatures {
            t_ns: 2_000_000_000,
            ..Default::default()
        };
        assert!(o.frame(&f).unwrap().optimised);
        assert!(
            o.frame(&FrameFeatures {
                t_ns: 3_000_000_000,
                ..Default::default()
            })
            .is_none()
        );
        o.request_reset();
        assert_eq!(o.frame(&f).unwrap().resets, 1);
    }
}
