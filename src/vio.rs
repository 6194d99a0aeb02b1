//! Visual-inertial odometry as one synchronous stage: front end + sliding-window estimator +
//! IMU-rate propagation, and a runner that replays an EuRoC folder through it.
//!
//! Frames can arrive before the IMU sample that closes their interval (the player delivers
//! events in time order, and the sample at or after a frame's time may come next): the frame's
//! features wait in `pending` until the IMU covers it, so the estimator never extrapolates.
//! With a camera-IMU time offset `td > 0` a frame needs IMU up to `stamp + td`, which may come
//! after the next frame: up to [`MAX_PENDING`] frames wait, in order.

use std::collections::VecDeque;

use std::path::Path;
use std::time::Instant;

use crate::calib::CameraCalibration;
use crate::dataset::player::{Event, Player, PlayerOptions};
use crate::dataset::{DatasetError, EurocSequence, Trajectory};
use crate::estimator::{EstimatorError, EstimatorOutput, EstimatorParams, Rig, SlidingWindow};
use crate::frontend::{FrontendError, RepeatGuard, Tracker, TrackerParams};
use crate::imu::{ImuPropagator, PreintegrationParams};
use crate::measurement::FrameFeatures;
use crate::types::{ImuSample, TimestampNs};

#[derive(Debug, thiserror::Error)]
pub enum VioError {
    #[error(transparent)]
    Frontend(#[from] FrontendError),
    #[error(transparent)]
    Estimator(#[from] EstimatorError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("{0}: {1}")]
    Sequence(String, &'static str),
}

/// Per-frame timings, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct FrameTimes {
    pub t_ns: TimestampNs,
    pub frontend_ms: f64,
    pub solve_ms: f64,
    pub marginalise_ms: f64,
    pub total_ms: f64,
    /// Levenberg-Marquardt iterations run.
    pub iterations: usize,
    /// The window's reprojection noise after the solve, px (`FrameTiming::residual_sigma_px`).
    pub residual_sigma_px: f64,
}

/// The estimator side of the odometry: the sliding window, frames waiting for their closing
/// IMU sample, and IMU-rate propagation from the latest estimate. [`Vio`] puts the front end in
/// front of it; the service's estimator thread drives it directly (`service::VioOdometry`).
pub struct VioCore {
    estimator: SlidingWindow,
    pending: VecDeque<FrameFeatures>,
    pending_spare: Vec<FrameFeatures>,
    propagator: Option<ImuPropagator>,
    gravity: nalgebra::Vector3<f64>,
    last: Option<EstimatorOutput>,
}

impl VioCore {
    pub fn new(params: EstimatorParams, rig: Rig, imu: PreintegrationParams) -> Self {
        VioCore {
            estimator: SlidingWindow::new(params, rig, imu),
            pending: VecDeque::with_capacity(MAX_PENDING),
            pending_spare: Vec::new(),
            propagator: None,
            gravity: imu.gravity,
            last: None,
        }
    }

    pub fn estimator(&self) -> &SlidingWindow {
        &self.estimator
    }

    pub fn estimator_mut(&mut self) -> &mut SlidingWindow {
        &mut self.estimator
    }

    /// One IMU sample: the estimate of a waiting frame this sample completes, and the IMU-rate
    /// propagated estimate (`optimised = false`; none until the first frame estimate).
    pub fn push_imu(
        &mut self,
        s: &ImuSample,
    ) -> Result<(Option<EstimatorOutput>, Option<EstimatorOutput>), EstimatorError> {
        self.estimator.push_imu(s);
        let mut frame = None;
        if self
            .pending
            .front()
            .is_some_and(|f| self.estimator.imu_covers(f.t_ns))
        {
            let f = self.pending.pop_front().expect("checked");
            frame = self.optimise(&f);
            self.pending_spare.push(f);
        }
        let propagated = match (&mut self.propagator, self.last) {
            (Some(p), Some(last)) => p.push(s).ok().flatten().map(|p| EstimatorOutput {
                t_ns: p.t_ns,
                state: p.state,
                angular_velocity: p.angular_velocity,
                resets: self.estimator.resets(),
                optimised: false,
                ..last
            }),
            _ => None,
        };
        Ok((frame.transpose()?, propagated))
    }

    /// One front-end frame: its estimate now when the IMU covers it, else after the IMU sample
    /// that does (from [`VioCore::push_imu`]).
    pub fn push_frame(
        &mut self,
        ff: &FrameFeatures,
    ) -> Result<Option<EstimatorOutput>, EstimatorError> {
        if self.pending.is_empty() && self.estimator.imu_covers(ff.t_ns) {
            return self.optimise(ff).transpose();
        }
        if self.pending.len() >= MAX_PENDING {
            tracing::debug!("vio: the oldest frame waiting for IMU was dropped");
            let old = self.pending.pop_front().expect("full");
            self.pending_spare.push(old);
        }
        let mut f = self.pending_spare.pop().unwrap_or_default();
        f.clone_from(ff);
        self.pending.push_back(f);
        Ok(None)
    }

    /// Whether a frame is waiting for IMU.
    pub fn has_pending(&self) -> bool {
        !self.pending.is_empty()
    }

    /// How many frames wait for IMU.
    pub fn pending_len(&self) -> usize {
        self.pending.len()
    }

    /// Drops the frames waiting for IMU stamped before `t_ns` (an IMU break: nothing links
    /// them to the window any more); returns how many.
    pub fn drop_pending_before(&mut self, t_ns: TimestampNs) -> usize {
        let mut n = 0;
        while self.pending.front().is_some_and(|f| f.t_ns < t_ns) {
            let f = self.pending.pop_front().expect("checked");
            self.pending_spare.push(f);
            n += 1;
        }
        n
    }

    fn optimise(&mut self, f: &FrameFeatures) -> Option<Result<EstimatorOutput, EstimatorError>> {
        let o = match self.estimator.push_frame(f) {
            Ok(Some(o)) => o,
            Ok(None) => return None,
            Err(e) => return Some(Err(e)),
        };
        match &mut self.propagator {
            Some(p) => {
                let _ = p.reset(o.t_ns, o.state, o.bias);
            }
            None => {
                self.propagator = ImuPropagator::new(o.t_ns, o.state, o.bias, self.gravity).ok();
            }
        }
        self.last = Some(o);
        Some(Ok(o))
    }
}

/// Frames that may wait for the IMU sample that closes them (a time offset of up to three frame
/// intervals); past that the oldest is dropped.
pub const MAX_PENDING: usize = 4;

/// The IMU noise model of a sequence: its `imu0/sensor.yaml` (read on its own when the folder
/// has no `imu0/data.csv`, as a camera-only folder for the MAVLink IMU), else EuRoC's
/// ADIS16448 figures (with a warning).
pub fn imu_params(seq: &EurocSequence) -> PreintegrationParams {
    let calib = seq
        .imu
        .as_ref()
        .and_then(|i| i.calib.clone())
        .or_else(|| {
            let yaml = seq.root.join("mav0/imu0/sensor.yaml");
            if seq.imu.is_some() || !yaml.is_file() {
                return None;
            }
            crate::dataset::sensor_yaml::SensorYaml::read(&yaml)
                .and_then(|y| y.imu())
                .inspect_err(|e| tracing::warn!("{e}"))
                .ok()
        })
        .unwrap_or_else(|| {
            tracing::warn!(
                "{}: no imu0/sensor.yaml; using EuRoC's ADIS16448 noise figures",
                seq.name
            );
            crate::calib::ImuCalibration::euroc_default()
        });
    PreintegrationParams::from_calibration(&calib)
}

/// The odometry stage: front end + [`VioCore`], synchronous.
pub struct Vio {
    tracker: Tracker,
    core: VioCore,
    features: FrameFeatures,
    /// Time and front-end time of the frames waiting in the core, in the same order.
    pending: VecDeque<(TimestampNs, f64)>,
    last_times: FrameTimes,
    repeat: RepeatGuard,
    /// Frames skipped as byte-identical repeats of a moving cam0 image (`RepeatGuard`).
    repeated: u64,
    focal_px: f64,
}

impl Vio {
    pub fn new(
        tracker_params: TrackerParams,
        estimator_params: EstimatorParams,
        cam0: &CameraCalibration,
        cam1: Option<&CameraCalibration>,
        imu: PreintegrationParams,
    ) -> Self {
        let mut tp = tracker_params;
        tp.stereo &= cam1.is_some();
        let cam1 = cam1.filter(|_| tp.stereo);
        Vio {
            tracker: Tracker::new(tp, cam0, cam1),
            core: VioCore::new(estimator_params, Rig::from_calibration(cam0, cam1), imu),
            features: FrameFeatures::default(),
            pending: VecDeque::with_capacity(MAX_PENDING),
            last_times: FrameTimes::default(),
            repeat: RepeatGuard::default(),
            repeated: 0,
            focal_px: 0.5 * (cam0.intrinsics.fx + cam0.intrinsics.fy),
        }
    }

    pub fn with_gpu(mut self, ctx: crate::gpu::GpuContext) -> Self {
        self.tracker = self.tracker.with_gpu(ctx);
        self
    }

    /// Frames skipped so far as byte-identical repeats of the previous cam0 image.
    pub fn frames_repeated(&self) -> u64 {
        self.repeated
    }

    pub fn estimator(&self) -> &SlidingWindow {
        self.core.estimator()
    }

    pub fn estimator_mut(&mut self) -> &mut SlidingWindow {
        self.core.estimator_mut()
    }

    /// Timings of the last frame the estimator processed.
    pub fn last_times(&self) -> FrameTimes {
        self.last_times
    }

    /// Feeds one IMU sample: returns the estimate of a pending frame this sample completes, and
    /// the IMU-rate propagated estimate.
    pub fn push_imu(
        &mut self,
        s: &ImuSample,
    ) -> Result<(Option<EstimatorOutput>, Option<EstimatorOutput>), VioError> {
        let before = self.core.pending_len();
        let (frame, propagated) = self.core.push_imu(s)?;
        if self.core.pending_len() < before
            && let Some((t_ns, frontend_ms)) = self.pending.pop_front()
        {
            self.record_times(t_ns, frontend_ms);
        }
        Ok((frame, propagated))
    }

    /// Feeds one camera frame (8-bit images, cam1 for stereo). Returns the estimate now when
    /// the IMU already covers the frame, otherwise after the IMU sample that does.
    pub fn push_frame(
        &mut self,
        t_ns: TimestampNs,
        left: &[u8],
        right: Option<&[u8]>,
    ) -> Result<Option<EstimatorOutput>, VioError> {
        if self.repeat.is_frozen(left, &self.features, self.focal_px) {
            if self.repeated == 0 {
                tracing::warn!(
                    "vio: frame at {t_ns} ns repeats the previous, moving image byte for \
                     byte (a stalled camera driver?): skipped, as every such repeat will be"
                );
            }
            self.repeated += 1;
            return Ok(None);
        }
        let start = Instant::now();
        self.tracker
            .process(t_ns, left, right, &mut self.features)?;
        let frontend_ms = start.elapsed().as_secs_f64() * 1e3;
        let before = self.core.pending_len();
        let out = self.core.push_frame(&self.features)?;
        match self.core.pending_len() {
            0 => self.record_times(t_ns, frontend_ms),
            after => {
                if after == before {
                    // The core dropped its oldest waiting frame.
                    self.pending.pop_front();
                }
                self.pending.push_back((t_ns, frontend_ms));
            }
        }
        Ok(out)
    }

    fn record_times(&mut self, t_ns: TimestampNs, frontend_ms: f64) {
        let t = self.core.estimator().timing();
        self.last_times = FrameTimes {
            t_ns,
            frontend_ms,
            solve_ms: t.solve_ms,
            marginalise_ms: t.marginalise_ms,
            total_ms: frontend_ms + t.solve_ms + t.marginalise_ms,
            iterations: t.iterations,
            residual_sigma_px: t.residual_sigma_px,
        };
    }
}

/// What a replay of one sequence produced.
#[derive(Debug, Clone, Default)]
pub struct RunResult {
    pub frames: usize,
    pub trajectory: Trajectory,
    pub imu_rate: Trajectory,
    pub times: Vec<FrameTimes>,
    pub outputs: Vec<EstimatorOutput>,
    pub resets: u32,
    /// Frames skipped as repeats of the previous image ([`RepeatGuard`]).
    pub frames_repeated: u64,
    pub initialised_after_s: Option<f64>,
    /// The online calibration's final estimate (all `None` when it is off).
    pub calibration: crate::estimator::CalibEstimate,
}

/// How to replay.
#[derive(Debug, Clone, Copy)]
pub struct RunOptions {
    pub tracker: TrackerParams,
    pub estimator: EstimatorParams,
    pub max_frames: Option<usize>,
}

/// Replays `seq` through the odometry as fast as possible (deterministic: one thread of
/// control, the front end's own parallelism aside). `progress` is called after every frame
/// with (frames done, frames total).
pub fn run_sequence(
    seq: &EurocSequence,
    opts: &RunOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<RunResult, VioError> {
    let cam0 = seq
        .cam0
        .as_ref()
        .ok_or_else(|| VioError::Sequence(seq.name.clone(), "no cam0"))?;
    if seq.imu.is_none() {
        return Err(VioError::Sequence(
            seq.name.clone(),
            "no imu0 (the estimator needs it)",
        ));
    }
    let stereo = opts.tracker.stereo && !opts.estimator.mono && !seq.stereo_pairs.is_empty();
    let mut tp = opts.tracker;
    tp.stereo = stereo;
    let cam1 = seq.cam1.as_ref().map(|c| &c.calib).filter(|_| stereo);
    let mut vio = Vio::new(tp, opts.estimator, &cam0.calib, cam1, imu_params(seq));
    let player = Player::new(
        seq,
        PlayerOptions {
            speed: 0.0,
            stereo,
            load_images: true,
        },
    );
    let total = opts
        .max_frames
        .map_or(player.frame_count(), |m| m.min(player.frame_count()));
    let mut res = RunResult::default();
    let record = |res: &mut RunResult, o: EstimatorOutput, times: FrameTimes| {
        res.trajectory.push(o.t_ns, o.state.pose());
        res.outputs.push(o);
        res.times.push(times);
    };
    for ev in player {
        match ev? {
            Event::Imu(s) => {
                let (out, prop) = vio.push_imu(&s)?;
                if let Some(o) = out {
                    record(&mut res, o, vio.last_times());
                }
                if let Some(p) = prop {
                    res.imu_rate.push(p.t_ns, p.state.pose());
                }
            }
            Event::Frame(f) => {
                if res.frames >= total {
                    break;
                }
                res.frames += 1;
                let right = f.cam1.as_ref().map(|i| i.as_raw().as_slice());
                if let Some(o) = vio.push_frame(f.t_ns, f.cam0.as_raw(), right)? {
                    record(&mut res, o, vio.last_times());
                }
                progress(res.frames, total);
            }
        }
    }
    res.resets = vio.estimator().resets();
    res.frames_repeated = vio.frames_repeated();
    res.initialised_after_s = vio.estimator().initialised_after_s();
    res.calibration = vio.estimator().calibration();
    Ok(res)
}

/// Writes `timing.csv` (one row per estimated frame).
pub fn write_timing(path: &Path, times: &[FrameTimes]) -> Result<(), DatasetError> {
    let io = |err: std::io::Error| DatasetError::Io {
        path: path.to_path_buf(),
        err,
    };
    let mut w = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    use std::io::Write as _;
    writeln!(
        w,
        "timestamp_ns,frontend_ms,solve_ms,marginalise_ms,total_ms,iterations,residual_sigma_px"
    )
    .map_err(io)?;
    for t in times {
        writeln!(
            w,
            "{},{:.4},{:.4},{:.4},{:.4},{},{:.4}",
            t.t_ns,
            t.frontend_ms,
            t.solve_ms,
            t.marginalise_ms,
            t.total_ms,
            t.iterations,
            t.residual_sigma_px
        )
        .map_err(io)?;
    }
    w.flush().map_err(io)
}
