//! Initialisation: gravity and the gyro bias from a still start, or for a monocular start in
//! motion the visual-inertial alignment (`vi_align`) of the frames buffered so far; either way the
//! first prior fixes the gauge, and a reset's last estimate carries position and yaw over.

use std::collections::HashMap;

use nalgebra::{Matrix3, UnitQuaternion, Vector2, Vector3};

use crate::estimator::prior::{Matrix15, Prior};
use crate::estimator::static_init::{StaticInitError, StillnessParams, static_init};
use crate::estimator::vi_align::{AlignError, AlignFrame, AlignParams, Alignment, align};
use crate::imu::{ImuBias, NavState, Preintegration};
use crate::measurement::FrameFeatures;
use crate::types::{ImuSample, TimestampNs};

use super::SlidingWindow;
use super::health::propagated_velocity_sigma;
use super::state::{Frame, information};

/// What [`SlidingWindow::initialise`] did.
pub(super) enum Init {
    /// Not yet (too little IMU history, or the alignment needs more frames).
    Waiting,
    /// One frame with a prior (static or weak-prior moving start): the caller adds its
    /// observations.
    Single,
    /// A whole window from the visual-inertial alignment, observations and depths included.
    Window,
}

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
/// A reset's restart from the last good state: its tilt is trusted to about a degree (rad), its
/// velocity to 5 cm/s and its gyro bias to 0.005 rad/s, a sliding window's accuracy after
/// seconds of flight; the velocity's uncertainty then grows with the IMU propagation's age
/// (`health::propagated_velocity_sigma`, with the 0.2 m/s^2 accelerometer bias prior).
const RESUME_SIGMA_TILT: f64 = 0.02;
const RESUME_SIGMA_V: f64 = 0.05;
const RESUME_SIGMA_BG: f64 = 0.005;
const RESUME_SIGMA_BA: f64 = 0.2;
/// Above this speed, m/s, the last estimate before a reset rules out a start at rest whatever
/// the IMU says (a smooth flight can look still to it for half a second).
const MOVING_SPEED_MPS: f64 = 0.1;

/// The accelerometer bias that rest shows: its component along gravity, the mean specific
/// force's norm minus `g` (across gravity a bias is a tilt, which the static rotation absorbs).
/// Left at zero, that component integrates into a vertical velocity while nothing else can see
/// it: a monocular window at rest has no depths, so on V1_02's trajectory (0.12 m/s^2 along its
/// up axis in the simulator's truth) the estimate rose at 0.5 m/s before take-off.
fn rest_accel_bias(mean_accel: &Vector3<f64>, g: f64) -> Vector3<f64> {
    let n = mean_accel.norm();
    if !(n.is_finite() && n > 0.0) {
        return Vector3::zeros();
    }
    mean_accel * ((n - g) / n)
}

impl SlidingWindow {
    /// Gravity (and, at rest, the gyro bias) from the IMU before the first frame; for a
    /// monocular start in motion, the visual-inertial alignment of the frames so far.
    pub(super) fn initialise(&mut self, ff: &FrameFeatures) -> Init {
        if self.resume_good(ff) {
            return Init::Single;
        }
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
            stillness = Err(StaticInitError::Moving {
                accel_std: f64::NAN,
                gyro_std: f64::NAN,
            });
            tracing::debug!("estimator: the IMU looks still but the image flows at {flow:.0} px/s");
        }
        if let Some(last) = &self.resume
            && stillness.is_ok()
            && last.velocity.norm() > MOVING_SPEED_MPS
        {
            stillness = Err(StaticInitError::Moving {
                accel_std: f64::NAN,
                gyro_std: f64::NAN,
            });
            tracing::debug!("estimator: the IMU looks still but the last estimate was moving");
        }
        let (rotation, gyro_bias, accel_bias, at_rest) = match stillness {
            Ok(init) => {
                let g = self.imu_params.gravity.norm();
                (
                    init.rotation,
                    init.gyro_bias,
                    rest_accel_bias(&init.mean_accel, g),
                    true,
                )
            }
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
                (q, Vector3::zeros(), Vector3::zeros(), false)
            }
        };
        let mut state = NavState {
            rotation,
            position: Vector3::zeros(),
            velocity: Vector3::zeros(),
        };
        if let Some(last) = self.resume.take() {
            // Keep the last yaw: the rotation about world z that takes the new (gravity-only)
            // attitude closest to the last one. Read off `R_last R_new^T`, which is a yaw when
            // the tilts agree; any body axis may point up (EuRoC's IMU has x up).
            let rel = (last.rotation * rotation.inverse()).to_rotation_matrix();
            let m = rel.matrix();
            let dyaw = m[(1, 0)].atan2(m[(0, 0)]);
            state.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), dyaw) * rotation;
            state.position = last.position;
        }
        let rotation = state.rotation;
        let bias = ImuBias::new(gyro_bias, accel_bias);
        // The prior fixes the gauge (position, yaw) and states what rest tells.
        let (sigma_rp, sigma_v, sigma_bg) = if at_rest {
            (0.02, 0.02, 0.003)
        } else {
            (0.05, 1.0, 0.02)
        };
        let info = start_information(&rotation, sigma_rp, sigma_v, sigma_bg);
        self.start_frame(ff.t_ns, state, bias, info);
        self.resting = at_rest;
        self.initialised_at_ns.get_or_insert(ff.t_ns);
        tracing::info!(
            "estimator: initialised at {} ns ({})",
            ff.t_ns,
            if at_rest { "at rest" } else { "moving" }
        );
        Init::Single
    }

    /// The window's first frame, alone, with the prior `info` centred on its state; the
    /// alignment's buffer is done with.
    fn start_frame(&mut self, t_ns: TimestampNs, state: NavState, bias: ImuBias, info: Matrix15) {
        let seq = self.next_seq;
        self.next_seq += 1;
        let frame = Frame {
            seq,
            t_ns,
            state,
            bias,
            preint: None,
            info: Matrix15::zeros(),
            td_ns: self.shift_ns,
            fej: None,
            still: false,
        };
        self.prior = Some(Prior::on_frame(seq, frame.lin_point(), info));
        self.frames.push(frame);
        self.align_buffer.clear();
        self.align_since_ns = None;
    }

    /// A reset's restart from the last state that passed the checks (`health`), propagated by
    /// the IMU to this frame: rotation, position, velocity and biases continue under a prior
    /// that fixes position and yaw (the gauge) and states what the propagation left uncertain.
    /// False when there is no such state (none yet, too old, or the IMU does not cover it).
    fn resume_good(&mut self, ff: &FrameFeatures) -> bool {
        if self.resets == 0 {
            return false;
        }
        let Some((g, age)) = self.propagated_good(ff.t_ns) else {
            return false;
        };
        let sigma_v = propagated_velocity_sigma(
            RESUME_SIGMA_V,
            RESUME_SIGMA_TILT,
            RESUME_SIGMA_BA,
            self.imu_params.gravity.norm(),
            age,
        );
        let info = start_information(
            &g.state.rotation,
            RESUME_SIGMA_TILT,
            sigma_v,
            RESUME_SIGMA_BG,
        );
        self.start_frame(ff.t_ns, g.state, g.bias, info);
        self.resume = None;
        tracing::info!(
            "estimator: resumed at {} ns from the last good state {age:.2} s before ({:.2} m/s, \
             velocity sigma {sigma_v:.2} m/s)",
            ff.t_ns,
            g.state.velocity.norm()
        );
        true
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
    fn try_align(&self) -> Result<(Alignment, f64), AlignError> {
        let mut last = Err(AlignError::TooFewFrames(0));
        for spacing in ALIGN_SPACINGS_S {
            last = self.align_spaced(spacing).map(|a| (a, spacing));
            if last.is_ok() {
                break;
            }
        }
        last
    }

    fn align_spaced(&self, spacing_s: f64) -> Result<Alignment, AlignError> {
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
        if let Some(last) = self.resume.take() {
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
                still: false,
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
}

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

#[cfg(test)]
mod tests {
    use super::*;

    /// At rest with a bias along gravity and across it: the bias found plus the tilt found
    /// reproduce the measured specific force exactly, so the IMU predicts no motion.
    #[test]
    fn rest_accel_bias_removes_the_vertical_drift() {
        let g = 9.81;
        // EuRoC's IMU has x up; the truth's bias 0.12 up, 0.03 across.
        let bias = Vector3::new(0.12, 0.03, -0.01);
        let measured = Vector3::new(g, 0.0, 0.0) + bias;
        let b = rest_accel_bias(&measured, g);
        let up = measured.normalize();
        // The rest of the measured force, rotated onto +z, is exactly gravity.
        let left = measured - b;
        assert!((left.norm() - g).abs() < 1e-12, "{}", left.norm());
        assert!((left.normalize() - up).norm() < 1e-12);
        // Along gravity it is the bias's vertical part, to first order.
        assert!((b.dot(&up) - bias.dot(&up)).abs() < 1e-4, "{b}");
        assert_eq!(rest_accel_bias(&Vector3::zeros(), g), Vector3::zeros());
    }
}
