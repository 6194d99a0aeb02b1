//! The tightly coupled sliding-window estimator.
//!
//! Each camera frame enters the window as a 15-dof state `[R_w_b, p, v, b_g, b_a]` (world
//! z-up, body = IMU frame) joined to the previous frame by an IMU factor. Landmarks live in
//! inverse depth anchored in the cam0 frame of their first observation in the window; every
//! other observation (cam0 or cam1, any frame) is a reprojection factor with a robust loss
//! (Cauchy for stereo once the window is full, Huber before that and for mono). One
//! Levenberg-Marquardt step linearises everything, eliminates the landmarks by Schur complement
//! (their blocks are 1x1), solves the reduced `15 n` system with faer's dense Cholesky and
//! back-substitutes the depths.
//!
//! Marginalisation keeps the window at `window_size` frames, VINS-style: if the second-newest
//! frame is a keyframe (parallax, few common landmarks, or time), the oldest frame and the
//! landmarks anchored in it are marginalised into the prior (then those landmarks still
//! tracked are re-anchored in their next observing frame); otherwise the second-newest frame's
//! visual terms are dropped and its IMU factor merged into the next (re-integrated from the
//! raw samples), and the frame is eliminated from the prior if the prior holds it.
//!
//! Optionally (off by default) the camera-IMU time offset and cam0's extrinsics are estimated
//! too: global states after the frames' blocks (`online_calib`), kept by the prior.
//!
//! `first_estimate_jacobians` (off by default) fixes a frame's linearisation point once it enters
//! a marginalisation prior, as Basalt does: its IMU and visual factors then take their Jacobians
//! at that point (the prior's `x0`) and their residuals at the current state, so no factor
//! claims information along directions (yaw, position) the prior's linearisation holds
//! unobservable. On the simulated flights it left stereo accuracy as it was, made most monocular
//! runs worse and cost estimator time (BENCHMARKS.md, first-estimate Jacobians), hence off.
//!
//! One file per job: `state` (a frame), `landmarks` (the landmark store), `init`
//! (initialisation), `assemble` (linearisation into the system), `global_rows` (the online
//! calibration's rows of it), `solve` (LM, Schur, covariance), `robust` (loss and outliers),
//! `health` (failure checks, resets), `marginalise` (keyframes, marginalisation) and
//! `calibration` (the window's side of online calibration); this file holds the window itself
//! and the per-frame sequence of those steps.

mod assemble;
mod calibration;
#[cfg(test)]
mod fixture;
mod global_rows;
mod health;
mod init;
mod landmarks;
mod marginalise;
mod refit;
mod robust;
mod solve;
mod state;

pub use health::ResetReason;
use health::{GoodState, InlierBaseline, NoiseBaseline};

use std::collections::HashMap;
use std::time::Instant;

use nalgebra::{Isometry3, Vector3};

use crate::estimator::online_calib::{CalibLayout, CalibState};
use crate::estimator::output::EstimatorOutput;
use crate::estimator::params::EstimatorParams;
use crate::estimator::prior::Prior;
use crate::imu::{ImuError, NavState, Preintegration, PreintegrationParams};
use crate::measurement::FrameFeatures;
use crate::types::{ImuSample, TimestampNs};

use assemble::Scratch;
/// Median track speed below which a frame is at rest, px/s: the tracking noise of still
/// images is a few px/s at 20 Hz; 0.1 m/s at 5 m is about 9 px/s.
const ZUPT_MAX_FLOW_PX_S: f64 = 5.0;
/// The zero-velocity factor's standard deviation per axis, m/s: a vehicle on the ground with
/// its motors idling moves by millimetres per second (EuRoC's ground truth before take-off).
pub(super) const ZUPT_SIGMA_V: f64 = 0.01;
use calibration::{EXT_MIN_ROTATION_DEG, TD_MIN_FLOW_PX_S, median_flow_px_s};
use init::Init;
use landmarks::{Landmark, Obs};
use marginalise::sample_buffer;
use state::{Frame, frame_rotation, information};

/// What can stop the estimator (everything else is a logged skip or a reset).
#[derive(Debug, thiserror::Error)]
pub enum EstimatorError {
    #[error("frame at {t_ns} ns is not after the previous frame ({prev_ns} ns)")]
    FrameOrder {
        t_ns: TimestampNs,
        prev_ns: TimestampNs,
    },
    #[error("IMU preintegration between frames failed: {0}")]
    Imu(#[from] ImuError),
}

/// Camera rig as the estimator sees it: extrinsics and the focal length that scales residuals.
#[derive(Debug, Clone, Copy)]
pub struct Rig {
    pub t_b_c0: Isometry3<f64>,
    /// `None` for a monocular rig.
    pub t_b_c1: Option<Isometry3<f64>>,
    /// Mean focal length of cam0, px (residuals are whitened with `focal / pixel_sigma`).
    pub focal_px: f64,
}

impl Rig {
    /// From the calibration: cam1 only for a stereo rig; residuals scaled by cam0's mean focal.
    pub fn from_calibration(
        cam0: &crate::calib::CameraCalibration,
        cam1: Option<&crate::calib::CameraCalibration>,
    ) -> Self {
        Rig {
            t_b_c0: cam0.t_b_s,
            t_b_c1: cam1.map(|c| c.t_b_s),
            focal_px: 0.5 * (cam0.intrinsics.fx + cam0.intrinsics.fy),
        }
    }

    /// `T_b_c` of camera `cam` (0 or 1; cam0 stands in on a monocular rig).
    pub fn t_b_c(&self, cam: u8) -> Isometry3<f64> {
        match (cam, self.t_b_c1) {
            (1, Some(t)) => t,
            _ => self.t_b_c0,
        }
    }
}

/// Per-frame timings, ms, and what the solve saw.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrameTiming {
    pub solve_ms: f64,
    pub marginalise_ms: f64,
    pub iterations: usize,
    /// The window's reprojection noise after the solve, px: the median norm of the kept
    /// observations' residuals over 1.1774 (a 2-d Gaussian's median radius in sigmas). NaN
    /// before the first solve.
    pub residual_sigma_px: f64,
}

/// The estimator. Feed it IMU samples and front-end frames in time order.
pub struct SlidingWindow {
    params: EstimatorParams,
    rig: Rig,
    imu_params: PreintegrationParams,
    imu: Vec<ImuSample>,
    frames: Vec<Frame>,
    landmarks: Vec<Landmark>,
    index: HashMap<u64, usize>,
    prior: Option<Prior>,
    next_seq: u64,
    resets: u32,
    last_reset: Option<ResetReason>,
    reset_requested: bool,
    lost_count: usize,
    observed_in_newest: usize,
    /// The last estimate before a reset, for when no good state can be resumed: the next
    /// initialisation continues its position and yaw so the world frame the outputs live in
    /// does not jump; PX4 is told through `resets` all the same.
    resume: Option<NavState>,
    /// The newest state that passed every check of `health` (what a reset resumes from,
    /// propagated by the IMU), and the consecutive frames that failed one.
    good: Option<GoodState>,
    suspect_count: usize,
    /// The visual noise level the visual chi-square is judged against (`health`).
    noise_baseline: NoiseBaseline,
    inlier_baseline: InlierBaseline,
    /// Frames solved with visual residuals since the last (re)initialisation: the visual
    /// checks wait for `VISUAL_SETTLE_FRAMES` of them (`health`).
    visual_frames: usize,
    /// Started at rest and no motion seen since: new frames that show no image motion get a
    /// zero-velocity factor ([`ZUPT_MAX_FLOW_PX_S`]).
    resting: bool,
    /// The newest frame's observations of estimated landmarks the last outlier pass kept, and
    /// all of them.
    newest_inliers: (usize, usize),
    /// The same share once the newest frame's residuals are explained by one time shift along
    /// their image motion, and that shift, s (see `health::time_shift_explained`).
    newest_shifted: (usize, f64),
    /// The newest frame's observations within the gate of the pose they best agree on
    /// (`refit`), NaN-free count.
    newest_refit: usize,
    first_frame_ns: Option<TimestampNs>,
    initialised_at_ns: Option<TimestampNs>,
    timing: FrameTiming,
    newest_cov: [f64; 9],
    scratch: Scratch,
    /// Monocular moving start: the frames offered before initialisation (the last
    /// [`ALIGN_BUFFER_S`]), and when the first of them came, for the fallback.
    align_buffer: Vec<FrameFeatures>,
    align_since_ns: Option<TimestampNs>,
    /// Buffers of departed preintegrations and landmarks, reused so that a warmed-up window
    /// does not allocate for them.
    spare_samples: Vec<Vec<ImuSample>>,
    spare_obs: Vec<Vec<Obs>>,
    /// The most samples one preintegration has held: every recycled buffer is given room for
    /// it, so that a buffer of a short factor does not grow again when a merge reuses it.
    max_samples: usize,
    /// Online calibration: which global states, their estimate (`rig` follows its extrinsics),
    /// the configured values (prior centre, reset value) and cam1's calibrated mounting on cam0.
    layout: CalibLayout,
    calib: CalibState,
    calib_cfg: CalibState,
    t_c0_c1: Option<Isometry3<f64>>,
    /// The shift of the frame being processed (see [`Frame::td_ns`]).
    shift_ns: i64,
    /// The time offset is held for this frame (the image moves too slowly to tell it).
    td_hold: bool,
    /// The extrinsics are held for this frame (the window has not rotated enough).
    ext_hold: bool,
}

impl SlidingWindow {
    pub fn new(params: EstimatorParams, rig: Rig, imu_params: PreintegrationParams) -> Self {
        let mut rig = rig;
        if params.mono {
            rig.t_b_c1 = None;
        }
        let calib_cfg = CalibState {
            td: params.time_offset_s,
            t_b_c0: rig.t_b_c0,
        };
        SlidingWindow {
            params,
            rig,
            imu_params,
            imu: Vec::with_capacity(4096),
            frames: Vec::with_capacity(params.window_size + 2),
            landmarks: Vec::with_capacity(1024),
            index: HashMap::with_capacity(1024),
            prior: None,
            next_seq: 0,
            resets: 0,
            last_reset: None,
            reset_requested: false,
            lost_count: 0,
            observed_in_newest: 0,
            resume: None,
            good: None,
            suspect_count: 0,
            noise_baseline: NoiseBaseline::default(),
            inlier_baseline: InlierBaseline::default(),
            visual_frames: 0,
            resting: false,
            newest_inliers: (0, 0),
            newest_shifted: (0, f64::NAN),
            newest_refit: 0,
            first_frame_ns: None,
            initialised_at_ns: None,
            timing: FrameTiming {
                residual_sigma_px: f64::NAN,
                ..FrameTiming::default()
            },
            newest_cov: [f64::NAN; 9],
            scratch: Scratch::default(),
            align_buffer: Vec::new(),
            align_since_ns: None,
            spare_samples: Vec::new(),
            max_samples: 0,
            spare_obs: Vec::new(),
            layout: CalibLayout::from_params(&params),
            calib: calib_cfg,
            calib_cfg,
            t_c0_c1: rig.t_b_c1.map(|t1| rig.t_b_c0.inverse() * t1),
            shift_ns: 0,
            td_hold: false,
            ext_hold: false,
        }
    }

    pub fn params(&self) -> &EstimatorParams {
        &self.params
    }

    /// Resets so far.
    pub fn resets(&self) -> u32 {
        self.resets
    }

    pub fn last_reset(&self) -> Option<ResetReason> {
        self.last_reset
    }

    pub fn is_initialised(&self) -> bool {
        !self.frames.is_empty()
    }

    /// Seconds from the first frame offered to the first initialisation.
    pub fn initialised_after_s(&self) -> Option<f64> {
        Some((self.initialised_at_ns? - self.first_frame_ns?) as f64 * 1e-9)
    }

    pub fn timing(&self) -> FrameTiming {
        self.timing
    }

    /// Landmarks currently estimated (triangulated).
    pub fn landmark_count(&self) -> usize {
        self.landmarks.iter().filter(|l| l.ready()).count()
    }

    /// Asks for a reset at the next frame (the service's SIGUSR1 hook; counted like any other):
    /// the window restarts from the newest state that passed the checks, propagated by the IMU,
    /// so a reset in flight keeps its velocity.
    pub fn request_reset(&mut self) {
        self.reset_requested = true;
    }

    /// Buffers one IMU sample. Non-finite or out-of-order samples are skipped with a warning:
    /// a flight computer must go on.
    pub fn push_imu(&mut self, s: &ImuSample) {
        if !(s.gyro.iter().chain(s.accel.iter()).all(|x| x.is_finite())) {
            tracing::warn!(
                "estimator: skipping a non-finite IMU sample at {} ns",
                s.t_ns
            );
            return;
        }
        if let Some(last) = self.imu.last()
            && s.t_ns <= last.t_ns
        {
            tracing::warn!(
                "estimator: skipping an IMU sample at {} ns (not after {} ns)",
                s.t_ns,
                last.t_ns
            );
            return;
        }
        self.imu.push(*s);
    }

    /// Whether the IMU buffer reaches the frame stamped `t_ns` (a frame can only be processed
    /// once it does; with a time offset, its time on the IMU clock, `t_ns + td`).
    pub fn imu_covers(&self, t_ns: TimestampNs) -> bool {
        self.imu_reaches(self.frame_time(t_ns).unwrap_or(t_ns))
    }

    /// Whether the IMU buffer reaches `t_ns` (IMU clock).
    fn imu_reaches(&self, t_ns: TimestampNs) -> bool {
        self.imu.last().is_some_and(|s| s.t_ns >= t_ns)
    }

    /// Processes one frame of the front end. Returns the newest state once initialised.
    /// The IMU must already cover the frame's time (see [`SlidingWindow::imu_covers`]).
    pub fn push_frame(
        &mut self,
        ff: &FrameFeatures,
    ) -> Result<Option<EstimatorOutput>, EstimatorError> {
        // With a time offset the frame lives at its IMU-clock time from here on.
        let shifted;
        let ff = match self.frame_time(ff.t_ns) {
            Some(t) => {
                self.shift_ns = t - ff.t_ns;
                shifted = FrameFeatures {
                    t_ns: t,
                    ..ff.clone()
                };
                &shifted
            }
            None => ff,
        };
        if let Some(last) = self.frames.last()
            && ff.t_ns <= last.t_ns
        {
            return Err(EstimatorError::FrameOrder {
                t_ns: ff.t_ns,
                prev_ns: last.t_ns,
            });
        }
        self.first_frame_ns.get_or_insert(ff.t_ns);
        self.observed_in_newest = ff.obs.iter().filter(|o| o.cam == 0).count();
        // Only where it is read: while estimating the time offset, and at rest.
        let flow = if self.layout.time_offset || self.resting {
            median_flow_px_s(ff, self.rig.focal_px, &mut self.scratch.flows)
        } else {
            f64::INFINITY
        };
        if self.layout.time_offset {
            self.td_hold = flow < TD_MIN_FLOW_PX_S;
        }
        if self.reset_requested {
            self.reset_requested = false;
            self.reset(ResetReason::Requested);
        }
        if self.frames.is_empty() {
            match self.initialise(ff) {
                Init::Waiting => return Ok(None),
                Init::Single => {
                    self.add_observations(ff);
                    self.triangulate_new();
                }
                Init::Window => {}
            }
            return Ok(Some(self.output()));
        }
        let prev = self.frames.last().expect("non-empty window");
        let pre = Preintegration::with_buffer(
            sample_buffer(&mut self.spare_samples, &mut self.max_samples, 0),
            &self.imu,
            prev.t_ns,
            ff.t_ns,
            prev.bias,
            self.imu_params,
        )?;
        let state = pre.predict(&prev.state, &prev.bias);
        let frame = Frame {
            seq: self.next_seq,
            t_ns: ff.t_ns,
            state,
            bias: prev.bias,
            info: information(&pre),
            preint: Some(pre),
            td_ns: self.shift_ns,
            fej: None,
            still: false,
        };
        // Only from a start at rest up to the first motion: a hovering vehicle's image can be as
        // still, and a wrong zero velocity in flight is what the window must never be told.
        self.resting &= flow < ZUPT_MAX_FLOW_PX_S
            && self.observed_in_newest >= self.params.min_tracked_landmarks;
        let frame = Frame {
            still: self.resting,
            ..frame
        };
        self.next_seq += 1;
        self.frames.push(frame);
        self.add_observations(ff);
        self.triangulate_new();
        if self.layout.extrinsics {
            let (a, b) = (
                &self.frames[0].state.rotation,
                &frame_rotation(&self.frames),
            );
            self.ext_hold = a.angle_to(b).to_degrees() < EXT_MIN_ROTATION_DEG;
        }

        let start = Instant::now();
        self.timing.iterations = self.optimise();
        self.remove_outliers();
        if self.params.covariance {
            self.newest_covariance();
        }
        self.timing.solve_ms = start.elapsed().as_secs_f64() * 1e3;
        if self.layout.dim() > 0 {
            let (deg, m) = self.calib.extrinsic_change(&self.calib_cfg);
            tracing::debug!(
                "estimator: calibration at {} ns: td {:.3} ms{}, extrinsics moved {deg:.3} deg, \
                 {:.2} mm{}",
                ff.t_ns,
                self.calib.td * 1e3,
                if self.td_hold { " (held)" } else { "" },
                m * 1e3,
                if self.ext_hold { " (held)" } else { "" },
            );
        }

        if let Some(reason) = self.failure() {
            tracing::warn!("estimator: reset ({reason:?}) at {} ns", ff.t_ns);
            self.reset(reason);
            return Ok(None);
        }
        let out = self.output();
        let start = Instant::now();
        if self.frames.len() > self.params.window_size {
            if self.second_newest_is_keyframe() {
                self.marginalise_oldest();
            } else {
                self.drop_second_newest()?;
            }
        }
        self.trim_imu();
        self.timing.marginalise_ms = start.elapsed().as_secs_f64() * 1e3;
        Ok(Some(out))
    }

    /// The newest frame's estimate.
    fn output(&self) -> EstimatorOutput {
        let f = self.frames.last().expect("initialised");
        let gyro = self
            .imu
            .iter()
            .rev()
            .find(|s| s.t_ns <= f.t_ns)
            .map_or(Vector3::zeros(), |s| s.gyro);
        let tracked = self.tracked_in_newest();
        let c = &self.newest_cov;
        EstimatorOutput {
            t_ns: f.t_ns,
            state: f.state,
            bias: f.bias,
            angular_velocity: gyro - f.bias.gyro,
            rotation_var: Vector3::new(c[0], c[1], c[2]),
            position_var: Vector3::new(c[3], c[4], c[5]),
            velocity_var: Vector3::new(c[6], c[7], c[8]),
            resets: self.resets,
            // Halved while a consistency check fails (a streak towards a reset).
            quality: (((tracked * 100) / 60).min(100) >> usize::from(self.suspect())) as u8,
            optimised: true,
        }
    }

    fn tracked_in_newest(&self) -> usize {
        let Some(f) = self.frames.last() else {
            return 0;
        };
        self.landmarks
            .iter()
            .filter(|l| l.ready() && (l.anchor == f.seq || l.obs.iter().any(|o| o.frame == f.seq)))
            .count()
    }

    fn slot(&self, seq: u64) -> Option<usize> {
        self.frames.binary_search_by_key(&seq, |f| f.seq).ok()
    }
}
