//! The sliding-window VIO behind the pipeline's estimator seam.
//!
//! The pipeline's front-end thread already tracked the features; this holds the estimator and
//! the IMU-rate propagator. A frame whose closing IMU sample has not arrived yet waits here
//! (the estimator never extrapolates), and comes out with the sample that covers it.

use nalgebra::Vector3;

use crate::dataset::EurocSequence;
use crate::estimator::{EstimatorOutput, EstimatorParams, Rig, SlidingWindow};
use crate::frontend::FrameFeatures;
use crate::imu::{ImuPropagator, PreintegrationParams};
use crate::types::ImuSample;

use super::Odometry;
use super::pipeline::ServiceError;

pub struct VioOdometry {
    estimator: SlidingWindow,
    pending: Option<FrameFeatures>,
    propagator: Option<ImuPropagator>,
    gravity: Vector3<f64>,
    last: Option<EstimatorOutput>,
}

impl VioOdometry {
    pub fn new(params: EstimatorParams, rig: Rig, imu: PreintegrationParams) -> Self {
        VioOdometry {
            estimator: SlidingWindow::new(params, rig, imu),
            pending: None,
            propagator: None,
            gravity: imu.gravity,
            last: None,
        }
    }

    /// From the sequence's calibration (cam1 only when stereo is on).
    pub fn from_sequence(
        seq: &EurocSequence,
        params: EstimatorParams,
        stereo: bool,
    ) -> Result<Self, ServiceError> {
        let cam0 = seq
            .cam0
            .as_ref()
            .ok_or_else(|| ServiceError::MissingStream(seq.root.clone(), "cam0"))?;
        let imu = seq
            .imu
            .as_ref()
            .ok_or_else(|| ServiceError::MissingStream(seq.root.clone(), "imu0"))?;
        let calib = imu.calib.clone().unwrap_or_else(|| {
            tracing::warn!("no imu0/sensor.yaml; using EuRoC's ADIS16448 noise figures");
            crate::calib::ImuCalibration::euroc_default()
        });
        let cam1 = seq.cam1.as_ref().filter(|_| stereo && !params.mono);
        let rig = Rig {
            t_b_c0: cam0.calib.t_b_s,
            t_b_c1: cam1.map(|c| c.calib.t_b_s),
            focal_px: 0.5 * (cam0.calib.intrinsics.fx + cam0.calib.intrinsics.fy),
        };
        Ok(Self::new(
            params,
            rig,
            PreintegrationParams::from_calibration(&calib),
        ))
    }

    fn optimise(&mut self, f: &FrameFeatures) -> Option<EstimatorOutput> {
        match self.estimator.push_frame(f) {
            Ok(Some(o)) => {
                match &mut self.propagator {
                    Some(p) => {
                        let _ = p.reset(o.t_ns, o.state, o.bias);
                    }
                    None => {
                        self.propagator =
                            ImuPropagator::new(o.t_ns, o.state, o.bias, self.gravity).ok();
                    }
                }
                self.last = Some(o);
                Some(o)
            }
            Ok(None) => None,
            Err(e) => {
                tracing::warn!("estimator: frame at {} ns skipped: {e}", f.t_ns);
                None
            }
        }
    }
}

impl Odometry for VioOdometry {
    fn imu(&mut self, s: &ImuSample) -> Option<EstimatorOutput> {
        self.estimator.push_imu(s);
        if self
            .pending
            .as_ref()
            .is_some_and(|f| self.estimator.imu_covers(f.t_ns))
        {
            let f = self.pending.take().expect("checked");
            if let Some(o) = self.optimise(&f) {
                return Some(o);
            }
        }
        let last = self.last?;
        let p = self.propagator.as_mut()?.push(s).ok().flatten()?;
        Some(EstimatorOutput {
            t_ns: p.t_ns,
            state: p.state,
            angular_velocity: p.angular_velocity,
            resets: self.estimator.resets(),
            optimised: false,
            ..last
        })
    }

    fn frame(&mut self, f: &FrameFeatures) -> Option<EstimatorOutput> {
        if self.estimator.imu_covers(f.t_ns) {
            self.optimise(f)
        } else {
            if self.pending.is_some() {
                tracing::debug!("estimator: a frame waiting for IMU was replaced by a newer one");
            }
            self.pending = Some(f.clone());
            None
        }
    }

    fn name(&self) -> &'static str {
        "sliding-window VIO"
    }

    fn request_reset(&mut self) {
        self.estimator.request_reset();
    }
}
