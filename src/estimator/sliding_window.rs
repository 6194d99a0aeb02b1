//! The tightly coupled sliding-window estimator.
//!
//! Each camera frame enters the window as a 15-dof state `[R_w_b, p, v, b_g, b_a]` (world
//! z-up, body = IMU frame) joined to the previous frame by an IMU factor. Landmarks live in
//! inverse depth anchored in the cam0 frame of their first observation in the window; every
//! other observation (cam0 or cam1, any frame) is a reprojection factor with a Huber loss. One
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

use std::collections::HashMap;
use std::time::Instant;

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, SMatrix, UnitQuaternion, Vector2, Vector3, Vector6,
};

use super::cholesky::DenseCholesky;
use super::online_calib::{
    CalibEstimate, CalibLayout, CalibPoint, CalibState, GlobalJacobian, GlobalVector, MAX_GLOBAL,
    add_priors,
};
use super::output::EstimatorOutput;
use super::params::EstimatorParams;
use super::prior::{FRAME_DOF, LinPoint, Matrix15, Prior, Vector15, schur_blocks_tail};
use super::reprojection::{
    AnchoredCalib, AnchoredPoint, BodyPose, CameraExtrinsics, ReprojectionLinearisation,
    huber_cost, huber_weight, shift_to_stamp,
};
use super::static_init::{StillnessParams, static_init};
use super::vi_align::{AlignFrame, AlignParams, Alignment, align};
use crate::frontend::FrameFeatures;
use crate::geometry::rays::closest_point_scales;
use crate::geometry::so3;
use crate::imu::{ImuBias, ImuError, NavState, Preintegration, PreintegrationParams};
use crate::types::{ImuSample, TimestampNs};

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

/// Why the estimator last reset (for logs and counters).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResetReason {
    GyroBias,
    AccelBias,
    Speed,
    Lost,
    NonFinite,
    Requested,
}

/// Per-frame timings, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrameTiming {
    pub solve_ms: f64,
    pub marginalise_ms: f64,
    pub iterations: usize,
}

#[derive(Debug, Clone)]
struct Frame {
    seq: u64,
    t_ns: TimestampNs,
    state: NavState,
    bias: ImuBias,
    /// From the previous frame in the window to this one (`None` for the first frame).
    preint: Option<Preintegration>,
    /// Inverse of `preint`'s covariance, cached.
    info: Matrix15,
    /// The time offset this frame's time was shifted by (`t_ns` = stamp + this, on the IMU's
    /// clock), ns: its observations are moved by `td - td_ns` (`online_calib`).
    td_ns: i64,
}

impl Frame {
    /// [`Frame::td_ns`] in seconds.
    fn td(&self) -> f64 {
        self.td_ns as f64 * 1e-9
    }

    fn lin_point(&self) -> LinPoint {
        LinPoint {
            state: self.state,
            bias: self.bias,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Obs {
    frame: u64,
    cam: u8,
    xy: Vector2<f64>,
    /// Image velocity of `xy`, 1/s (the online time offset's; see `online_calib`).
    vel: Vector2<f64>,
}

#[derive(Debug, Clone)]
struct Landmark {
    id: u64,
    anchor: u64,
    bearing: Vector3<f64>,
    /// Inverse depth, 1/m; NaN until triangulated.
    rho: f64,
    /// Observations other than the anchor's own cam0 one.
    obs: Vec<Obs>,
    /// Image velocity of the anchor's bearing, 1/s (see [`Landmark::observe_velocity`]).
    bearing_vel: Vector2<f64>,
    /// The last cam0 sighting: its frame, the front end's velocity there (backward difference)
    /// and whether it had one (not the feature's first sighting).
    last_seq: u64,
    last_u: Vector2<f64>,
    last_valid: bool,
    /// A first sighting still waiting for the velocity two frames later.
    first_fix: Option<u64>,
}

impl Landmark {
    fn ready(&self) -> bool {
        self.rho.is_finite() && !self.obs.is_empty()
    }

    /// Velocities for the time offset, from the front end's backward differences `u_k =
    /// (x_k - x_{k-1}) / dt`, chosen never to contain the observation's own position noise (a
    /// velocity that does makes `x - td v` a blend towards the previous position, and the
    /// least-squares `td` drifts positive to average the noise: 13 ms at 0.5 px, measured with
    /// frames at their stamps): a sighting gets the central `(u_k + u_{k+1}) / 2 =
    /// (x_{k+1} - x_{k-1}) / 2 dt` once the next one comes, and a first sighting (no `u_k`)
    /// `u_{k+2}` two frames on (0 until then: it stays at its frame's time and does not inform
    /// `td`). The newest takes the previous sighting's `u_{k-1}` (1.5 frames old; with none, 0):
    /// on the simulated flights it beat 0 (8.6 ms instead of 10.2 for a true 10 ms on vicon-fast,
    /// 4.0 instead of 10.1 on hall-hard), its own `u_k` (+0.3 ms of noise bias) and the linear
    /// extrapolation `2.5 u_{k-1} - 1.5 u_{k-2}`. `u` is the new cam0 sighting's at `seq`; returns
    /// the newest one's velocity.
    fn observe_velocity(&mut self, seq: u64, u: Vector2<f64>, valid: bool) -> Vector2<f64> {
        // The newest sighting: the previous one's velocity.
        let newest = if self.last_valid {
            self.last_u
        } else {
            Vector2::zeros()
        };
        if self.last_valid {
            self.set_velocity_at(self.last_seq, (self.last_u + u) * 0.5);
        } else {
            self.first_fix = Some(self.last_seq);
        }
        if let Some(f) = self.first_fix
            && f != self.last_seq
        {
            self.set_velocity_at(f, u);
            self.first_fix = None;
        }
        (self.last_seq, self.last_u, self.last_valid) = (seq, u, valid);
        newest
    }

    /// Sets the velocity of the sighting in frame `frame` (the anchor bearing or observations,
    /// cam1's twin included: it moves as cam0).
    fn set_velocity_at(&mut self, frame: u64, v: Vector2<f64>) {
        if self.anchor == frame {
            self.bearing_vel = v;
        }
        for o in self.obs.iter_mut().rev().take_while(|o| o.frame >= frame) {
            if o.frame == frame {
                o.vel = v;
            }
        }
    }
}

/// Per-landmark Schur data of one linearisation.
#[derive(Debug, Clone, Copy, Default)]
struct LandmarkBlock {
    landmark: usize,
    hll: f64,
    gl: f64,
    start: usize,
    len: usize,
}

/// Reused buffers of the linear algebra.
#[derive(Default)]
struct Scratch {
    h: DMatrix<f64>,
    g: DVector<f64>,
    hs: DMatrix<f64>,
    gs: DVector<f64>,
    blocks: Vec<LandmarkBlock>,
    hpl: Vec<(usize, Vector6<f64>)>,
    per_slot: Vec<Option<Vector6<f64>>>,
    rot_t: Vec<Matrix3<f64>>,
    delta: Vec<f64>,
    chol: DenseCholesky,
    dx: DVector<f64>,
    backup_frames: Vec<(NavState, ImuBias)>,
    backup_rho: Vec<f64>,
    merged: Vec<ImuSample>,
    /// Landmark-to-calibration couplings, one per entry of `blocks` (empty without online
    /// calibration), and the calibration before a step.
    hlg: Vec<GlobalVector>,
    backup_calib: Option<CalibState>,
    /// The calibration rows while they are accumulated (contiguous, added to `h` / `hs` once):
    /// per slot the coupling with its `[dtheta, dp]`, the global block and gradient.
    calib_rows: CalibRows,
}

/// See [`Scratch::calib_rows`].
#[derive(Default)]
struct CalibRows {
    per_slot: Vec<GlobalPose>,
    hgg: SMatrix<f64, MAX_GLOBAL, MAX_GLOBAL>,
    gg: GlobalVector,
}

/// A calibration-pose coupling block (rows: the global states; columns: `[dtheta, dp]`).
type GlobalPose = SMatrix<f64, MAX_GLOBAL, 6>;

impl CalibRows {
    fn clear(&mut self, slots: usize) {
        self.per_slot.clear();
        self.per_slot.resize(slots, GlobalPose::zeros());
        self.hgg = SMatrix::zeros();
        self.gg = GlobalVector::zeros();
    }

    /// Adds the rows into the lower triangle of `h` and into `g` at `goff`.
    fn add_to(&self, h: &mut DMatrix<f64>, g: &mut DVector<f64>, goff: usize, gdim: usize) {
        // Only the lower triangle goes in (`mirror_lower` completes `h`).
        for i in 0..gdim {
            g[goff + i] += self.gg[i];
            for k in 0..=i {
                h[(goff + i, goff + k)] += self.hgg[(i, k)];
            }
        }
        for (slot, b) in self.per_slot.iter().enumerate() {
            for c in 0..6 {
                for i in 0..gdim {
                    h[(goff + i, slot * FRAME_DOF + c)] += b[(i, c)];
                }
            }
        }
    }
}

enum Selection {
    All,
    /// The factors that touch the oldest frame: the prior, its IMU factor, and the landmarks
    /// anchored in it.
    Oldest,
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
    /// The last estimate before a reset: the next initialisation continues its position and yaw
    /// (and, for a requested reset, its velocity) so the world frame the outputs live in does
    /// not jump; PX4 is told through `resets` all the same.
    resume: Option<(NavState, bool)>,
    first_frame_ns: Option<TimestampNs>,
    initialised_at_ns: Option<TimestampNs>,
    timing: FrameTiming,
    newest_cov: [f64; 9],
    scratch: Scratch,
    /// Monocular moving start: the frames offered before initialisation (the last
    /// [`ALIGN_BUFFER_S`]), and when the first of them came, for the fallback.
    align_buffer: Vec<FrameFeatures>,
    align_since_ns: Option<TimestampNs>,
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

/// What [`SlidingWindow::initialise`] did.
enum Init {
    /// Not yet (too little IMU history, or the alignment needs more frames).
    Waiting,
    /// One frame with a prior (static or weak-prior moving start): the caller adds its
    /// observations.
    Single,
    /// A whole window from the visual-inertial alignment, observations and depths included.
    Window,
}

/// Median cam0 track speed below which the time offset is held (not updated), px/s: `td` shows
/// only as `td * v`, 0.05-0.2 px at 5-20 px/s for 10 ms, under the tracks' own errors; where the
/// simulated flights start moving it ran from 0 to 54 ms at those speeds (vicon-easy) before
/// coming back to 10 ms above 40 px/s.
const TD_MIN_FLOW_PX_S: f64 = 40.0;
/// Rotation between the window's oldest and newest frames below which the extrinsics are held,
/// deg: without rotation they are unobservable (VINS-Mono waits for rotation too), and on the
/// real V1_01_micro, held still, they drifted 2.4 deg / 27 mm from the calibration in 4 s.
const EXT_MIN_ROTATION_DEG: f64 = 5.0;
/// Median track speed above which a monocular start is not at rest whatever the IMU says, px/s:
/// at rest it is the tracking noise (a few px/s at 20 Hz), 1 m/s at 5 m is about 90 px/s.
const STILL_FLOW_PX_S: f64 = 20.0;
/// Frames kept for the alignment before initialisation, s.
const ALIGN_BUFFER_S: f64 = 5.0;
/// Spacings of the frames the alignment tries, s, in order: at 20 Hz every other frame, so that a
/// `window_size` of 10 spans about a second as VINS-Mono's ten keyframes do, then longer spans
/// for gentler motion (the simulator's vicon-easy gives a scale over ~2 s from 3 s into the
/// flight, only over ~4.5 s from 10 s in, where it flies at a nearly constant 0.7 m/s).
const ALIGN_SPACINGS_S: [f64; 3] = [0.1, 0.2, 0.5];

fn residual_scale(p: &EstimatorParams, rig: &Rig) -> f64 {
    rig.focal_px / p.pixel_sigma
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
            first_frame_ns: None,
            initialised_at_ns: None,
            timing: FrameTiming::default(),
            newest_cov: [f64::NAN; 9],
            scratch: Scratch::default(),
            align_buffer: Vec::new(),
            align_since_ns: None,
            layout: CalibLayout::from_params(&params),
            calib: calib_cfg,
            calib_cfg,
            t_c0_c1: rig.t_b_c1.map(|t1| rig.t_b_c0.inverse() * t1),
            shift_ns: 0,
            td_hold: false,
            ext_hold: false,
        }
    }

    /// The IMU-clock time of a frame stamped `stamp` (`stamp + td`; kept after the last frame
    /// if `td` moved back further than the frames are apart), or `None` when the time offset
    /// is off.
    fn frame_time(&self, stamp: TimestampNs) -> Option<TimestampNs> {
        let td = self.td_shift()?;
        let t = stamp + (td * 1e9).round() as TimestampNs;
        Some(match self.frames.last() {
            Some(last) if stamp > last.t_ns - last.td_ns && t <= last.t_ns => last.t_ns + 1,
            _ => t,
        })
    }

    /// The online calibration's current estimate (`None` for what is not estimated).
    pub fn calibration(&self) -> CalibEstimate {
        let (deg, m) = self.calib.extrinsic_change(&self.calib_cfg);
        let ext = self.layout.extrinsics;
        CalibEstimate {
            time_offset_s: self.layout.time_offset.then_some(self.calib.td),
            t_b_c0: ext.then_some(self.calib.t_b_c0),
            extrinsic_correction_deg: ext.then_some(deg),
            extrinsic_correction_m: ext.then_some(m),
        }
    }

    /// The time offset observations are moved by, when they are (estimated, or configured
    /// non-zero): `None` keeps the measured positions untouched.
    fn td_shift(&self) -> Option<f64> {
        (self.layout.time_offset || self.calib.td != 0.0).then_some(self.calib.td)
    }

    /// Sets the calibration and the rig's extrinsics that follow it.
    fn set_calib(&mut self, c: CalibState) {
        self.calib = c;
        if self.layout.extrinsics {
            self.rig.t_b_c0 = c.t_b_c0;
            self.rig.t_b_c1 = self.t_c0_c1.map(|t| c.t_b_c0 * t);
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

    /// Asks for a reset at the next frame (the service's hook; counted like any other).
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
        if self.layout.time_offset {
            self.td_hold = median_flow_px_s(ff, self.rig.focal_px) < TD_MIN_FLOW_PX_S;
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
        let pre = Preintegration::new(&self.imu, prev.t_ns, ff.t_ns, prev.bias, self.imu_params)?;
        let state = pre.predict(&prev.state, &prev.bias);
        let frame = Frame {
            seq: self.next_seq,
            t_ns: ff.t_ns,
            state,
            bias: prev.bias,
            info: information(&pre),
            preint: Some(pre),
            td_ns: self.shift_ns,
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
            quality: ((tracked * 100) / 60).min(100) as u8,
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

    fn reset(&mut self, reason: ResetReason) {
        // Resume from the newest state unless it is the reason for the reset.
        let trusted = matches!(reason, ResetReason::Requested | ResetReason::Lost);
        self.resume = self
            .frames
            .iter()
            .rev()
            .map(|f| f.state)
            .find(|s| {
                s.position
                    .iter()
                    .chain(s.velocity.iter())
                    .all(|x| x.is_finite())
                    && s.rotation.coords.iter().all(|x| x.is_finite())
            })
            .map(|s| (s, trusted))
            .or(self.resume);
        self.frames.clear();
        self.landmarks.clear();
        self.index.clear();
        self.prior = None;
        self.lost_count = 0;
        self.resets += 1;
        self.last_reset = Some(reason);
        self.newest_cov = [f64::NAN; 9];
        self.align_buffer.clear();
        self.align_since_ns = None;
        if self.layout.dim() > 0 {
            // The estimate may be what failed: start again from the configuration.
            self.set_calib(self.calib_cfg);
        }
    }

    /// Gravity (and, at rest, the gyro bias) from the IMU before the first frame; for a
    /// monocular start in motion, the visual-inertial alignment of the frames so far.
    fn initialise(&mut self, ff: &FrameFeatures) -> Init {
        let align = self.params.mono && self.params.mono_align;
        if align {
            self.align_buffer.push(ff.clone());
            let keep_from = ff.t_ns - (ALIGN_BUFFER_S * 1e9) as i64;
            let cut = self.align_buffer.partition_point(|f| f.t_ns < keep_from);
            self.align_buffer.drain(..cut);
            self.align_since_ns.get_or_insert(ff.t_ns);
        }
        let t0 = ff.t_ns - (self.params.init_window_s * 1e9) as i64;
        let Some(first) = self.imu.first() else {
            return Init::Waiting;
        };
        if first.t_ns > t0 || !self.imu_reaches(ff.t_ns) {
            return Init::Waiting;
        }
        let samples: Vec<ImuSample> = self
            .imu
            .iter()
            .filter(|s| s.t_ns >= t0 && s.t_ns <= ff.t_ns)
            .copied()
            .collect();
        // Motors idling on the ground shake the gyro more in short windows than the default
        // allows (V1_01: 0.06 rad/s over 0.5 s); flight is 0.1-0.2 rad/s.
        let still = StillnessParams {
            min_duration_s: self.params.init_window_s * 0.9,
            gyro_std_max: 0.08,
            ..StillnessParams::default()
        };
        let mut stillness = static_init(&samples, &still);
        if align
            && stillness.is_ok()
            && let Some(flow) = self.image_flow_px_s(t0)
            && flow > STILL_FLOW_PX_S
        {
            // A smooth flight can keep the specific force's norm and the gyro steady for half a
            // second (the simulator's vicon-easy at 3.5 s, 1.3 m/s); the image cannot be still.
            stillness = Err(super::static_init::StaticInitError::Moving {
                accel_std: f64::NAN,
                gyro_std: f64::NAN,
            });
            tracing::debug!("estimator: the IMU looks still but the image flows at {flow:.0} px/s");
        }
        let (rotation, gyro_bias, at_rest) = match stillness {
            Ok(init) => (init.rotation, init.gyro_bias, true),
            Err(why) => {
                tracing::debug!("estimator: not a static start: {why}");
                if align {
                    let waited = (ff.t_ns - self.align_since_ns.unwrap_or(ff.t_ns)) as f64 * 1e-9;
                    match self.try_align() {
                        Ok((a, spacing)) => {
                            if !self.setup_aligned(&a, spacing) {
                                return Init::Waiting;
                            }
                            self.initialised_at_ns.get_or_insert(ff.t_ns);
                            return Init::Window;
                        }
                        Err(why) if waited < self.params.mono_align_max_wait_s => {
                            tracing::debug!(
                                "estimator: monocular alignment at {} ns not yet: {why}",
                                ff.t_ns
                            );
                            return Init::Waiting;
                        }
                        Err(why) => tracing::info!(
                            "estimator: monocular alignment failed for {waited:.1} s ({why}): \
                             starting with zero velocity and a weak prior"
                        ),
                    }
                }
                let mean = samples.iter().map(|s| s.accel).sum::<Vector3<f64>>()
                    / samples.len().max(1) as f64;
                let q = UnitQuaternion::rotation_between(&mean, &Vector3::z())
                    .unwrap_or_else(UnitQuaternion::identity);
                (q, Vector3::zeros(), false)
            }
        };
        let mut state = NavState {
            rotation,
            position: Vector3::zeros(),
            velocity: Vector3::zeros(),
        };
        let mut resumed_velocity = false;
        if let Some((last, trusted)) = self.resume.take() {
            // Keep the last yaw: the rotation about world z that takes the new (gravity-only)
            // attitude closest to the last one. Read off `R_last R_new^T`, which is a yaw when
            // the tilts agree; any body axis may point up (EuRoC's IMU has x up).
            let rel = (last.rotation * rotation.inverse()).to_rotation_matrix();
            let m = rel.matrix();
            let dyaw = m[(1, 0)].atan2(m[(0, 0)]);
            state.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), dyaw) * rotation;
            state.position = last.position;
            if trusted && !at_rest {
                state.velocity = last.velocity;
                resumed_velocity = true;
            }
        }
        let rotation = state.rotation;
        let bias = ImuBias::new(gyro_bias, Vector3::zeros());
        // The prior fixes the gauge (position, yaw) and states what rest tells.
        let (sigma_rp, sigma_v, sigma_bg) = if at_rest {
            (0.02, 0.02, 0.003)
        } else if resumed_velocity {
            (0.05, 0.3, 0.02)
        } else {
            (0.05, 1.0, 0.02)
        };
        let info = start_information(&rotation, sigma_rp, sigma_v, sigma_bg);
        let seq = self.next_seq;
        self.next_seq += 1;
        let frame = Frame {
            seq,
            t_ns: ff.t_ns,
            state,
            bias,
            preint: None,
            info: Matrix15::zeros(),
            td_ns: self.shift_ns,
        };
        self.prior = Some(Prior::on_frame(seq, frame.lin_point(), info));
        self.frames.push(frame);
        self.initialised_at_ns.get_or_insert(ff.t_ns);
        self.align_buffer.clear();
        self.align_since_ns = None;
        tracing::info!(
            "estimator: initialised at {} ns ({})",
            ff.t_ns,
            if at_rest { "at rest" } else { "moving" }
        );
        Init::Single
    }

    /// Median image speed of the cam0 tracks in the buffered frames since `t0`, px/s (`None`
    /// without tracks).
    fn image_flow_px_s(&self, t0: TimestampNs) -> Option<f64> {
        let mut v: Vec<f64> = self
            .align_buffer
            .iter()
            .filter(|f| f.t_ns >= t0)
            .flat_map(|f| f.obs.iter())
            .filter(|o| o.cam == 0 && o.track_len > 1)
            .map(|o| o.vx.hypot(o.vy) * self.rig.focal_px)
            .collect();
        if v.is_empty() {
            return None;
        }
        let mid = v.len() / 2;
        Some(*v.select_nth_unstable_by(mid, f64::total_cmp).1)
    }

    /// The buffered frames the alignment uses: back from the newest, one every `spacing_s`
    /// (less 5 ms of jitter), at most `window_size`, oldest first.
    fn align_selection(&self, spacing_s: f64) -> Vec<&FrameFeatures> {
        let spacing = (spacing_s * 1e9) as i64 - 5_000_000;
        let mut sel: Vec<&FrameFeatures> = Vec::new();
        for f in self.align_buffer.iter().rev() {
            if sel.len() >= self.params.window_size {
                break;
            }
            if sel.last().is_none_or(|l| l.t_ns - f.t_ns >= spacing) {
                sel.push(f);
            }
        }
        sel.reverse();
        sel
    }

    /// The alignment of the first spacing that gives one, and the spacing; else the last error.
    fn try_align(&self) -> Result<(Alignment, f64), super::vi_align::AlignError> {
        let mut last = Err(super::vi_align::AlignError::TooFewFrames(0));
        for spacing in ALIGN_SPACINGS_S {
            last = self.align_spaced(spacing).map(|a| (a, spacing));
            if last.is_ok() {
                break;
            }
        }
        last
    }

    fn align_spaced(&self, spacing_s: f64) -> Result<Alignment, super::vi_align::AlignError> {
        let frames: Vec<AlignFrame> = self
            .align_selection(spacing_s)
            .iter()
            .map(|f| AlignFrame {
                t_ns: f.t_ns,
                features: f
                    .obs
                    .iter()
                    .filter(|o| o.cam == 0)
                    .map(|o| (o.id, Vector2::new(o.x, o.y)))
                    .collect(),
            })
            .collect();
        let p = AlignParams {
            focal_px: self.rig.focal_px,
            max_speed: self.params.max_speed,
            max_gyro_bias: self.params.max_gyro_bias,
            ..AlignParams::default()
        };
        align(&frames, &self.imu, &self.rig.t_b_c0, &self.imu_params, &p)
    }

    /// Fills the window with the aligned frames: their states and the gyro bias, the IMU
    /// factors between them, every observation, and the SfM depths (scaled) of the landmarks;
    /// the prior on the oldest frame fixes position and yaw and states the alignment's
    /// uncertainty. Then one optimisation. False (and the window left empty) if an IMU factor
    /// cannot be built.
    fn setup_aligned(&mut self, a: &Alignment, spacing_s: f64) -> bool {
        let sel: Vec<FrameFeatures> = self
            .align_selection(spacing_s)
            .into_iter()
            .cloned()
            .collect();
        let mut states = a.states.clone();
        let mut points: HashMap<u64, Vector3<f64>> = a.points.iter().copied().collect();
        if let Some((last, _)) = self.resume.take() {
            // Continue the last estimate's position and yaw (see `initialise`).
            let rel = (last.rotation * states[0].rotation.inverse()).to_rotation_matrix();
            let m = rel.matrix();
            let dyaw =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), m[(1, 0)].atan2(m[(0, 0)]));
            let origin = states[0].position;
            for s in &mut states {
                s.rotation = dyaw * s.rotation;
                s.position = dyaw * (s.position - origin) + last.position;
                s.velocity = dyaw * s.velocity;
            }
            for x in points.values_mut() {
                *x = dyaw * (*x - origin) + last.position;
            }
        }
        let bias = ImuBias::new(a.gyro_bias, a.accel_bias);
        for (k, (ff, state)) in sel.iter().zip(&states).enumerate() {
            let preint = if k == 0 {
                None
            } else {
                match Preintegration::new(
                    &self.imu,
                    sel[k - 1].t_ns,
                    ff.t_ns,
                    bias,
                    self.imu_params,
                ) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        // The alignment just integrated the same span: not expected.
                        tracing::warn!("estimator: aligned window lost its IMU factor: {e}");
                        self.frames.clear();
                        self.landmarks.clear();
                        self.index.clear();
                        return false;
                    }
                }
            };
            let seq = self.next_seq;
            self.next_seq += 1;
            self.frames.push(Frame {
                seq,
                t_ns: ff.t_ns,
                state: *state,
                bias,
                info: preint.as_ref().map_or(Matrix15::zeros(), information),
                preint,
                td_ns: self.shift_ns,
            });
            self.add_observations(ff);
        }
        // Depths of the SfM points in their anchor's cam0 frame.
        for k in 0..self.landmarks.len() {
            let l = &self.landmarks[k];
            let (Some(x), Some(slot)) = (points.get(&l.id), self.slot(l.anchor)) else {
                continue;
            };
            let t_w_c = self.frames[slot].state.pose() * self.rig.t_b_c0;
            let depth = (t_w_c.inverse() * nalgebra::Point3::from(*x)).z;
            if depth >= self.params.min_depth_m && depth <= self.params.max_depth_m {
                self.landmarks[k].rho = 1.0 / depth;
            }
        }
        self.triangulate_new();
        // The alignment's tilt is good to about a degree, its velocity to a few cm/s.
        let first = &self.frames[0];
        let info = start_information(&first.state.rotation, 0.02, 0.1, 0.01);
        self.prior = Some(Prior::on_frame(first.seq, first.lin_point(), info));
        self.timing.iterations = self.optimise();
        self.remove_outliers();
        if self.params.covariance {
            self.newest_covariance();
        }
        self.align_buffer.clear();
        self.align_since_ns = None;
        tracing::info!(
            "estimator: initialised by monocular alignment over {} frames {spacing_s} s apart \
             (scale {:.3}, rel. std {:.3}, |g| error {:.2} m/s^2, {} points, gyro bias \
             {:.4} rad/s, accel bias {:.3} m/s^2)",
            self.frames.len(),
            a.scale,
            a.scale_rel_std,
            a.gravity_error,
            a.points.len(),
            a.gyro_bias.norm(),
            a.accel_bias.norm()
        );
        true
    }

    fn add_observations(&mut self, ff: &FrameFeatures) {
        let seq = self.frames.last().expect("frame added").seq;
        let velocities = self.layout.time_offset;
        for o in ff.obs.iter().filter(|o| o.cam == 0) {
            let xy = Vector2::new(o.x, o.y);
            let u = Vector2::new(o.vx, o.vy);
            match self.index.get(&o.id) {
                Some(&k) => {
                    let l = &mut self.landmarks[k];
                    let vel = if velocities {
                        l.observe_velocity(seq, u, o.track_len > 1)
                    } else {
                        u
                    };
                    l.obs.push(Obs {
                        frame: seq,
                        cam: 0,
                        xy,
                        vel,
                    })
                }
                None => {
                    self.index.insert(o.id, self.landmarks.len());
                    self.landmarks.push(Landmark {
                        id: o.id,
                        anchor: seq,
                        bearing: Vector3::new(o.x, o.y, 1.0),
                        rho: f64::NAN,
                        obs: Vec::new(),
                        bearing_vel: u,
                        last_seq: seq,
                        last_u: u,
                        last_valid: o.track_len > 1,
                        first_fix: None,
                    });
                }
            }
        }
        if self.rig.t_b_c1.is_none() {
            return;
        }
        for o in ff.obs.iter().filter(|o| o.cam == 1) {
            if let Some(&k) = self.index.get(&o.id) {
                let l = &mut self.landmarks[k];
                // cam1 is tracked by stereo only: it moves as its cam0 twin (`online_calib`).
                let vel = if l.anchor == seq {
                    l.bearing_vel
                } else {
                    l.obs
                        .iter()
                        .rev()
                        .find(|ob| ob.frame == seq && ob.cam == 0)
                        .map_or(Vector2::zeros(), |ob| ob.vel)
                };
                l.obs.push(Obs {
                    frame: seq,
                    cam: 1,
                    xy: Vector2::new(o.x, o.y),
                    vel,
                });
            }
        }
    }

    fn slot(&self, seq: u64) -> Option<usize> {
        self.frames.binary_search_by_key(&seq, |f| f.seq).ok()
    }

    /// Camera centre and bearing (world frame) of an observation.
    fn ray(&self, slot: usize, cam: u8, xy: &Vector2<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let f = &self.frames[slot];
        let t_w_c = f.state.pose() * self.rig.t_b_c(cam);
        let d = t_w_c.rotation * Vector3::new(xy.x, xy.y, 1.0);
        (t_w_c.translation.vector, d)
    }

    /// Triangulates landmarks without a depth: stereo in the anchor frame, else the widest
    /// baseline among the window's observations (the current pose estimates give the scale).
    fn triangulate_new(&mut self) {
        let min_cos = self.params.min_triangulation_deg.to_radians().cos();
        let td = self.td_shift();
        for k in 0..self.landmarks.len() {
            let l = &self.landmarks[k];
            if l.rho.is_finite() || l.obs.is_empty() {
                continue;
            }
            let Some(a) = self.slot(l.anchor) else {
                continue;
            };
            let dtd = |s: usize| td.map(|t| t - self.frames[s].td());
            let (ca, da) = self.ray(a, 0, &bearing_at_stamp(l, dtd(a)).xy());
            let mut best: Option<(f64, f64)> = None; // (cos, depth)
            for o in &l.obs {
                let Some(s) = self.slot(o.frame) else {
                    continue;
                };
                let (cb, db) = self.ray(s, o.cam, &obs_at_stamp(o, dtd(s)));
                let cos = da.normalize().dot(&db.normalize());
                let stereo_pair = o.frame == l.anchor;
                if !stereo_pair && cos > min_cos {
                    continue;
                }
                if let Some((depth, _)) = closest_point_scales(&ca, &da, &cb, &db)
                    && best.is_none_or(|(c, _)| cos < c)
                {
                    best = Some((cos, depth));
                }
            }
            if let Some((_, depth)) = best
                && depth >= self.params.min_depth_m
                && depth <= self.params.max_depth_m
            {
                self.landmarks[k].rho = 1.0 / depth;
            }
        }
    }

    /// Linearises the selected factors at the current estimate into `scratch` (pose system and
    /// landmark blocks) and returns the cost.
    fn linearise(&mut self, sel: Selection) -> f64 {
        let n = self.frames.len();
        let (gdim, td) = (self.layout.dim(), self.td_shift());
        let goff = n * FRAME_DOF;
        let dim = n * FRAME_DOF + gdim;
        let scale = residual_scale(&self.params, &self.rig);
        let delta = self.params.huber_delta;
        let sc = &mut self.scratch;
        sc.h.resize_mut(dim, dim, 0.0);
        sc.h.fill(0.0);
        sc.g.resize_vertically_mut(dim, 0.0);
        sc.g.fill(0.0);
        sc.blocks.clear();
        sc.hpl.clear();
        sc.hlg.clear();
        if gdim > 0 {
            sc.calib_rows.clear(n);
        }
        sc.per_slot.clear();
        sc.per_slot.resize(n, None);
        let mut cost = 0.0;

        // Prior.
        if let Some(prior) = &self.prior {
            let frames = &self.frames;
            let lookup = |seq: u64| {
                let s = frames
                    .binary_search_by_key(&seq, |f| f.seq)
                    .expect("the prior only holds window frames");
                frames[s].lin_point()
            };
            prior.difference(lookup, &mut sc.dx);
            prior.calib_difference(&self.calib, &mut sc.dx);
            cost += 2.0 * prior.energy(&sc.dx);
            let grad = &prior.g0 + &prior.h * &sc.dx;
            for (bi, &fi) in prior.frames.iter().enumerate() {
                let si = frames
                    .binary_search_by_key(&fi, |f| f.seq)
                    .expect("window frame");
                for (bj, &fj) in prior.frames.iter().enumerate() {
                    let sj = frames
                        .binary_search_by_key(&fj, |f| f.seq)
                        .expect("window frame");
                    let mut dst =
                        sc.h.view_mut((si * FRAME_DOF, sj * FRAME_DOF), (FRAME_DOF, FRAME_DOF));
                    dst += prior
                        .h
                        .view((bi * FRAME_DOF, bj * FRAME_DOF), (FRAME_DOF, FRAME_DOF));
                }
                let mut gdst = sc.g.rows_mut(si * FRAME_DOF, FRAME_DOF);
                gdst += grad.rows(bi * FRAME_DOF, FRAME_DOF);
            }
            if prior.calib.is_some() {
                add_prior_calib(prior, &grad, frames, &mut sc.h, &mut sc.g, goff);
            }
        }
        if gdim > 0 && matches!(sel, Selection::All) {
            cost += add_priors(
                (&self.layout, self.td_hold, self.ext_hold),
                &self.calib,
                &self.calib_cfg,
                &self.params,
                &mut sc.h,
                &mut sc.g,
                goff,
            );
        }

        // IMU factors.
        let imu_range = match sel {
            Selection::All => 1..n,
            Selection::Oldest => 1..n.min(2),
        };
        for j in imu_range {
            let (fi, fj) = (&self.frames[j - 1], &self.frames[j]);
            let pre = fj
                .preint
                .as_ref()
                .expect("every frame but the first has one");
            let (r9, jac) = pre.residual_with_jacobians(&fi.state, &fj.state, &fi.bias);
            let mut r = Vector15::zeros();
            r.fixed_rows_mut::<9>(0).copy_from(&r9);
            r.fixed_rows_mut::<3>(9)
                .copy_from(&(fj.bias.gyro - fi.bias.gyro));
            r.fixed_rows_mut::<3>(12)
                .copy_from(&(fj.bias.accel - fi.bias.accel));
            let mut ji = Matrix15::zeros();
            let mut jj = Matrix15::zeros();
            ji.fixed_view_mut::<9, 3>(0, 0).copy_from(&jac.rot_i);
            ji.fixed_view_mut::<9, 3>(0, 3).copy_from(&jac.pos_i);
            ji.fixed_view_mut::<9, 3>(0, 6).copy_from(&jac.vel_i);
            ji.fixed_view_mut::<9, 3>(0, 9).copy_from(&jac.bias_gyro);
            ji.fixed_view_mut::<9, 3>(0, 12).copy_from(&jac.bias_accel);
            jj.fixed_view_mut::<9, 3>(0, 0).copy_from(&jac.rot_j);
            jj.fixed_view_mut::<9, 3>(0, 3).copy_from(&jac.pos_j);
            jj.fixed_view_mut::<9, 3>(0, 6).copy_from(&jac.vel_j);
            for d in 9..15 {
                ji[(d, d)] = -1.0;
                jj[(d, d)] = 1.0;
            }
            let w = &fj.info;
            cost += r.dot(&(w * r));
            let wji = w * ji;
            let wjj = w * jj;
            let (oi, oj) = ((j - 1) * FRAME_DOF, j * FRAME_DOF);
            let mut b = sc.h.fixed_view_mut::<15, 15>(oi, oi);
            b += ji.transpose() * wji;
            let mut b = sc.h.fixed_view_mut::<15, 15>(oi, oj);
            b += ji.transpose() * wjj;
            let mut b = sc.h.fixed_view_mut::<15, 15>(oj, oi);
            b += jj.transpose() * wji;
            let mut b = sc.h.fixed_view_mut::<15, 15>(oj, oj);
            b += jj.transpose() * wjj;
            let mut gb = sc.g.fixed_rows_mut::<15>(oi);
            gb += wji.transpose() * r;
            let mut gb = sc.g.fixed_rows_mut::<15>(oj);
            gb += wjj.transpose() * r;
        }

        // Visual factors. Only the lower triangle of the pose-pose blocks is accumulated here;
        // `mirror_lower` completes the matrix.
        sc.rot_t.clear();
        sc.rot_t.extend(self.frames.iter().map(|f| {
            f.state
                .rotation
                .to_rotation_matrix()
                .into_inner()
                .transpose()
        }));
        let cam0 = CameraExtrinsics::new(&self.rig.t_b_c0);
        let cam1 = CameraExtrinsics::new(&self.rig.t_b_c(1));
        // cam1 from cam0 (identity for cam0), for the extrinsic columns.
        let r_ck_c0 = [
            Matrix3::identity(),
            self.t_c0_c1.map_or(Matrix3::identity(), |t| {
                t.rotation.to_rotation_matrix().into_inner().transpose()
            }),
        ];
        let oldest = self.frames[0].seq;
        for (k, l) in self.landmarks.iter().enumerate() {
            if !l.ready() {
                continue;
            }
            if matches!(sel, Selection::Oldest) && l.anchor != oldest {
                continue;
            }
            let Ok(a) = self.frames.binary_search_by_key(&l.anchor, |f| f.seq) else {
                continue;
            };
            let fa = &self.frames[a];
            let ra = sc.rot_t[a].transpose();
            let bearing = bearing_at_stamp(l, td.map(|t| t - fa.td()));
            let point = AnchoredPoint::new(&bearing, l.rho, &ra, &fa.state.position, &cam0);
            let calib =
                (gdim > 0).then(|| AnchoredCalib::new(&bearing, &l.bearing_vel, l.rho, &ra, &cam0));
            let mut hlg = GlobalVector::zeros();
            let mut hll = 0.0;
            let mut gl = 0.0;
            let mut touched = false;
            for o in &l.obs {
                let Ok(j) = self.frames.binary_search_by_key(&o.frame, |f| f.seq) else {
                    continue;
                };
                let target = (j != a).then(|| (&sc.rot_t[j], &self.frames[j].state.position));
                let cam = if o.cam == 0 { &cam0 } else { &cam1 };
                let xy = obs_at_stamp(o, td.map(|t| t - self.frames[j].td()));
                let lin = point.observe(&xy, target, cam, scale);
                if lin.depth <= 1e-3 || !lin.residual.iter().all(|x| x.is_finite()) {
                    continue;
                }
                let sq = lin.residual.norm_squared();
                cost += huber_cost(sq, delta);
                let w = huber_weight(sq.sqrt(), delta);
                let r = lin.residual;
                hll += w * lin.d_rho.norm_squared();
                gl += w * lin.d_rho.dot(&r);
                touched = true;
                if target.is_some() {
                    let jt_rho = w * lin.d_target.transpose() * lin.d_rho;
                    *sc.per_slot[j].get_or_insert_with(Vector6::zeros) += jt_rho;
                    let ja_rho = w * lin.d_anchor.transpose() * lin.d_rho;
                    *sc.per_slot[a].get_or_insert_with(Vector6::zeros) += ja_rho;
                    let (ja, jt) = (lin.d_anchor * w.sqrt(), lin.d_target * w.sqrt());
                    let (oa, ot) = (a * FRAME_DOF, j * FRAME_DOF);
                    let mut b = sc.h.fixed_view_mut::<6, 6>(oa, oa);
                    b += ja.transpose() * ja;
                    let mut b = sc.h.fixed_view_mut::<6, 6>(ot, ot);
                    b += jt.transpose() * jt;
                    if oa > ot {
                        let mut b = sc.h.fixed_view_mut::<6, 6>(oa, ot);
                        b += ja.transpose() * jt;
                    } else {
                        let mut b = sc.h.fixed_view_mut::<6, 6>(ot, oa);
                        b += jt.transpose() * ja;
                    }
                    let mut gb = sc.g.fixed_rows_mut::<6>(oa);
                    gb += w * lin.d_anchor.transpose() * r;
                    let mut gb = sc.g.fixed_rows_mut::<6>(ot);
                    gb += w * lin.d_target.transpose() * r;
                }
                if let Some(c) = &calib {
                    let rc = &r_ck_c0[usize::from(o.cam == 1)];
                    let ext = self.layout.extrinsics;
                    let (d_td, d_ext) =
                        c.observe(&point, &o.vel, target, cam, &cam0, rc, ext, scale);
                    let jg = self.layout.pack(&d_td, &d_ext);
                    let poses = target.map(|_| (a, j));
                    let rows = &mut sc.calib_rows;
                    accumulate_calib(rows, (&jg, gdim), w, &lin, poses, &mut hlg);
                }
            }
            if !touched {
                continue;
            }
            let start = sc.hpl.len();
            for (slot, v) in sc.per_slot.iter_mut().enumerate() {
                if let Some(v) = v.take() {
                    sc.hpl.push((slot, v));
                }
            }
            sc.blocks.push(LandmarkBlock {
                landmark: k,
                hll,
                gl,
                start,
                len: sc.hpl.len() - start,
            });
            if gdim > 0 {
                sc.hlg.push(hlg);
            }
        }
        if gdim > 0 {
            sc.calib_rows.add_to(&mut sc.h, &mut sc.g, goff, gdim);
        }
        mirror_lower(&mut sc.h);
        cost
    }

    /// Eliminates the landmarks (damped by `lambda`) into `scratch.hs`, `scratch.gs`.
    fn schur(&mut self, lambda: f64) {
        let sc = &mut self.scratch;
        sc.hs.clone_from(&sc.h);
        sc.gs.clone_from(&sc.g);
        let dim = sc.hs.nrows();
        if lambda > 0.0 {
            for i in 0..dim {
                let d = sc.hs[(i, i)];
                sc.hs[(i, i)] = d + lambda * d.max(1e-6);
            }
        }
        for b in &sc.blocks {
            let hll = b.hll * (1.0 + lambda) + 1e-9;
            let inv = 1.0 / hll;
            let entries = &sc.hpl[b.start..b.start + b.len];
            // Entries are in slot order: (s1, s2) with s2 <= s1 is the lower triangle.
            for (i1, &(s1, v1)) in entries.iter().enumerate() {
                let mut gb = sc.gs.fixed_rows_mut::<6>(s1 * FRAME_DOF);
                gb -= v1 * (b.gl * inv);
                let v1s = v1 * inv;
                for &(s2, v2) in &entries[..=i1] {
                    let mut hb = sc.hs.fixed_view_mut::<6, 6>(s1 * FRAME_DOF, s2 * FRAME_DOF);
                    hb -= v1s * v2.transpose();
                }
            }
        }
        if !sc.hlg.is_empty() {
            schur_calib(sc, lambda, self.layout.dim());
        }
        mirror_lower(&mut sc.hs);
    }

    fn backup(&mut self) {
        let sc = &mut self.scratch;
        sc.backup_frames.clear();
        sc.backup_frames
            .extend(self.frames.iter().map(|f| (f.state, f.bias)));
        sc.backup_rho.clear();
        sc.backup_rho.extend(self.landmarks.iter().map(|l| l.rho));
        if self.layout.dim() > 0 {
            sc.backup_calib = Some(self.calib);
        }
    }

    fn restore(&mut self) {
        for (f, (s, b)) in self.frames.iter_mut().zip(&self.scratch.backup_frames) {
            f.state = *s;
            f.bias = *b;
        }
        for (l, r) in self.landmarks.iter_mut().zip(&self.scratch.backup_rho) {
            l.rho = *r;
        }
        if let Some(c) = self.scratch.backup_calib {
            self.set_calib(c);
        }
    }

    /// Solves the damped system and applies the step; false if the system is singular.
    fn step(&mut self, lambda: f64) -> Option<f64> {
        self.schur(lambda);
        let sc = &mut self.scratch;
        let dim = sc.hs.nrows();
        if sc.chol.factor(&sc.hs, dim).is_err() {
            return None;
        }
        sc.delta.clear();
        sc.delta.extend(sc.gs.iter().map(|g| -g));
        sc.chol.solve_in_place(&mut sc.delta);
        let mut norm = 0.0;
        for (k, f) in self.frames.iter_mut().enumerate() {
            let d = &sc.delta[k * FRAME_DOF..(k + 1) * FRAME_DOF];
            norm += d.iter().map(|x| x * x).sum::<f64>();
            f.state.rotation *= so3::exp(&Vector3::new(d[0], d[1], d[2]));
            f.state.position += Vector3::new(d[3], d[4], d[5]);
            f.state.velocity += Vector3::new(d[6], d[7], d[8]);
            f.bias.gyro += Vector3::new(d[9], d[10], d[11]);
            f.bias.accel += Vector3::new(d[12], d[13], d[14]);
        }
        let (gdim, goff) = (self.layout.dim(), self.frames.len() * FRAME_DOF);
        for (bi, b) in sc.blocks.iter().enumerate() {
            let hll = b.hll * (1.0 + lambda) + 1e-9;
            let mut rhs = b.gl;
            for &(s, v) in &sc.hpl[b.start..b.start + b.len] {
                let d = &sc.delta[s * FRAME_DOF..s * FRAME_DOF + 6];
                rhs += v.iter().zip(d).map(|(a, b)| a * b).sum::<f64>();
            }
            if let Some(c) = sc.hlg.get(bi) {
                let d = &sc.delta[goff..goff + gdim];
                rhs += c.iter().zip(d).map(|(a, b)| a * b).sum::<f64>();
            }
            let l = &mut self.landmarks[b.landmark];
            let new = l.rho - rhs / hll;
            // Keep depths positive: a point pushed behind the camera is re-triangulated.
            l.rho = if new > 1e-4 { new } else { f64::NAN };
        }
        if gdim > 0 {
            let mut c = self.calib;
            c.retract(&self.layout, &self.scratch.delta[goff..goff + gdim]);
            self.set_calib(c);
        }
        Some(norm.sqrt())
    }

    /// Levenberg-Marquardt within the iteration and time budget; returns iterations run.
    fn optimise(&mut self) -> usize {
        for k in 1..self.frames.len() {
            let bias = self.frames[k - 1].bias;
            let f = &mut self.frames[k];
            if let Some(pre) = f.preint.as_mut()
                && pre.update_bias(&bias).unwrap_or(false)
            {
                f.info = information(pre);
            }
        }
        let start = Instant::now();
        let mut lambda = 1e-4;
        let mut cost = self.linearise(Selection::All);
        let mut iterations = 0;
        while iterations < self.params.max_iterations {
            iterations += 1;
            self.backup();
            let Some(norm) = self.step(lambda) else {
                self.restore();
                lambda *= 10.0;
                continue;
            };
            let new_cost = self.linearise(Selection::All);
            if new_cost.is_finite() && new_cost <= cost {
                let gain = (cost - new_cost) / cost.max(1e-12);
                cost = new_cost;
                lambda = (lambda / 3.0).max(1e-8);
                if norm < 1e-6 || gain < 1e-4 {
                    break;
                }
            } else {
                self.restore();
                lambda *= 10.0;
                if lambda > 1e6 {
                    break;
                }
                cost = self.linearise(Selection::All);
            }
            if start.elapsed().as_secs_f64() * 1e3 > self.params.max_solve_ms {
                break;
            }
        }
        iterations
    }

    /// Marginal variances of the newest frame's rotation, position and velocity.
    fn newest_covariance(&mut self) {
        // `optimise` always ends with the system linearised at the current estimate.
        self.schur(0.0);
        let gdim = self.layout.dim();
        let sc = &mut self.scratch;
        let dim = sc.hs.nrows();
        self.newest_cov = [f64::NAN; 9];
        if sc.chol.factor(&sc.hs, dim).is_err() {
            return;
        }
        let base = dim - FRAME_DOF - gdim;
        for (i, c) in self.newest_cov.iter_mut().enumerate() {
            sc.delta.clear();
            sc.delta.resize(dim, 0.0);
            sc.delta[base + i] = 1.0;
            sc.chol.solve_in_place(&mut sc.delta);
            *c = sc.delta[base + i];
        }
    }

    /// Drops observations that reproject far from where they were seen, and landmarks that
    /// lost their depth.
    fn remove_outliers(&mut self) {
        let max = self.params.outlier_px / self.rig.focal_px;
        let frames = &self.frames;
        let rig = self.rig;
        let td = self.td_shift();
        for l in &mut self.landmarks {
            if !l.rho.is_finite() {
                continue;
            }
            let Ok(a) = frames.binary_search_by_key(&l.anchor, |f| f.seq) else {
                continue;
            };
            let fa = &frames[a];
            let (bearing, rho) = (bearing_at_stamp(l, td.map(|t| t - fa.td())), l.rho);
            l.obs.retain(|o| {
                let Ok(j) = frames.binary_search_by_key(&o.frame, |f| f.seq) else {
                    return true;
                };
                let fj = &frames[j];
                let t_b_ck = rig.t_b_c(o.cam);
                let target = (j != a).then_some(BodyPose {
                    rotation: &fj.state.rotation,
                    position: &fj.state.position,
                });
                let anchor = BodyPose {
                    rotation: &fa.state.rotation,
                    position: &fa.state.position,
                };
                let p = super::reprojection::point_in_camera(
                    &bearing,
                    rho,
                    anchor,
                    target,
                    &rig.t_b_c0,
                    &t_b_ck,
                );
                let xy = obs_at_stamp(o, td.map(|t| t - fj.td()));
                p.z > 1e-3 && (p.xy() / p.z - xy).norm() <= max
            });
            let depth = 1.0 / l.rho;
            if depth < self.params.min_depth_m * 0.5 || depth > self.params.max_depth_m * 2.0 {
                l.rho = f64::NAN;
            }
        }
    }

    fn failure(&mut self) -> Option<ResetReason> {
        let f = self.frames.last()?;
        let finite = f.state.position.iter().all(|x| x.is_finite())
            && f.state.velocity.iter().all(|x| x.is_finite())
            && f.bias.is_finite();
        if !finite {
            return Some(ResetReason::NonFinite);
        }
        if f.bias.gyro.norm() > self.params.max_gyro_bias {
            return Some(ResetReason::GyroBias);
        }
        if f.bias.accel.norm() > self.params.max_accel_bias {
            return Some(ResetReason::AccelBias);
        }
        if f.state.velocity.norm() > self.params.max_speed {
            return Some(ResetReason::Speed);
        }
        // Tracking, not triangulation, decides "lost": a monocular window at rest has no depths
        // yet but is not lost.
        if self.observed_in_newest < self.params.min_tracked_landmarks {
            self.lost_count += 1;
            if self.lost_count >= self.params.lost_frames {
                return Some(ResetReason::Lost);
            }
        } else {
            self.lost_count = 0;
        }
        None
    }

    /// VINS's keyframe test on the second-newest frame against the one before it.
    fn second_newest_is_keyframe(&self) -> bool {
        let n = self.frames.len();
        let (f2, f3) = (&self.frames[n - 2], &self.frames[n - 3]);
        if (f2.t_ns - f3.t_ns) as f64 * 1e-9 >= self.params.keyframe_max_interval_s {
            return true;
        }
        let position = |l: &Landmark, seq: u64| -> Option<Vector2<f64>> {
            if l.anchor == seq {
                Some(l.bearing.xy())
            } else {
                l.obs
                    .iter()
                    .find(|o| o.frame == seq && o.cam == 0)
                    .map(|o| o.xy)
            }
        };
        let (mut sum, mut count) = (0.0, 0usize);
        for l in &self.landmarks {
            if let (Some(a), Some(b)) = (position(l, f2.seq), position(l, f3.seq)) {
                sum += (a - b).norm();
                count += 1;
            }
        }
        if count < self.params.keyframe_min_common {
            return true;
        }
        sum / count as f64 * self.rig.focal_px >= self.params.keyframe_parallax_px
    }

    fn marginalise_oldest(&mut self) {
        let n = self.frames.len();
        self.linearise(Selection::Oldest);
        // Landmarks anchored in the oldest frame go with it: eliminate them, then the frame.
        self.schur(0.0);
        let keep: Vec<usize> = (1..n).collect();
        let gdim = self.layout.dim();
        let (h, g) = schur_blocks_tail(&self.scratch.hs, &self.scratch.gs, &[0], &keep, gdim);
        let x0 = self.frames[1..].iter().map(Frame::lin_point).collect();
        self.prior = Some(Prior {
            frames: self.frames[1..].iter().map(|f| f.seq).collect(),
            x0,
            h,
            g0: g,
            // The calibration is kept, linearised here like the frames.
            calib: (gdim > 0).then_some(CalibPoint {
                layout: self.layout,
                x0: self.calib,
            }),
        });
        let old = self.frames[0].seq;
        self.reanchor(old);
        self.frames.remove(0);
        self.frames[0].preint = None;
        self.frames[0].info = Matrix15::zeros();
    }

    fn drop_second_newest(&mut self) -> Result<(), EstimatorError> {
        let n = self.frames.len();
        let gone = self.frames[n - 2].seq;
        let (a, b) = (
            self.frames[n - 2].preint.as_ref(),
            self.frames[n - 1].preint.as_ref(),
        );
        let merged = &mut self.scratch.merged;
        merged.clear();
        if let (Some(a), Some(b)) = (a, b) {
            merged.extend_from_slice(a.samples());
            merged.extend_from_slice(&b.samples()[1..]);
        }
        let (t_i, bias) = (self.frames[n - 3].t_ns, self.frames[n - 3].bias);
        let t_j = self.frames[n - 1].t_ns;
        let pre = Preintegration::new(merged, t_i, t_j, bias, self.imu_params)?;
        self.frames[n - 1].info = information(&pre);
        self.frames[n - 1].preint = Some(pre);
        if let Some(p) = &mut self.prior {
            p.marginalise_frame(gone);
        }
        self.reanchor(gone);
        self.frames.remove(n - 2);
        Ok(())
    }

    /// After frame `gone` left the window: its observations go, and landmarks anchored in it
    /// move to their next cam0 observation (depth carried over) or are removed.
    fn reanchor(&mut self, gone: u64) {
        let mut k = 0;
        while k < self.landmarks.len() {
            let l = &self.landmarks[k];
            let keep = if l.anchor == gone {
                self.move_anchor(k)
            } else {
                self.landmarks[k].obs.retain(|o| o.frame != gone);
                true
            };
            if keep {
                k += 1;
            } else {
                let id = self.landmarks[k].id;
                self.index.remove(&id);
                self.landmarks.swap_remove(k);
                if let Some(moved) = self.landmarks.get(k) {
                    self.index.insert(moved.id, k);
                }
            }
        }
    }

    fn move_anchor(&mut self, k: usize) -> bool {
        let l = &self.landmarks[k];
        let gone = l.anchor;
        let Some(next) = l
            .obs
            .iter()
            .filter(|o| o.cam == 0 && o.frame != gone)
            .min_by_key(|o| o.frame)
            .copied()
        else {
            return false;
        };
        let Some(slot) = self.slot(next.frame) else {
            return false;
        };
        // Carry the depth over through the world point (the old anchor is still in the window).
        let rho = match self.slot(gone) {
            Some(a) if l.rho.is_finite() => {
                let t_w_ca = self.frames[a].state.pose() * self.rig.t_b_c0;
                let bearing = bearing_at_stamp(l, self.td_shift().map(|t| t - self.frames[a].td()));
                let p_w = t_w_ca * nalgebra::Point3::from(bearing / l.rho);
                let t_w_c = self.frames[slot].state.pose() * self.rig.t_b_c0;
                let p_c = t_w_c.inverse_transform_point(&p_w);
                (p_c.z > self.params.min_depth_m).then(|| 1.0 / p_c.z)
            }
            _ => None,
        };
        let l = &mut self.landmarks[k];
        l.anchor = next.frame;
        l.bearing = Vector3::new(next.xy.x, next.xy.y, 1.0);
        l.bearing_vel = next.vel;
        l.rho = rho.unwrap_or(f64::NAN);
        l.obs
            .retain(|o| o.frame != gone && !(o.frame == next.frame && o.cam == 0));
        true
    }

    /// Keeps the IMU history the window can still need (from the oldest frame).
    fn trim_imu(&mut self) {
        let keep_from = self.frames.first().map_or(i64::MIN, |f| {
            f.t_ns - (self.params.init_window_s * 2e9) as i64
        });
        let cut = self.imu.partition_point(|s| s.t_ns < keep_from);
        if cut > 1024 {
            self.imu.drain(..cut - 1);
        }
    }
}

/// Copies the lower triangle onto the upper one.
/// The first frame's prior: roll/pitch to `sigma_rp` (rad) about the world's horizontal axes,
/// yaw and position fixed (the gauge), velocity to `sigma_v` (m/s), gyro bias to `sigma_bg`
/// (rad/s), accelerometer bias to 0.2 m/s^2; in the frame's right-perturbed error state.
fn start_information(
    rotation: &UnitQuaternion<f64>,
    sigma_rp: f64,
    sigma_v: f64,
    sigma_bg: f64,
) -> Matrix15 {
    let mut info = Matrix15::zeros();
    let r = rotation.to_rotation_matrix().into_inner();
    let world_rot_info = Matrix3::from_diagonal(&Vector3::new(
        1.0 / (sigma_rp * sigma_rp),
        1.0 / (sigma_rp * sigma_rp),
        1e8,
    ));
    info.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(r.transpose() * world_rot_info * r));
    for (range, sigma) in [
        (3..6, 1e-4),
        (6..9, sigma_v),
        (9..12, sigma_bg),
        (12..15, 0.2),
    ] {
        for i in range {
            info[(i, i)] = 1.0 / (sigma * sigma);
        }
    }
    info
}

/// The newest frame's rotation.
fn frame_rotation(frames: &[Frame]) -> UnitQuaternion<f64> {
    frames.last().expect("non-empty window").state.rotation
}

/// Median image speed of a frame's tracked cam0 features, px/s (0 without any).
fn median_flow_px_s(ff: &FrameFeatures, focal_px: f64) -> f64 {
    let mut v: Vec<f64> = ff
        .obs
        .iter()
        .filter(|o| o.cam == 0 && o.track_len > 1)
        .map(|o| o.vx.hypot(o.vy) * focal_px)
        .collect();
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// A landmark's anchor bearing at its frame's time: moved by `td - td_k` (`td` the current
/// estimate, `td_k` the frame's shift) when the time offset is on.
fn bearing_at_stamp(l: &Landmark, td: Option<f64>) -> Vector3<f64> {
    match td {
        Some(td) => {
            let xy = shift_to_stamp(&l.bearing.xy(), &l.bearing_vel, td);
            Vector3::new(xy.x, xy.y, 1.0)
        }
        None => l.bearing,
    }
}

/// An observation at its frame's stamp (see [`bearing_at_stamp`]).
fn obs_at_stamp(o: &Obs, td: Option<f64>) -> Vector2<f64> {
    match td {
        Some(td) => shift_to_stamp(&o.xy, &o.vel, td),
        None => o.xy,
    }
}

/// The marginalisation prior's calibration rows: its global block and its coupling to the
/// frames (the lower triangle; `mirror_lower` completes it), and the gradient's global part.
fn add_prior_calib(
    prior: &Prior,
    grad: &DVector<f64>,
    frames: &[Frame],
    h: &mut DMatrix<f64>,
    g: &mut DVector<f64>,
    goff: usize,
) {
    let (cd, pk) = (prior.calib_dim(), prior.frames.len() * FRAME_DOF);
    let mut hb = h.view_mut((goff, goff), (cd, cd));
    hb += prior.h.view((pk, pk), (cd, cd));
    let mut gb = g.rows_mut(goff, cd);
    gb += grad.rows(pk, cd);
    for (bi, &fi) in prior.frames.iter().enumerate() {
        let si = frames
            .binary_search_by_key(&fi, |f| f.seq)
            .expect("window frame");
        let mut hb = h.view_mut((goff, si * FRAME_DOF), (cd, FRAME_DOF));
        hb += prior.h.view((pk, bi * FRAME_DOF), (cd, FRAME_DOF));
    }
}

/// One visual residual's calibration terms, Huber-weighted by `w`, into `rows`: the global
/// block, its coupling to the anchor and observing frames' poses (`poses`: their slots; `None`
/// in the anchor frame), the gradient; and the landmark's coupling `hlg`. `jg` holds `gdim`
/// columns (1, 6 or 7: fixed-size code for each).
fn accumulate_calib(
    rows: &mut CalibRows,
    (jg, gdim): (&GlobalJacobian, usize),
    w: f64,
    lin: &ReprojectionLinearisation,
    poses: Option<(usize, usize)>,
    hlg: &mut GlobalVector,
) {
    match gdim {
        1 => accumulate_fixed::<1>(rows, jg, w, lin, poses, hlg),
        6 => accumulate_fixed::<6>(rows, jg, w, lin, poses, hlg),
        _ => accumulate_fixed::<MAX_GLOBAL>(rows, jg, w, lin, poses, hlg),
    }
}

fn accumulate_fixed<const G: usize>(
    rows: &mut CalibRows,
    jg: &GlobalJacobian,
    w: f64,
    lin: &ReprojectionLinearisation,
    poses: Option<(usize, usize)>,
    hlg: &mut GlobalVector,
) {
    let j = jg.fixed_columns::<G>(0);
    let wjt = j.transpose() * w;
    let mut hgg = rows.hgg.fixed_view_mut::<G, G>(0, 0);
    hgg += wjt * j;
    let mut gg = rows.gg.fixed_rows_mut::<G>(0);
    gg += wjt * lin.residual;
    let mut hl = hlg.fixed_rows_mut::<G>(0);
    hl += wjt * lin.d_rho;
    if let Some((a, t)) = poses {
        let mut ra = rows.per_slot[a].fixed_rows_mut::<G>(0);
        ra += wjt * lin.d_anchor;
        let mut rt = rows.per_slot[t].fixed_rows_mut::<G>(0);
        rt += wjt * lin.d_target;
    }
}

/// The landmarks' elimination from the calibration rows of `scratch.hs`, `scratch.gs` (damped as
/// in `schur`): `H_gg -= hlg hlg^T / hll`, `H_gp -= hlg hpl^T / hll`, `g_g -= hlg gl / hll`.
fn schur_calib(sc: &mut Scratch, lambda: f64, gdim: usize) {
    let goff = sc.hs.nrows() - gdim;
    sc.calib_rows.clear(goff / FRAME_DOF);
    match gdim {
        1 => schur_calib_fixed::<1>(sc, lambda),
        6 => schur_calib_fixed::<6>(sc, lambda),
        _ => schur_calib_fixed::<MAX_GLOBAL>(sc, lambda),
    }
    sc.calib_rows.add_to(&mut sc.hs, &mut sc.gs, goff, gdim);
}

fn schur_calib_fixed<const G: usize>(sc: &mut Scratch, lambda: f64) {
    let rows = &mut sc.calib_rows;
    for (b, c) in sc.blocks.iter().zip(&sc.hlg) {
        let c = c.fixed_rows::<G>(0);
        let cs = c * (-1.0 / (b.hll * (1.0 + lambda) + 1e-9));
        let mut hgg = rows.hgg.fixed_view_mut::<G, G>(0, 0);
        hgg += cs * c.transpose();
        let mut gg = rows.gg.fixed_rows_mut::<G>(0);
        gg += cs * b.gl;
        for &(slot, v) in &sc.hpl[b.start..b.start + b.len] {
            let mut r = rows.per_slot[slot].fixed_rows_mut::<G>(0);
            r += cs * v.transpose();
        }
    }
}

fn mirror_lower(m: &mut DMatrix<f64>) {
    let n = m.nrows();
    for j in 0..n {
        for i in (j + 1)..n {
            m[(j, i)] = m[(i, j)];
        }
    }
}

/// Inverse of a preintegration's 15x15 covariance (symmetrised; a tiny ridge keeps it
/// invertible when a bias random walk is configured as 0).
fn information(pre: &Preintegration) -> Matrix15 {
    let c = pre.covariance();
    let sym = (c + c.transpose()) * 0.5 + Matrix15::identity() * 1e-15;
    match sym.cholesky() {
        Some(ch) => ch.inverse(),
        None => Matrix15::identity(),
    }
}
