//! The sliding-window VIO behind the pipeline's estimator seam: [`VioCore`] (estimator, frames
//! waiting for their closing IMU sample, IMU-rate propagation); the pipeline's front-end thread
//! already tracked the features.

use crate::dataset::EurocSequence;
use crate::estimator::{EstimatorOutput, EstimatorParams, Rig};
use crate::frontend::FrameFeatures;
use crate::types::{ImuSample, TimestampNs};
use crate::vio::{VioCore, imu_params};

use super::Odometry;
use super::error::ServiceError;
use crate::config::Config;

/// The sliding-window VIO with `[estimator]` (the default, `[service] odometry = "vio"`).
pub fn vio_odometry(
    cfg: &Config,
) -> impl FnOnce(&EurocSequence) -> Result<Box<dyn Odometry>, ServiceError> + use<> {
    let params = cfg.estimator;
    let stereo = cfg.frontend.stereo;
    move |seq| {
        // The IMU noise model comes from the folder even when the IMU is PX4's.
        Ok(Box::new(VioOdometry::from_sequence(seq, params, stereo)?) as Box<dyn Odometry>)
    }
}

pub struct VioOdometry {
    core: VioCore,
    /// After an IMU break: frames before this time (no IMU to link them) are dropped, ns.
    resume_ns: TimestampNs,
}

impl VioOdometry {
    /// From the sequence's calibration (cam1 only when stereo is on) and IMU noise model
    /// (`imu0/sensor.yaml`, which may come without `imu0/data.csv` when the IMU is PX4's).
    pub fn from_sequence(
        seq: &EurocSequence,
        params: EstimatorParams,
        stereo: bool,
    ) -> Result<Self, ServiceError> {
        let cam0 = seq
            .cam0
            .as_ref()
            .ok_or_else(|| ServiceError::MissingStream(seq.root.clone(), "cam0"))?;
        let cam1 = seq
            .cam1
            .as_ref()
            .filter(|_| stereo && !params.mono)
            .map(|c| &c.calib);
        let rig = Rig::from_calibration(&cam0.calib, cam1);
        Ok(VioOdometry {
            core: VioCore::new(params, rig, imu_params(seq)),
            resume_ns: TimestampNs::MIN,
        })
    }
}

/// A flight computer goes on: estimator errors are logged and the frame skipped.
fn logged<T>(r: Result<Option<T>, crate::estimator::EstimatorError>) -> Option<T> {
    r.unwrap_or_else(|e| {
        tracing::warn!("estimator: frame skipped: {e}");
        None
    })
}

impl Odometry for VioOdometry {
    fn imu(&mut self, s: &ImuSample) -> Option<EstimatorOutput> {
        match self.core.push_imu(s) {
            // A waiting frame's estimate takes this sample's slot.
            Ok((Some(frame), _)) => Some(frame),
            Ok((None, propagated)) => propagated,
            Err(e) => logged::<EstimatorOutput>(Err(e)),
        }
    }

    fn frame(&mut self, f: &FrameFeatures) -> Option<EstimatorOutput> {
        if f.t_ns < self.resume_ns {
            tracing::debug!("vio: frame at {} ns inside an IMU break dropped", f.t_ns);
            return None;
        }
        logged(self.core.push_frame(f))
    }

    fn name(&self) -> &'static str {
        "sliding-window VIO"
    }

    fn request_reset(&mut self) {
        self.core.estimator_mut().request_reset();
    }

    /// The frames waiting for IMU inside the break, and any still to come from it, are dropped;
    /// the window resets at the first frame after it, so no factor spans the break.
    fn imu_gap(&mut self, _last_ns: TimestampNs, next_ns: TimestampNs) {
        let dropped = self.core.drop_pending_before(next_ns);
        if dropped > 0 {
            tracing::debug!("vio: {dropped} frames waiting inside an IMU break dropped");
        }
        self.resume_ns = next_ns;
        self.core.estimator_mut().request_reset();
    }
}
