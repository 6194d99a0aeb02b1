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
//! unobservable. On 13 flights it changed stereo ATE by at most 0.01 cm, made 8 of 13 monocular
//! runs worse (vicon-easy 2.05 -> 3.32 cm) and cost 16 % more estimator time, hence off.

use std::collections::HashMap;
use std::time::Instant;

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Matrix6, SMatrix, UnitQuaternion, Vector2, Vector3,
    Vector6,
};

use super::cholesky::DenseCholesky;
use super::online_calib::{
    CalibEstimate, CalibLayout, CalibPoint, CalibState, GlobalJacobian, GlobalVector, MAX_GLOBAL,
    add_priors,
};
use super::output::EstimatorOutput;
use super::params::EstimatorParams;
use super::prior::{
    FRAME_DOF, LinPoint, Matrix15, Prior, Vector15, ensure, ensure_len, schur_block_into,
};
use super::reprojection::{
    AnchoredCalib, AnchoredPoint, CameraExtrinsics, Matrix2x6, ReprojectionLinearisation,
    RobustLoss, shift_to_stamp,
};
use super::static_init::{StillnessParams, static_init};
use super::vi_align::{AlignFrame, AlignParams, Alignment, align};
use crate::measurement::FrameFeatures;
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
    /// With first-estimate Jacobians: the state its factors are linearised at, fixed when the
    /// frame entered a marginalisation prior (the prior's `x0` for it).
    fej: Option<LinPoint>,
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

    /// Where the factors' Jacobians by this frame are evaluated.
    fn jacobian_point(&self) -> LinPoint {
        self.fej.unwrap_or_else(|| self.lin_point())
    }

    /// The state part of [`Frame::jacobian_point`].
    fn jacobian_state(&self) -> &NavState {
        self.fej.as_ref().map_or(&self.state, |l| &l.state)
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
    /// One landmark's pose-landmark columns by window slot, and the slots it touched.
    per_slot: Vec<[f64; 6]>,
    touched: Vec<usize>,
    /// Window slot of a frame by `seq - frames[0].seq` (`u8::MAX`: not in the window).
    slot_of: Vec<u8>,
    rot_t: Vec<Matrix3<f64>>,
    /// With fixed linearisation points: the current rotations (`rot_t` then holds those of the
    /// Jacobians), and which slots have one.
    rot_t_now: Vec<Matrix3<f64>>,
    fixed: Vec<bool>,
    delta: Vec<f64>,
    chol: DenseCholesky,
    /// The kept observations' residual norms of the last outlier pass (whitened).
    residual_norms: Vec<f64>,
    dx: DVector<f64>,
    /// The prior's `H dx`, then its gradient `g0 + H dx`.
    prior_hdx: DVector<f64>,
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

/// The robust losses' scales for 95 % asymptotic efficiency under Gaussian noise, in sigmas
/// (`adaptive_robust_scale`).
const CAUCHY_K: f64 = 2.385;
const HUBER_K: f64 = 1.345;

/// Median radius of a 2-d standard Gaussian, `sqrt(2 ln 2)`.
const RAYLEIGH_MEDIAN: f64 = 1.177_410_022_515_474_8;

/// The standard deviation per axis of 2-d residuals from their norms (reordered): the median
/// norm over [`RAYLEIGH_MEDIAN`], which a minority of outliers hardly moves. NaN when empty.
fn noise_sigma(norms: &mut [f64]) -> f64 {
    if norms.is_empty() {
        return f64::NAN;
    }
    let mid = norms.len() / 2;
    let (_, m, _) = norms.select_nth_unstable_by(mid, f64::total_cmp);
    *m / RAYLEIGH_MEDIAN
}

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
        self.spare_obs.extend(self.landmarks.drain(..).map(|mut l| {
            l.obs.clear();
            l.obs
        }));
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
            fej: None,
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
                fej: None,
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
                    // Room for a cam0 and a cam1 observation in every frame of the window.
                    let obs = self
                        .spare_obs
                        .pop()
                        .unwrap_or_else(|| Vec::with_capacity(2 * (self.params.window_size + 1)));
                    self.landmarks.push(Landmark {
                        id: o.id,
                        anchor: seq,
                        bearing: Vector3::new(o.x, o.y, 1.0),
                        rho: f64::NAN,
                        obs,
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
        let (loss, delta) = self.loss();
        let sc = &mut self.scratch;
        ensure(&mut sc.h, dim, dim);
        // Every factor adds into the block lower triangle only (blocks (i, j), i >= j): the
        // rest of `h` is never read (see `schur`).
        let h = sc.h.as_mut_slice();
        for r in block_lower(dim) {
            h[r].fill(0.0);
        }
        ensure_len(&mut sc.g, dim);
        sc.g.fill(0.0);
        sc.blocks.clear();
        sc.hpl.clear();
        sc.hlg.clear();
        if gdim > 0 {
            sc.calib_rows.clear(n);
        }
        sc.per_slot.clear();
        sc.per_slot.resize(n, [0.0; 6]);
        sc.touched.clear();
        let first_seq = self.frames[0].seq;
        let span = (self.frames[n - 1].seq - first_seq) as usize + 1;
        let mut slots = std::mem::take(&mut sc.slot_of);
        slots.clear();
        slots.resize(span, u8::MAX);
        for (i, f) in self.frames.iter().enumerate() {
            slots[(f.seq - first_seq) as usize] = i as u8;
        }
        let slot_of = |seq: u64| -> Option<usize> {
            let i = seq.checked_sub(first_seq)? as usize;
            slots.get(i).filter(|&&s| s != u8::MAX).map(|&s| s as usize)
        };
        let mut cost = 0.0;

        // Prior.
        if let Some(prior) = &self.prior {
            let frames = &self.frames;
            let lookup = |seq: u64| prior_lin_point(frames, seq);
            prior.difference(lookup, &mut sc.dx);
            prior.calib_difference(&self.calib, &mut sc.dx);
            ensure_len(&mut sc.prior_hdx, sc.dx.len());
            sc.prior_hdx.gemv(1.0, &prior.h, &sc.dx, 0.0);
            cost += 2.0 * (prior.g0.dot(&sc.dx) + 0.5 * sc.dx.dot(&sc.prior_hdx));
            sc.prior_hdx += &prior.g0;
            let grad = &sc.prior_hdx;
            for (bi, &fi) in prior.frames.iter().enumerate() {
                let si = frames
                    .binary_search_by_key(&fi, |f| f.seq)
                    .expect("window frame");
                for (bj, &fj) in prior.frames.iter().enumerate() {
                    let sj = frames
                        .binary_search_by_key(&fj, |f| f.seq)
                        .expect("window frame");
                    if sj > si {
                        continue;
                    }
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
                add_prior_calib(prior, grad, frames, &mut sc.h, &mut sc.g, goff);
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
            let (r9, jac) = if fi.fej.is_some() || fj.fej.is_some() {
                let (li, lj) = (fi.jacobian_point(), fj.jacobian_point());
                let (_, jac) = pre.residual_with_jacobians(&li.state, &lj.state, &li.bias);
                (pre.residual(&fi.state, &fj.state, &fi.bias), jac)
            } else {
                pre.residual_with_jacobians(&fi.state, &fj.state, &fi.bias)
            };
            let r = imu_residual(&r9, fi, fj);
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
            let mut b = sc.h.fixed_view_mut::<15, 15>(oj, oi);
            b += jj.transpose() * wji;
            let mut b = sc.h.fixed_view_mut::<15, 15>(oj, oj);
            b += jj.transpose() * wjj;
            let mut gb = sc.g.fixed_rows_mut::<15>(oi);
            gb += wji.transpose() * r;
            let mut gb = sc.g.fixed_rows_mut::<15>(oj);
            gb += wjj.transpose() * r;
        }

        // Visual factors. Only the lower triangle of the pose-pose blocks is accumulated (the
        // Cholesky reads no more; `schur` completes the matrix when the marginalisation needs
        // it). The anchor's blocks are summed per landmark and added once.
        // With fixed linearisation points, `rot_t` and the positions below are the Jacobians'
        // and the residuals are recomputed at the current states where they differ.
        jacobian_rotations(&self.frames, &mut sc.rot_t);
        sc.fixed.clear();
        sc.fixed.extend(self.frames.iter().map(|f| f.fej.is_some()));
        let any_fixed = sc.fixed.contains(&true);
        if any_fixed {
            transposed_rotations(&self.frames, &mut sc.rot_t_now);
        }
        let jac_pos = |slot: usize| &self.frames[slot].jacobian_state().position;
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
        let h = sc.h.as_mut_slice();
        let g = sc.g.as_mut_slice();
        for (k, l) in self.landmarks.iter().enumerate() {
            if !l.ready() {
                continue;
            }
            if matches!(sel, Selection::Oldest) && l.anchor != oldest {
                continue;
            }
            let Some(a) = slot_of(l.anchor) else {
                continue;
            };
            let fa = &self.frames[a];
            let ra = sc.rot_t[a].transpose();
            let bearing = bearing_at_stamp(l, td.map(|t| t - fa.td()));
            let point = AnchoredPoint::new(&bearing, l.rho, &ra, jac_pos(a), &cam0);
            let point_now = if sc.fixed[a] {
                let ra_now = sc.rot_t_now[a].transpose();
                AnchoredPoint::new(&bearing, l.rho, &ra_now, &fa.state.position, &cam0)
            } else {
                point
            };
            let calib =
                (gdim > 0).then(|| AnchoredCalib::new(&bearing, &l.bearing_vel, l.rho, &ra, &cam0));
            let mut hlg = GlobalVector::zeros();
            let oa = a * FRAME_DOF;
            let mut hll = 0.0;
            let mut gl = 0.0;
            let mut touched = false;
            // The anchor's Jacobian is `M G` with `M` (2x3) the position part and
            // `G = [-R_a [P_ba]x, I]` the same for every observation: its pose-pose block,
            // gradient and pose-landmark column are `G^T S G`, `G^T u`, `G^T q` of the sums
            // `S = sum M^T M`, `u = sum M^T r`, `q = sum M^T j_rho`, formed once per landmark.
            let mut s_mm = Matrix3::zeros();
            let mut u = Vector3::zeros();
            let mut q = Vector3::zeros();
            let mut anchor_seen = false;
            for o in &l.obs {
                let Some(j) = slot_of(o.frame) else {
                    continue;
                };
                let target = (j != a).then(|| (&sc.rot_t[j], jac_pos(j)));
                let cam = if o.cam == 0 { &cam0 } else { &cam1 };
                let xy = obs_at_stamp(o, td.map(|t| t - self.frames[j].td()));
                let mut lin = point.observe(&xy, target, cam, scale);
                if lin.depth <= 1e-3 || !lin.residual.iter().all(|x| x.is_finite()) {
                    continue;
                }
                if sc.fixed[a] || sc.fixed[j] {
                    let now = (j != a).then(|| (&sc.rot_t_now[j], &self.frames[j].state.position));
                    let Some(r) = point_now.residual(&xy, now, cam, scale) else {
                        continue;
                    };
                    lin.residual = r;
                }
                let sq = lin.residual.norm_squared();
                cost += loss.cost(sq, delta);
                let w = loss.weight(sq, delta);
                // Whitened by the robust weight: J' = sqrt(w) J, r' = sqrt(w) r.
                let sw = w.sqrt();
                let r = [lin.residual.x * sw, lin.residual.y * sw];
                let jr = [lin.d_rho.x * sw, lin.d_rho.y * sw];
                hll += jr[0] * jr[0] + jr[1] * jr[1];
                gl += jr[0] * r[0] + jr[1] * r[1];
                touched = true;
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
                if target.is_none() {
                    continue;
                }
                anchor_seen = true;
                let ja = whitened_rows(&lin.d_anchor, sw);
                let jt = whitened_rows(&lin.d_target, sw);
                let ot = j * FRAME_DOF;
                let v = &mut sc.per_slot[j];
                if !sc.touched.contains(&j) {
                    sc.touched.push(j);
                }
                for c in 0..6 {
                    v[c] += jt[0][c] * jr[0] + jt[1][c] * jr[1];
                    g[ot + c] += jt[0][c] * r[0] + jt[1][c] * r[1];
                }
                for c in 0..3 {
                    let (m0, m1) = (ja[0][3 + c], ja[1][3 + c]);
                    u[c] += m0 * r[0] + m1 * r[1];
                    q[c] += m0 * jr[0] + m1 * jr[1];
                    for rr in 0..3 {
                        s_mm[(rr, c)] += ja[0][3 + rr] * m0 + ja[1][3 + rr] * m1;
                    }
                }
                add_outer(h, dim, ot, ot, &jt, &jt);
                if oa > ot {
                    add_outer(h, dim, oa, ot, &ja, &jt);
                } else {
                    add_outer(h, dim, ot, oa, &jt, &ja);
                }
            }
            if !touched {
                continue;
            }
            if anchor_seen {
                let k_t = point.ra_skew().transpose();
                let sk = s_mm * point.ra_skew();
                // G^T S G = [[K^T S K, -K^T S], [-S K, S]] with K = R_a [P_ba]x.
                let mut haa = Matrix6::zeros();
                haa.fixed_view_mut::<3, 3>(0, 0).copy_from(&(k_t * sk));
                haa.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-sk));
                haa.fixed_view_mut::<3, 3>(0, 3)
                    .copy_from(&(-sk.transpose()));
                haa.fixed_view_mut::<3, 3>(3, 3).copy_from(&s_mm);
                let (ku, kq) = (k_t * u, k_t * q);
                for c in 0..6 {
                    g[oa + c] += if c < 3 { -ku[c] } else { u[c - 3] };
                    let col = &mut h[(oa + c) * dim + oa..(oa + c) * dim + oa + 6];
                    for (x, y) in col.iter_mut().zip(haa.column(c).iter()) {
                        *x += y;
                    }
                }
                sc.per_slot[a] = [-kq[0], -kq[1], -kq[2], q[0], q[1], q[2]];
                sc.touched.push(a);
            }
            // Slot order is not needed: `schur` writes every pair into the lower triangle.
            let start = sc.hpl.len();
            for &slot in &sc.touched {
                let v = std::mem::replace(&mut sc.per_slot[slot], [0.0; 6]);
                sc.hpl.push((slot, Vector6::from(v)));
            }
            sc.touched.clear();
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
        sc.slot_of = slots;
        cost
    }

    /// The cost `linearise(Selection::All)` would return, without the linear system: for the
    /// last iteration's accept/reject test, whose system nobody solves.
    fn cost(&mut self) -> f64 {
        debug_assert_eq!(
            self.layout.dim(),
            0,
            "the calibration priors are not costed here"
        );
        let td = self.td_shift();
        let scale = residual_scale(&self.params, &self.rig);
        let (loss, delta) = self.loss();
        let mut cost = 0.0;
        if let Some(prior) = &self.prior {
            let frames = &self.frames;
            let lookup = |seq: u64| prior_lin_point(frames, seq);
            prior.difference(lookup, &mut self.scratch.dx);
            cost += 2.0 * prior.energy(&self.scratch.dx);
        }
        for j in 1..self.frames.len() {
            let (fi, fj) = (&self.frames[j - 1], &self.frames[j]);
            let pre = fj
                .preint
                .as_ref()
                .expect("every frame but the first has one");
            let r = imu_residual(&pre.residual(&fi.state, &fj.state, &fi.bias), fi, fj);
            cost += r.dot(&(fj.info * r));
        }
        let rot_t = &mut self.scratch.rot_t;
        transposed_rotations(&self.frames, rot_t);
        let cam0 = CameraExtrinsics::new(&self.rig.t_b_c0);
        let cam1 = CameraExtrinsics::new(&self.rig.t_b_c(1));
        for l in &self.landmarks {
            if !l.ready() {
                continue;
            }
            let Ok(a) = self.frames.binary_search_by_key(&l.anchor, |f| f.seq) else {
                continue;
            };
            let ra = rot_t[a].transpose();
            let fa = &self.frames[a];
            let bearing = bearing_at_stamp(l, td.map(|t| t - fa.td()));
            let point = AnchoredPoint::new(&bearing, l.rho, &ra, &fa.state.position, &cam0);
            for o in &l.obs {
                let Ok(j) = self.frames.binary_search_by_key(&o.frame, |f| f.seq) else {
                    continue;
                };
                let target = (j != a).then(|| (&rot_t[j], &self.frames[j].state.position));
                let cam = if o.cam == 0 { &cam0 } else { &cam1 };
                let xy = obs_at_stamp(o, td.map(|t| t - self.frames[j].td()));
                let Some(r) = point.residual(&xy, target, cam, scale) else {
                    continue;
                };
                cost += loss.cost(r.norm_squared(), delta);
            }
        }
        cost
    }

    /// Eliminates the landmarks (damped by `lambda`) into `scratch.hs`, `scratch.gs`. Only the
    /// lower triangle of `hs` is valid unless `full` (the marginalisation reads both).
    fn schur(&mut self, lambda: f64, full: bool) {
        let gdim = self.layout.dim();
        let sc = &mut self.scratch;
        let dim = sc.h.nrows();
        ensure(&mut sc.hs, dim, dim);
        let (h, hs) = (sc.h.as_slice(), sc.hs.as_mut_slice());
        for r in block_lower(dim) {
            hs[r.clone()].copy_from_slice(&h[r]);
        }
        ensure_len(&mut sc.gs, dim);
        sc.gs.copy_from(&sc.g);
        if lambda > 0.0 {
            for i in 0..dim {
                let d = sc.hs[(i, i)];
                sc.hs[(i, i)] = d + lambda * d.max(1e-6);
            }
        }
        let hs = sc.hs.as_mut_slice();
        let gs = sc.gs.as_mut_slice();
        for b in &sc.blocks {
            let hll = b.hll * (1.0 + lambda) + 1e-9;
            let inv = 1.0 / hll;
            let entries = &sc.hpl[b.start..b.start + b.len];
            // Each pair once, written into the lower triangle: block (max, min) gets
            // v_max v_min^T / hll.
            for (i1, &(s1, v1)) in entries.iter().enumerate() {
                let o1 = s1 * FRAME_DOF;
                let v1s = v1 * inv;
                for r in 0..6 {
                    gs[o1 + r] -= v1s[r] * b.gl;
                }
                for &(s2, v2) in &entries[..=i1] {
                    let (row, col, vr, vc) = if s1 >= s2 {
                        (o1, s2 * FRAME_DOF, v1s, v2)
                    } else {
                        (s2 * FRAME_DOF, o1, v2 * inv, v1)
                    };
                    for c in 0..6 {
                        let dst = &mut hs[(col + c) * dim + row..(col + c) * dim + row + 6];
                        let vcc = vc[c];
                        for r in 0..6 {
                            dst[r] -= vr[r] * vcc;
                        }
                    }
                }
            }
        }
        if !sc.hlg.is_empty() {
            schur_calib(sc, lambda, gdim);
        }
        if full {
            mirror_lower(&mut sc.hs);
        }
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
        self.schur(lambda, false);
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

    /// The reprojection loss of this solve: the configured one, except that Cauchy waits for a
    /// full window. Right after a (re)initialisation the states are rough and many residuals
    /// are large for that reason alone; a redescending loss would discount exactly the
    /// observations that have to pull the states in (a reset mid-flight in `tests/service.rs`
    /// left 0.6 m errors with Cauchy from the first frame, none with Huber until full).
    fn loss(&self) -> (RobustLoss, f64) {
        let (loss, scale) = match self.params.loss() {
            (RobustLoss::Cauchy, _) if self.frames.len() <= self.params.window_size => {
                (RobustLoss::Huber, self.params.huber_delta)
            }
            l => l,
        };
        // Never below the configured scale; above it when the tracks are noisier than that
        // scale was tuned for (0.1-0.4 px): the 95 %-efficiency constants times the noise.
        let sigma = self.timing.residual_sigma_px / self.params.pixel_sigma;
        if self.params.adaptive_robust_scale && sigma.is_finite() {
            let k = if loss == RobustLoss::Cauchy {
                CAUCHY_K
            } else {
                HUBER_K
            };
            return (loss, scale.max(k * sigma));
        }
        (loss, scale)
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
        let max_iterations = self.params.iterations();
        while iterations < max_iterations {
            iterations += 1;
            // The last iteration only needs the new cost: nothing solves its system (with
            // online calibration the full linearisation also costs its priors).
            let last = iterations == max_iterations && self.layout.dim() == 0;
            self.backup();
            let Some(norm) = self.step(lambda) else {
                self.restore();
                lambda *= 10.0;
                continue;
            };
            let new_cost = if last {
                self.cost()
            } else {
                self.linearise(Selection::All)
            };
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
                if !last {
                    cost = self.linearise(Selection::All);
                }
            }
            if self.params.max_solve_ms > 0.0
                && start.elapsed().as_secs_f64() * 1e3 > self.params.max_solve_ms
            {
                break;
            }
        }
        iterations
    }

    /// Marginal variances of the newest frame's rotation, position and velocity, from the
    /// last linearisation's system re-factored undamped (it was linearised at most one step
    /// before the final estimate). Never from the solve's damped factorisation: LM adds
    /// `lambda * H_ii` to every diagonal entry, and a frame's position entries (1e9-5e10, from
    /// its 50 ms IMU factors) dwarf the window's information along its rigid translation
    /// (1/sigma^2, about 4e3 after a minute's drift): even `lambda = 1e-5` added about a
    /// thousand times the information the window held along it. Reusing it made the
    /// position sigma sent to PX4 stay near 1 mm while the drift grew to cm: position NEES
    /// 4578 on the 0.3 px oracle, 29 undamped (BENCHMARKS, "consistency").
    fn newest_covariance(&mut self) {
        self.schur(0.0, false);
        let sc = &mut self.scratch;
        let dim = sc.hs.nrows();
        if sc.chol.factor(&sc.hs, dim).is_err() {
            self.newest_cov = [f64::NAN; 9];
            return;
        }
        // The newest frame is followed by the calibration states when there are any.
        let k = FRAME_DOF + self.layout.dim();
        let diag: [f64; FRAME_DOF + MAX_GLOBAL] = self.scratch.chol.trailing_inverse_diagonal(k);
        self.newest_cov.copy_from_slice(&diag[..9]);
    }

    /// Drops observations that reproject far from where they were seen, and landmarks that
    /// lost their depth.
    fn remove_outliers(&mut self) {
        // Compared on the residual's scale (normalised plane times `scale`).
        let scale = residual_scale(&self.params, &self.rig);
        let max = self.params.outlier_px / self.rig.focal_px * scale;
        let frames = &self.frames;
        let td = self.td_shift();
        let rot_t = &mut self.scratch.rot_t;
        transposed_rotations(frames, rot_t);
        let cam0 = CameraExtrinsics::new(&self.rig.t_b_c0);
        let cam1 = CameraExtrinsics::new(&self.rig.t_b_c(1));
        let norms = &mut self.scratch.residual_norms;
        norms.clear();
        for l in &mut self.landmarks {
            if !l.rho.is_finite() {
                continue;
            }
            let Ok(a) = frames.binary_search_by_key(&l.anchor, |f| f.seq) else {
                continue;
            };
            let fa = &frames[a];
            let bearing = bearing_at_stamp(l, td.map(|t| t - fa.td()));
            let ra = rot_t[a].transpose();
            let point = AnchoredPoint::new(&bearing, l.rho, &ra, &fa.state.position, &cam0);
            l.obs.retain(|o| {
                let Ok(j) = frames.binary_search_by_key(&o.frame, |f| f.seq) else {
                    return true;
                };
                let target = (j != a).then(|| (&rot_t[j], &frames[j].state.position));
                let cam = if o.cam == 0 { &cam0 } else { &cam1 };
                let xy = obs_at_stamp(o, td.map(|t| t - frames[j].td()));
                let Some(n) = point.residual(&xy, target, cam, scale).map(|r| r.norm()) else {
                    return false;
                };
                let keep = n <= max;
                if keep {
                    norms.push(n);
                }
                keep
            });
            let depth = 1.0 / l.rho;
            if depth < self.params.min_depth_m * 0.5 || depth > self.params.max_depth_m * 2.0 {
                l.rho = f64::NAN;
            }
        }
        self.timing.residual_sigma_px = noise_sigma(norms) * self.params.pixel_sigma;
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
        self.linearise(Selection::Oldest);
        // Landmarks anchored in the oldest frame go with it: eliminate them, then the frame.
        self.schur(0.0, true);
        // The new prior replaces the old one (which `hs` already holds), reusing its buffers.
        let mut prior = self.prior.take().unwrap_or_else(|| Prior {
            frames: Vec::new(),
            x0: Vec::new(),
            h: DMatrix::zeros(0, 0),
            g0: DVector::zeros(0),
            scratch: Default::default(),
            calib: None,
        });
        schur_block_into(&self.scratch.hs, &self.scratch.gs, 0, &mut prior.scratch);
        std::mem::swap(&mut prior.h, &mut prior.scratch.out_h);
        std::mem::swap(&mut prior.g0, &mut prior.scratch.out_g);
        prior.frames.clear();
        prior.frames.extend(self.frames[1..].iter().map(|f| f.seq));
        prior.x0.clear();
        prior
            .x0
            .extend(self.frames[1..].iter().map(Frame::jacobian_point));
        // The calibration is kept, linearised here like the frames.
        let gdim = self.layout.dim();
        prior.calib = (gdim > 0).then_some(CalibPoint {
            layout: self.layout,
            x0: self.calib,
        });
        if self.frames[1..].iter().any(|f| f.fej.is_some()) {
            // The Schur gradient is the prior's at the current states, `dx` from the fixed
            // points `x0`: the prior's own gradient there is `g0 + H dx`.
            let frames = &self.frames;
            let dx = &mut self.scratch.dx;
            prior.difference(|seq| prior_lin_point(frames, seq), dx);
            prior.calib_difference(&self.calib, dx);
            prior.g0.gemv(-1.0, &prior.h, dx, 1.0);
        }
        if self.params.first_estimate_jacobians {
            for f in &mut self.frames[1..] {
                f.fej.get_or_insert(LinPoint {
                    state: f.state,
                    bias: f.bias,
                });
            }
        }
        self.prior = Some(prior);
        let old = self.frames[0].seq;
        self.reanchor(old);
        let gone = self.frames.remove(0);
        self.recycle(gone.preint);
        let next = self.frames[0].preint.take();
        self.recycle(next);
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
        let needed = merged.len() + 2;
        let pre = Preintegration::with_buffer(
            sample_buffer(&mut self.spare_samples, &mut self.max_samples, needed),
            merged,
            t_i,
            t_j,
            bias,
            self.imu_params,
        )?;
        self.frames[n - 1].info = information(&pre);
        let old = self.frames[n - 1].preint.replace(pre);
        self.recycle(old);
        if let Some(p) = &mut self.prior {
            p.marginalise_frame(gone);
        }
        self.reanchor(gone);
        let f = self.frames.remove(n - 2);
        self.recycle(f.preint);
        Ok(())
    }

    fn recycle(&mut self, pre: Option<Preintegration>) {
        if let Some(p) = pre {
            self.spare_samples.push(p.into_buffer());
        }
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
                let mut l = self.landmarks.swap_remove(k);
                l.obs.clear();
                self.spare_obs.push(l.obs);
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

/// [`transposed_rotations`] at the frames' Jacobian points ([`Frame::jacobian_point`]).
fn jacobian_rotations(frames: &[Frame], out: &mut Vec<Matrix3<f64>>) {
    rotations_of(frames, Frame::jacobian_state, out);
}

/// `R_w_b^T` of every frame, in window order (the visual factors' per-frame rotations).
fn transposed_rotations(frames: &[Frame], out: &mut Vec<Matrix3<f64>>) {
    rotations_of(frames, |f| &f.state, out);
}

fn rotations_of(
    frames: &[Frame],
    state: impl Fn(&Frame) -> &NavState,
    out: &mut Vec<Matrix3<f64>>,
) {
    out.clear();
    out.extend(frames.iter().map(|f| {
        state(f)
            .rotation
            .to_rotation_matrix()
            .into_inner()
            .transpose()
    }));
}

/// The linearisation point of window frame `seq`, for the prior (which holds only window frames).
fn prior_lin_point(frames: &[Frame], seq: u64) -> LinPoint {
    let s = frames
        .binary_search_by_key(&seq, |f| f.seq)
        .expect("the prior only holds window frames");
    frames[s].lin_point()
}

/// The IMU factor's 15-vector: the preintegration residual `r9` and the bias random walks.
fn imu_residual(r9: &nalgebra::SVector<f64, 9>, fi: &Frame, fj: &Frame) -> Vector15 {
    let mut r = Vector15::zeros();
    r.fixed_rows_mut::<9>(0).copy_from(r9);
    r.fixed_rows_mut::<3>(9)
        .copy_from(&(fj.bias.gyro - fi.bias.gyro));
    r.fixed_rows_mut::<3>(12)
        .copy_from(&(fj.bias.accel - fi.bias.accel));
    r
}

/// The part of a column-major `dim x dim` system the factors write and the solver reads: per
/// column, from the top of its diagonal block down (the block lower triangle).
fn block_lower(dim: usize) -> impl Iterator<Item = std::ops::Range<usize>> {
    (0..dim).map(move |j| j * dim + j / FRAME_DOF * FRAME_DOF..(j + 1) * dim)
}

/// A recycled (or new) IMU sample buffer with room for `needed` samples and for the longest
/// preintegration so far.
fn sample_buffer(
    spare: &mut Vec<Vec<ImuSample>>,
    max_samples: &mut usize,
    needed: usize,
) -> Vec<ImuSample> {
    *max_samples = (*max_samples).max(needed);
    let mut b = spare.pop().unwrap_or_default();
    b.clear();
    b.reserve(*max_samples);
    b
}

/// The rows of a 2x6 Jacobian scaled by `s`.
#[inline(always)]
fn whitened_rows(j: &Matrix2x6, s: f64) -> [[f64; 6]; 2] {
    let mut out = [[0.0; 6]; 2];
    for c in 0..6 {
        out[0][c] = j[(0, c)] * s;
        out[1][c] = j[(1, c)] * s;
    }
    out
}

/// `H[row.., col..] += a^T b` for 2x6 `a` (rows) and `b` (columns) into the column-major `h`
/// of side `dim`.
#[inline(always)]
fn add_outer(
    h: &mut [f64],
    dim: usize,
    row: usize,
    col: usize,
    a: &[[f64; 6]; 2],
    b: &[[f64; 6]; 2],
) {
    for c in 0..6 {
        let dst = &mut h[(col + c) * dim + row..(col + c) * dim + row + 6];
        let (b0, b1) = (b[0][c], b[1][c]);
        for r in 0..6 {
            dst[r] += a[0][r] * b0 + a[1][r] * b1;
        }
    }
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

/// One visual residual's calibration terms, weighted by the robust loss's `w`, into `rows`: the global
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
    let s = m.as_mut_slice();
    for j in 0..n {
        for i in (j + 1)..n {
            s[i * n + j] = s[j * n + i];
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

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    /// A four-frame window with a prior on its first frame, IMU factors and stereo landmarks
    /// (a few observations far off, so that the robust loss's outer branch is exercised).
    fn window() -> SlidingWindow {
        window_with(RobustLoss::Auto)
    }

    fn window_with(robust_loss: RobustLoss) -> SlidingWindow {
        let r_b_c = UnitQuaternion::from_euler_angles(-std::f64::consts::FRAC_PI_2, 0.0, -1.5);
        let t_b_c0 = Isometry3::from_parts(Translation3::new(0.05, 0.02, -0.01), r_b_c);
        let rig = Rig {
            t_b_c0,
            t_b_c1: Some(t_b_c0 * Isometry3::translation(0.11, 0.0, 0.0)),
            focal_px: 450.0,
        };
        let mut w = SlidingWindow::new(
            EstimatorParams {
                robust_loss,
                // Its four frames are a full window (Cauchy applies from a full window on).
                window_size: 3,
                // Away from the fixture's ~0.9-sigma residuals: central differences straddling
                // Huber's kink (where its second derivative jumps) are off by ~h |J|^2 / 4.
                huber_delta: 2.0,
                ..EstimatorParams::default()
            },
            rig,
            PreintegrationParams::default(),
        );
        for k in 0..=40 {
            let t = k as f64 * 0.005;
            w.imu.push(ImuSample {
                t_ns: (t * 1e9) as i64,
                gyro: Vector3::new(0.1, -0.05, 0.2 + t),
                accel: Vector3::new(0.3, 0.1 - t, 9.7),
            });
        }
        let bias = ImuBias {
            gyro: Vector3::new(0.01, -0.02, 0.005),
            accel: Vector3::new(0.05, 0.02, -0.03),
        };
        for k in 0..4u64 {
            let t_ns = (k as i64) * 50_000_000;
            let state = NavState {
                rotation: UnitQuaternion::from_euler_angles(
                    0.02 * k as f64,
                    -0.01,
                    0.05 * k as f64,
                ),
                position: Vector3::new(0.1 * k as f64, 0.02 * k as f64, 1.0),
                velocity: Vector3::new(1.9, 0.5, 0.1),
            };
            let preint = (k > 0).then(|| {
                Preintegration::new(&w.imu, t_ns - 50_000_000, t_ns, bias, w.imu_params).unwrap()
            });
            let info = preint.as_ref().map_or(Matrix15::zeros(), information);
            w.frames.push(Frame {
                seq: k * 3,
                t_ns,
                state,
                bias,
                preint,
                info,
                td_ns: 0,
                fej: None,
            });
        }
        let x0 = w.frames[0].lin_point();
        let mut info = Matrix15::identity() * 50.0;
        info[(3, 4)] = 10.0;
        info[(4, 3)] = 10.0;
        let mut prior = Prior::on_frame(0, x0, info);
        prior.g0 = DVector::from_fn(FRAME_DOF, |i, _| 0.3 * (i as f64 - 7.0));
        w.prior = Some(prior);
        for i in 0..40 {
            let p_w = Vector3::new(
                3.0 + (i % 5) as f64,
                -2.0 + 0.37 * (i % 11) as f64,
                0.2 + 0.29 * (i % 7) as f64,
            );
            let anchor = i % 2;
            let seen = |f: &Frame, cam: u8| {
                let t = f.state.pose() * w.rig.t_b_c(cam);
                let p = t.inverse_transform_point(&p_w.into());
                Vector2::new(p.x / p.z, p.y / p.z)
            };
            let a = &w.frames[anchor];
            let xy = seen(a, 0);
            let depth = (a.state.pose() * w.rig.t_b_c0)
                .inverse_transform_point(&p_w.into())
                .z;
            let mut obs = vec![];
            for (j, f) in w.frames.iter().enumerate().skip(anchor) {
                for cam in 0..2u8 {
                    if j == anchor && cam == 0 {
                        continue;
                    }
                    // Mostly pixel-level noise; every seventh observation 20 px off.
                    let off = if (i + j) % 7 == 0 { 0.045 } else { 0.002 };
                    let n = Vector2::new(off * ((i * 3 + j) % 5) as f64 / 4.0, -off * 0.5);
                    obs.push(Obs {
                        frame: f.seq,
                        cam,
                        xy: seen(f, cam) + n,
                        vel: Vector2::zeros(),
                    });
                }
            }
            w.landmarks.push(Landmark {
                id: i as u64,
                anchor: w.frames[anchor].seq,
                bearing: Vector3::new(xy.x, xy.y, 1.0),
                rho: 1.0 / depth * 1.05,
                obs,
                bearing_vel: Vector2::zeros(),
                last_seq: 0,
                last_u: Vector2::zeros(),
                last_valid: false,
                first_fix: None,
            });
        }
        w
    }

    fn perturb(w: &mut SlidingWindow, slot: usize, dof: usize, h: f64) {
        let f = &mut w.frames[slot];
        let mut d = Vector15::zeros();
        d[dof] = h;
        f.state.rotation *= so3::exp(&Vector3::new(d[0], d[1], d[2]));
        f.state.position += Vector3::new(d[3], d[4], d[5]);
        f.state.velocity += Vector3::new(d[6], d[7], d[8]);
    }

    /// Cauchy waits for a full window; until then the solve uses Huber.
    #[test]
    fn cauchy_starts_with_a_full_window() {
        let mut w = window_with(RobustLoss::Cauchy);
        assert_eq!(w.loss().0, RobustLoss::Cauchy);
        w.params.window_size = w.frames.len();
        assert_eq!(w.loss(), (RobustLoss::Huber, w.params.huber_delta));
    }

    #[test]
    fn cost_alone_equals_the_linearisation_cost() {
        let mut w = window();
        let full = w.linearise(Selection::All);
        let alone = w.cost();
        assert!(full > 0.0);
        assert!((full - alone).abs() <= 1e-12 * full, "{full} vs {alone}");
    }

    /// The assembled gradient (`g`, and each landmark's `gl`) is half the derivative of the cost,
    /// by central differences over every frame's rotation, position and velocity and every
    /// landmark's inverse depth: this checks the accumulation of all factors into the system.
    #[test]
    fn assembled_gradient_matches_central_differences_of_the_cost() {
        for loss in [RobustLoss::Huber, RobustLoss::Cauchy] {
            gradient_matches_central_differences(loss);
        }
    }

    fn gradient_matches_central_differences(loss: RobustLoss) {
        let window = || window_with(loss);
        let mut w = window();
        assert_eq!(w.loss().0, loss, "the fixture must exercise {loss:?}");
        w.linearise(Selection::All);
        let g = w.scratch.g.clone();
        let h = 1e-6;
        for slot in 0..w.frames.len() {
            for dof in 0..9 {
                let mut wp = window();
                perturb(&mut wp, slot, dof, h);
                let mut wm = window();
                perturb(&mut wm, slot, dof, -h);
                let fd = (wp.cost() - wm.cost()) / (2.0 * h) * 0.5;
                let an = g[slot * FRAME_DOF + dof];
                assert!(
                    (fd - an).abs() <= 1e-4 * an.abs().max(1.0),
                    "frame {slot} dof {dof}: analytic {an} vs numeric {fd}"
                );
            }
        }
        let blocks = w.scratch.blocks.clone();
        assert!(blocks.len() >= 30);
        for b in blocks {
            let mut wp = window();
            wp.landmarks[b.landmark].rho += h;
            let mut wm = window();
            wm.landmarks[b.landmark].rho -= h;
            let fd = (wp.cost() - wm.cost()) / (2.0 * h) * 0.5;
            assert!(
                (fd - b.gl).abs() <= 1e-4 * b.gl.abs().max(1.0),
                "landmark {}: analytic {} vs numeric {fd}",
                b.landmark,
                b.gl
            );
        }
    }

    /// Every visual residual, whitened by the robust loss's weights `w` (computed here when empty), in
    /// the order `linearise` visits them.
    fn visual_residuals(w: &SlidingWindow, weights: &mut Vec<f64>) -> Vec<Vector2<f64>> {
        let scale = residual_scale(&w.params, &w.rig);
        let (cam0, cam1) = (
            CameraExtrinsics::new(&w.rig.t_b_c0),
            CameraExtrinsics::new(&w.rig.t_b_c(1)),
        );
        let rot_t: Vec<Matrix3<f64>> = w
            .frames
            .iter()
            .map(|f| {
                f.state
                    .rotation
                    .to_rotation_matrix()
                    .into_inner()
                    .transpose()
            })
            .collect();
        let fill = weights.is_empty();
        let mut out = vec![];
        for l in &w.landmarks {
            let a = w.slot(l.anchor).unwrap();
            let ra = rot_t[a].transpose();
            let point =
                AnchoredPoint::new(&l.bearing, l.rho, &ra, &w.frames[a].state.position, &cam0);
            for o in &l.obs {
                let j = w.slot(o.frame).unwrap();
                let target = (j != a).then(|| (&rot_t[j], &w.frames[j].state.position));
                let cam = if o.cam == 0 { &cam0 } else { &cam1 };
                let r = point.residual(&o.xy, target, cam, scale).unwrap();
                if fill {
                    let (loss, delta) = w.loss();
                    weights.push(loss.weight(r.norm_squared(), delta));
                }
                out.push(r * weights[out.len()].sqrt());
            }
        }
        out
    }

    /// The visual part of the assembled system (the pose-pose blocks, each landmark's
    /// pose-landmark columns and `hll`) equals `J^T W J` with `J` from central differences of
    /// the whitened residuals.
    #[test]
    fn assembled_visual_system_matches_numeric_jacobians() {
        for loss in [RobustLoss::Huber, RobustLoss::Cauchy] {
            visual_system_matches_numeric_jacobians(loss);
        }
    }

    fn visual_system_matches_numeric_jacobians(loss: RobustLoss) {
        let window = || window_with(loss);
        let mut w = window();
        w.linearise(Selection::All);
        let h_all = w.scratch.h.clone();
        let blocks = w.scratch.blocks.clone();
        let hpl = w.scratch.hpl.clone();
        let mut no_vis = window();
        no_vis.landmarks.clear();
        no_vis.linearise(Selection::All);
        let mut weights = vec![];
        visual_residuals(&w, &mut weights);
        let h = 1e-6;
        let n = w.frames.len();
        // Numeric Jacobian columns: pose dofs (slot, 0..6), then each landmark's rho.
        let mut cols: Vec<Vec<Vector2<f64>>> = vec![];
        for slot in 0..n {
            for dof in 0..6 {
                let (mut wp, mut wm) = (window(), window());
                perturb(&mut wp, slot, dof, h);
                perturb(&mut wm, slot, dof, -h);
                let (rp, rm) = (
                    visual_residuals(&wp, &mut weights),
                    visual_residuals(&wm, &mut weights),
                );
                cols.push(
                    rp.iter()
                        .zip(&rm)
                        .map(|(p, m)| (p - m) / (2.0 * h))
                        .collect(),
                );
            }
        }
        let dot = |a: &[Vector2<f64>], b: &[Vector2<f64>]| -> f64 {
            a.iter().zip(b).map(|(x, y)| x.dot(y)).sum()
        };
        // Relative to the visual blocks' own size (the IMU's information is far larger).
        let scale = (0..6 * n)
            .map(|p| dot(&cols[p], &cols[p]))
            .fold(0.0, f64::max);
        for p in 0..6 * n {
            for q in 0..=p {
                let (sp, dp, sq, dq) = (p / 6, p % 6, q / 6, q % 6);
                let (r, c) = (sp * FRAME_DOF + dp, sq * FRAME_DOF + dq);
                let an = h_all[(r, c)] - no_vis.scratch.h[(r, c)];
                let fd = dot(&cols[p], &cols[q]);
                assert!(
                    (an - fd).abs() <= 1e-5 * scale,
                    "H[{r},{c}]: analytic {an} vs numeric {fd}"
                );
            }
        }
        for b in &blocks {
            let (mut wp, mut wm) = (window(), window());
            wp.landmarks[b.landmark].rho += h;
            wm.landmarks[b.landmark].rho -= h;
            let (rp, rm) = (
                visual_residuals(&wp, &mut weights),
                visual_residuals(&wm, &mut weights),
            );
            let jr: Vec<Vector2<f64>> = rp
                .iter()
                .zip(&rm)
                .map(|(p, m)| (p - m) / (2.0 * h))
                .collect();
            let hll = dot(&jr, &jr);
            assert!(
                (b.hll - hll).abs() <= 1e-5 * hll.max(1.0),
                "hll {} vs {hll}",
                b.hll
            );
            for &(slot, v) in &hpl[b.start..b.start + b.len] {
                for d in 0..6 {
                    let fd = dot(&cols[slot * 6 + d], &jr);
                    assert!(
                        (v[d] - fd).abs() <= 1e-5 * hll.max(1.0).max(fd.abs()),
                        "landmark {} slot {slot} dof {d}: {} vs {fd}",
                        b.landmark,
                        v[d]
                    );
                }
            }
        }
    }

    /// The last linearisation's whole system, frames then one inverse depth per landmark
    /// block, undamped: `(H, -g)`.
    fn full_system(w: &SlidingWindow) -> (DMatrix<f64>, DVector<f64>) {
        let sc = &w.scratch;
        let np = sc.h.nrows();
        let nl = sc.blocks.len();
        let n = np + nl;
        let mut full = DMatrix::zeros(n, n);
        for r in block_lower(np) {
            for idx in r {
                let (i, j) = (idx % np, idx / np);
                full[(i, j)] = sc.h.as_slice()[idx];
                full[(j, i)] = sc.h.as_slice()[idx];
            }
        }
        let mut rhs = DVector::zeros(n);
        rhs.rows_mut(0, np).copy_from(&(-&sc.g));
        for (k, b) in sc.blocks.iter().enumerate() {
            full[(np + k, np + k)] = b.hll + 1e-9;
            rhs[np + k] = -b.gl;
            for &(s, v) in &sc.hpl[b.start..b.start + b.len] {
                for d in 0..6 {
                    full[(s * FRAME_DOF + d, np + k)] = v[d];
                    full[(np + k, s * FRAME_DOF + d)] = v[d];
                }
            }
        }
        (full, rhs)
    }

    /// The Schur-reduced solve equals the solve of the full system (poses and inverse depths)
    /// assembled densely from the same blocks (to 1e-5: the small window is poorly conditioned,
    /// the two factorisations round differently; an algebra error is off by order one).
    #[test]
    fn schur_step_equals_the_full_solve() {
        let mut w = window();
        w.linearise(Selection::All);
        let (full, rhs) = full_system(&w);
        let sc = &w.scratch;
        let np = sc.h.nrows();
        let x = full.cholesky().expect("positive definite").solve(&rhs);
        let rho0: Vec<f64> = sc
            .blocks
            .iter()
            .map(|b| w.landmarks[b.landmark].rho)
            .collect();
        let blocks = sc.blocks.clone();
        let before: Vec<Vector3<f64>> = w.frames.iter().map(|f| f.state.position).collect();
        w.step(0.0).expect("solvable");
        for (k, f) in w.frames.iter().enumerate() {
            let dp = f.state.position - before[k];
            let want = x.fixed_rows::<3>(k * FRAME_DOF + 3);
            assert!(
                (dp - want).norm() < 1e-5 * want.norm().max(1e-3),
                "frame {k}: {dp} vs {want}"
            );
        }
        for (k, b) in blocks.iter().enumerate() {
            let drho = w.landmarks[b.landmark].rho - rho0[k];
            assert!(
                (drho - x[np + k]).abs() < 1e-5 * x[np + k].abs().max(1e-3),
                "landmark {k}"
            );
        }
    }

    /// The covariance sent to PX4 is the newest frame's block of the undamped `H^-1`, whatever
    /// damping the last step was solved with (the damped factorisation, reused, kept the
    /// position sigma near 1 mm in flights that drifted by cm).
    #[test]
    fn newest_covariance_is_the_undamped_marginal() {
        let mut w = window();
        w.linearise(Selection::All);
        let (full, _) = full_system(&w);
        let cov = full.cholesky().expect("positive definite").inverse();
        let o = (w.frames.len() - 1) * FRAME_DOF;
        for lambda in [1e-4, 1e-2] {
            w.backup();
            w.step(lambda).expect("solvable");
            w.newest_covariance();
            for i in 0..9 {
                let want = cov[(o + i, o + i)];
                let got = w.newest_cov[i];
                assert!(
                    (got - want).abs() < 1e-5 * want,
                    "lambda {lambda}, component {i}: {got:e} vs {want:e}"
                );
            }
            w.restore();
        }
    }

    #[test]
    fn noise_sigma_recovers_a_gaussian_through_outliers() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let n = Normal::new(0.0, 0.4).unwrap();
        let mut norms: Vec<f64> = (0..4000)
            .map(|_| Vector2::new(n.sample(&mut rng), n.sample(&mut rng)).norm())
            .collect();
        // 10 % gross outliers move the median little.
        norms.extend((0..400).map(|k| 5.0 + k as f64 * 0.01));
        let s = noise_sigma(&mut norms);
        assert!((s - 0.4).abs() < 0.04, "{s}");
        assert!(noise_sigma(&mut []).is_nan());
    }

    /// The adaptive scale follows the measured noise upwards only, and only when enabled.
    #[test]
    fn adaptive_robust_scale_rises_with_the_noise() {
        let mut w = window_with(RobustLoss::Cauchy);
        w.params.cauchy_scale = 0.7;
        w.params.pixel_sigma = 0.5;
        let full = w.frames.len() > w.params.window_size;
        assert!(full, "the fixture's window is full (Cauchy applies)");
        w.timing.residual_sigma_px = 1.0; // 2 sigmas of `pixel_sigma`
        w.params.adaptive_robust_scale = false;
        assert_eq!(w.loss(), (RobustLoss::Cauchy, 0.7));
        w.params.adaptive_robust_scale = true;
        let (loss, scale) = w.loss();
        assert_eq!(loss, RobustLoss::Cauchy);
        assert!((scale - CAUCHY_K * 2.0).abs() < 1e-12, "{scale}");
        w.timing.residual_sigma_px = 0.05;
        assert_eq!(w.loss(), (RobustLoss::Cauchy, 0.7));
        w.timing.residual_sigma_px = f64::NAN;
        assert_eq!(w.loss(), (RobustLoss::Cauchy, 0.7));
        w.params.robust_loss = RobustLoss::Huber;
        w.params.huber_delta = 1.0;
        w.timing.residual_sigma_px = 1.0;
        let (loss, scale) = w.loss();
        assert_eq!(loss, RobustLoss::Huber);
        assert!((scale - HUBER_K * 2.0).abs() < 1e-12, "{scale}");
    }

    /// The fixture with every frame's linearisation point fixed at its state, weights 1 (so
    /// that two linearisations' information compares exactly); `moved`: then frames 1 and 2
    /// move by `dx` (returned stacked per frame, landmarks unmoved).
    fn fixed_window(moved: bool) -> (SlidingWindow, DVector<f64>) {
        let mut w = window_with(RobustLoss::Huber);
        w.params.huber_delta = 1e6;
        w.params.first_estimate_jacobians = true;
        for f in &mut w.frames {
            f.fej = Some(f.lin_point());
        }
        let mut dx = DVector::zeros(w.frames.len() * FRAME_DOF);
        if moved {
            for (slot, dof, h) in [(1, 0, 2e-4), (1, 4, 3e-4), (2, 2, -1e-4), (2, 3, 2e-4)] {
                perturb(&mut w, slot, dof, h);
                dx[slot * FRAME_DOF + dof] = h;
            }
            for (slot, dof, h) in [(2, 7, 5e-4), (1, 8, -2e-4)] {
                perturb(&mut w, slot, dof, h);
                dx[slot * FRAME_DOF + dof] = h;
            }
        }
        (w, dx)
    }

    /// Fixed points: the Jacobians (hence the information) stay those of the fixed states while
    /// the residuals, cost and gradient follow the current ones.
    #[test]
    fn fixed_linearisation_points_keep_the_jacobians_and_move_the_residuals() {
        let (mut a, _) = fixed_window(false);
        let (mut b, dx) = fixed_window(true);
        let ca = a.linearise(Selection::All);
        let cb = b.linearise(Selection::All);
        assert!(
            (cb - b.cost()).abs() <= 1e-12 * cb,
            "cost at the current states"
        );
        assert!(
            (cb - ca).abs() > 1e-6 * ca,
            "the cost must move: {ca} vs {cb}"
        );
        let (sa, sb) = (&mut a.scratch, &mut b.scratch);
        mirror_lower(&mut sa.h);
        mirror_lower(&mut sb.h);
        let scale = sa.h.amax();
        assert!(
            (&sa.h - &sb.h).amax() <= 1e-9 * scale,
            "information differs by {:e} (of {scale:e})",
            (&sa.h - &sb.h).amax()
        );
        assert_eq!(sa.blocks.len(), sb.blocks.len());
        for (ba, bb) in sa.blocks.iter().zip(&sb.blocks) {
            assert!((ba.hll - bb.hll).abs() <= 1e-9 * ba.hll);
        }
        for ((ka, va), (kb, vb)) in sa.hpl.iter().zip(&sb.hpl) {
            assert_eq!(ka, kb);
            assert!((va - vb).amax() <= 1e-9 * va.amax().max(1e-12));
        }
        // The gradient moves by the information times the step, to first order: poses...
        let want = &sa.g + &sa.h * &dx;
        let moved = (&want - &sa.g).norm();
        assert!(moved > 1e-6 * sa.g.norm(), "a step the test can see");
        let err = (&sb.g - &want).norm();
        assert!(
            err <= 1e-2 * moved,
            "pose gradient off by {err:e} of {moved:e}"
        );
        // ... and landmarks (their coupling with the moved poses).
        for (ba, bb) in sa.blocks.iter().zip(&sb.blocks) {
            let mut want = ba.gl;
            for (slot, v) in &sa.hpl[ba.start..ba.start + ba.len] {
                want += v.dot(&dx.fixed_rows::<6>(slot * FRAME_DOF));
            }
            let step = (want - ba.gl).abs();
            assert!((bb.gl - want).abs() <= 1e-2 * step + 1e-9 * ba.gl.abs());
        }
    }

    /// After marginalising with fixed points, the prior sits at those points (`x0`) and its
    /// gradient at the current states is the Schur complement's; a frame entering the prior
    /// for the first time gets its current state fixed.
    #[test]
    fn marginalising_at_fixed_points_keeps_the_current_gradient() {
        let (mut w, _) = fixed_window(true);
        let newest = w.frames.len() - 1;
        w.frames[newest].fej = None;
        let fixed: Vec<LinPoint> = w.frames[1..newest].iter().map(|f| f.fej.unwrap()).collect();
        let current = w.frames[newest].lin_point();
        w.linearise(Selection::Oldest);
        w.schur(0.0, true);
        let mut want = super::super::prior::SchurScratch::default();
        schur_block_into(&w.scratch.hs, &w.scratch.gs, 0, &mut want);
        w.marginalise_oldest();
        let p = w.prior.as_ref().expect("a prior");
        for (x0, f) in p.x0.iter().zip(&fixed) {
            assert_eq!(x0.state.position, f.state.position, "x0 at the fixed point");
        }
        let last = w.frames.last().unwrap();
        assert_eq!(last.fej.unwrap().state.position, current.state.position);
        let frames = &w.frames;
        let mut dx = DVector::zeros(0);
        p.difference(|seq| prior_lin_point(frames, seq), &mut dx);
        assert!(dx.norm() > 1e-5, "the moved frames are away from x0");
        let grad = &p.g0 + &p.h * &dx;
        let err = (&grad - &want.out_g).amax();
        assert!(
            err <= 1e-9 * want.out_g.amax(),
            "prior gradient off by {err:e}"
        );
    }
}
