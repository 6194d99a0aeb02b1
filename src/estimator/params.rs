//! The estimator's tuning, with the defaults `config.toml` documents.

use super::reprojection::RobustLoss;

/// Every knob of the sliding-window estimator: `[estimator]` in `config.toml`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorParams {
    /// Frames kept after marginalisation (the optimiser sees one more: the newest).
    pub window_size: usize,
    /// Levenberg-Marquardt iterations per frame at most, stereo...
    pub max_iterations: usize,
    /// ... and monocular: its depths come from motion alone and keep improving over a 4th
    /// iteration, where stereo's do not (`BENCHMARKS.md`, robust loss).
    pub mono_max_iterations: usize,
    /// Time budget of one frame's optimisation, ms (checked between iterations). 0 turns the
    /// clock off: only the iteration count bounds a solve, so a run's trajectory no longer depends
    /// on the machine's load (for A/B comparisons and reproducible benchmarks).
    pub max_solve_ms: f64,
    /// Pixel noise of a feature position, px (standard deviation).
    pub pixel_sigma: f64,
    /// Robust loss of the reprojection factors: `auto` (Cauchy with stereo, Huber with mono),
    /// `huber` or `cauchy`.
    pub robust_loss: RobustLoss,
    /// Huber threshold on the whitened reprojection residual, in standard deviations.
    pub huber_delta: f64,
    /// Cauchy scale on the whitened reprojection residual, in standard deviations.
    pub cauchy_scale: f64,
    /// Raise the Huber threshold / Cauchy scale above the configured one when the window's
    /// residuals say the tracks are noisier: to 1.345 / 2.385 times the measured noise (the
    /// losses' 95 %-efficiency constants), in units of `pixel_sigma`. The configured scales suit
    /// our tracks on the flights with a simulated IMU, where this engages on a few mono frames at
    /// most; it helps with V1_02's real IMU and with noisier tracks, whose residuals the fixed
    /// Cauchy scale would mostly discount (`BENCHMARKS.md`, robust scale).
    pub adaptive_robust_scale: bool,
    /// Observations farther than this from their projection after a solve are dropped, px.
    pub outlier_px: f64,
    /// First-estimate Jacobians (Basalt's fixed linearisation points): once a frame is in a
    /// marginalisation prior, every factor's Jacobians by that frame are evaluated at the
    /// state the prior was linearised at (residuals still at the current state), so the prior
    /// and the factors agree on the unobservable directions (yaw, position).
    pub first_estimate_jacobians: bool,
    /// The second-newest frame becomes a keyframe (and the oldest is marginalised) when its
    /// mean parallax to the frame before exceeds this, px...
    pub keyframe_parallax_px: f64,
    /// ... or when fewer than this many landmarks are common to both...
    pub keyframe_min_common: usize,
    /// ... or when they are this far apart in time, s.
    pub keyframe_max_interval_s: f64,
    /// Landmark depths accepted at triangulation, m.
    pub min_depth_m: f64,
    pub max_depth_m: f64,
    /// Smallest ray angle of a two-frame (mono) triangulation, degrees.
    pub min_triangulation_deg: f64,
    /// IMU history used to initialise (gravity, and the gyro bias at rest), s.
    pub init_window_s: f64,
    /// Monocular: no stereo triangulation, depth only from motion.
    pub mono: bool,
    /// Monocular start in motion: initialise by visual-inertial alignment (SfM, gyro bias,
    /// velocities, gravity and scale; see `estimator::vi_align`) instead of a zero velocity
    /// with a weak prior. A start at rest keeps the static initialisation either way.
    pub mono_align: bool,
    /// ... and how long to keep retrying it before falling back to the weak-prior start, s.
    pub mono_align_max_wait_s: f64,
    /// Compute the newest frame's marginal covariance after each solve (for PX4's ODOMETRY).
    pub covariance: bool,
    /// Failure detection: a reset when a bias norm exceeds these (rad/s, m/s^2)...
    pub max_gyro_bias: f64,
    pub max_accel_bias: f64,
    /// ... or the speed exceeds this, m/s...
    pub max_speed: f64,
    /// ... or fewer landmarks than this are seen in the newest frame for `lost_frames` frames.
    pub min_tracked_landmarks: usize,
    pub lost_frames: usize,
    /// Camera-IMU time offset `td`, s, with `t_imu = t_cam + td`: an image stamped `t` was
    /// taken at IMU time `t + td`. Applied (observations moved along their image velocity) even
    /// when not estimated; the initial value when it is.
    pub time_offset_s: f64,
    /// Estimate `td` online (one global state of the window; see `estimator::online_calib`).
    pub estimate_time_offset: bool,
    /// ... with a prior of this standard deviation around `time_offset_s`, s.
    pub time_offset_prior_s: f64,
    /// Refine cam0's extrinsics `T_b_c0` online (6 global states; cam1 stays rigidly attached
    /// to cam0 through the calibrated `T_c0_c1`).
    pub estimate_extrinsics: bool,
    /// ... with a prior around the calibration of this standard deviation per axis: rotation, deg...
    pub extrinsic_prior_deg: f64,
    /// ... and translation, m.
    pub extrinsic_prior_m: f64,
}

impl Default for EstimatorParams {
    fn default() -> Self {
        EstimatorParams {
            window_size: 15,
            max_iterations: 3,
            mono_max_iterations: 4,
            max_solve_ms: 25.0,
            pixel_sigma: 1.0,
            robust_loss: RobustLoss::Auto,
            huber_delta: 1.0,
            cauchy_scale: 0.7,
            outlier_px: 3.0,
            first_estimate_jacobians: false,
            keyframe_parallax_px: 10.0,
            keyframe_min_common: 20,
            keyframe_max_interval_s: 0.5,
            min_depth_m: 0.1,
            max_depth_m: 40.0,
            min_triangulation_deg: 1.0,
            init_window_s: 0.5,
            mono: false,
            mono_align: true,
            mono_align_max_wait_s: 5.0,
            covariance: true,
            adaptive_robust_scale: true,
            max_gyro_bias: 1.0,
            max_accel_bias: 2.5,
            max_speed: 20.0,
            min_tracked_landmarks: 8,
            lost_frames: 10,
            time_offset_s: 0.0,
            estimate_time_offset: false,
            time_offset_prior_s: 0.02,
            estimate_extrinsics: false,
            extrinsic_prior_deg: 2.0,
            extrinsic_prior_m: 0.02,
        }
    }
}

impl EstimatorParams {
    /// Levenberg-Marquardt iterations per frame at most, for this mode.
    pub fn iterations(&self) -> usize {
        if self.mono {
            self.mono_max_iterations
        } else {
            self.max_iterations
        }
    }

    /// The reprojection factors' robust loss and its scale (standard deviations). `auto` is
    /// Cauchy with stereo and Huber with `mono`: on the simulated flights Cauchy cut the stereo
    /// ATE by a third to a half (tracks that slid off their landmark stop pulling), but made
    /// the monocular runs worse on 5 of 8, where a redescending loss also discounts the large
    /// residuals of landmarks whose depth is still poor.
    pub fn loss(&self) -> (RobustLoss, f64) {
        let loss = match self.robust_loss {
            RobustLoss::Auto if self.mono => RobustLoss::Huber,
            RobustLoss::Auto => RobustLoss::Cauchy,
            l => l,
        };
        match loss {
            RobustLoss::Cauchy => (loss, self.cauchy_scale),
            _ => (loss, self.huber_delta),
        }
    }

    /// The first invalid key (`estimator.<key>`) and why.
    pub fn invalid(&self) -> Option<(&'static str, &'static str)> {
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if self.window_size < 3 || self.window_size > 50 {
            return Some(("estimator.window_size", "must be between 3 and 50"));
        }
        if self.max_iterations == 0 {
            return Some(("estimator.max_iterations", "must be positive"));
        }
        if self.mono_max_iterations == 0 {
            return Some(("estimator.mono_max_iterations", "must be positive"));
        }
        if !(self.max_solve_ms.is_finite() && self.max_solve_ms >= 0.0) {
            return Some((
                "estimator.max_solve_ms",
                "must be a finite number >= 0 (0: no time budget)",
            ));
        }
        for (k, v) in [
            ("estimator.pixel_sigma", self.pixel_sigma),
            ("estimator.huber_delta", self.huber_delta),
            ("estimator.cauchy_scale", self.cauchy_scale),
            ("estimator.outlier_px", self.outlier_px),
            ("estimator.keyframe_parallax_px", self.keyframe_parallax_px),
            (
                "estimator.keyframe_max_interval_s",
                self.keyframe_max_interval_s,
            ),
            ("estimator.min_depth_m", self.min_depth_m),
            (
                "estimator.min_triangulation_deg",
                self.min_triangulation_deg,
            ),
            ("estimator.init_window_s", self.init_window_s),
            (
                "estimator.mono_align_max_wait_s",
                self.mono_align_max_wait_s,
            ),
            ("estimator.max_gyro_bias", self.max_gyro_bias),
            ("estimator.max_accel_bias", self.max_accel_bias),
            ("estimator.max_speed", self.max_speed),
            ("estimator.time_offset_prior_s", self.time_offset_prior_s),
            ("estimator.extrinsic_prior_deg", self.extrinsic_prior_deg),
            ("estimator.extrinsic_prior_m", self.extrinsic_prior_m),
        ] {
            if !pos(v) {
                return Some((k, "must be a positive number"));
            }
        }
        if !(self.max_depth_m.is_finite() && self.max_depth_m > self.min_depth_m) {
            return Some(("estimator.max_depth_m", "must be larger than min_depth_m"));
        }
        if self.lost_frames == 0 {
            return Some(("estimator.lost_frames", "must be positive"));
        }
        if !(self.time_offset_s.is_finite() && self.time_offset_s.abs() <= 0.5) {
            return Some((
                "estimator.time_offset_s",
                "must be a number of seconds between -0.5 and 0.5",
            ));
        }
        None
    }
}
