//! The ODOMETRY stream as PX4's EKF2 accepts it: which estimates become ODOMETRY, with which
//! `time_usec`, covariance and quality. Pure: the link's send thread feeds it every estimate
//! and the current [`VisionState`], and sends what it returns.
//!
//! **Camera-frame states only, by default.** EKF2 integrates the same IMU itself, so an
//! IMU-propagated state adds no information to the frame state it was propagated from, while
//! EKF2 would fuse it as an independent measurement: at 50 Hz over a 10 Hz camera the same
//! vision error would be counted five times, with PX4 trusting it accordingly. Each ODOMETRY is
//! therefore one camera-frame state stamped with its capture time (the camera rate must stay
//! above EKF2's 5 Hz floor, `EV_MAX_INTERVAL` = 200 ms in PX4's
//! `src/modules/ekf2/EKF/common.h`). The one exception is a camera gap: while
//! [`VisionState::Degraded`] the stream carries the newest IMU-propagated state, thinned to
//! `[mavlink] odometry_max_hz`, with its covariance grown from the last frame's by the IMU
//! noise model and its quality falling towards 1, so EKF2 weights it down; once lost nothing
//! is sent. Frame and propagated states are never interleaved, so `time_usec` only increases.
//!
//! **Acceptance.** EKF2 pushes an external-vision sample into its buffer only when its time is
//! at least `_min_obs_interval_us` after the newest one already there
//! (`EstimatorInterface::setExtVisionData` in PX4's
//! `src/modules/ekf2/EKF/estimator_interface.cpp`); `setIMUData` there sets that interval to
//! the IMU buffer's span over the observation buffer's length, one EKF update period
//! (`EKF2_PREDICT_US`, 10 ms by default). Samples are spaced at least [`EKF2_MIN_EV_INTERVAL_NS`]
//! apart, twice that, for the jitter of PX4's TIMESYNC mapping; a sample not newer is never
//! sent.

use crate::estimator::EstimatorOutput;
use crate::imu::ImuNoise;
use crate::types::{GRAVITY, TimestampNs};

use super::health::VisionState;

/// The closest two ODOMETRY stamps may be, ns: twice EKF2's minimum observation interval at
/// its default `EKF2_PREDICT_US` (see the module doc).
pub const EKF2_MIN_EV_INTERVAL_NS: i64 = 20_000_000;

/// How stamps reach our clock (CLOCK_MONOTONIC, which PX4 maps onto its own through our
/// TIMESYNC answers).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StampClock {
    /// Estimates are already on our clock (live sensors, `[source] imu = "mavlink"`).
    Ours,
    /// A replay on the recording's clock at `speed` x real time: the first IMU-propagated
    /// estimate's sample and its delivery anchor it (a frame's estimate may come out with the
    /// later IMU sample that closes the frame, so its delivery time is not its frame's), later
    /// times follow the recording's spacing (divided by `speed`).
    Replay { speed: f64 },
}

/// What the stream is built from.
#[derive(Debug, Clone, Copy)]
pub struct EvStreamParams {
    pub clock: StampClock,
    /// The IMU noise model the degraded covariance grows with.
    pub noise: ImuNoise,
    /// Propagated states while degraded are spaced at least this, ns (`1 / odometry_max_hz`).
    pub degraded_interval_ns: i64,
    /// `[service] health_timeout_s.lost`, ns: quality reaches 1 there.
    pub lost_ns: i64,
}

impl EvStreamParams {
    /// From `[source] speed`, `[mavlink] odometry_max_hz` and `[service] health_timeout_s`;
    /// `live_imu`: estimates are on our clock; `noise`: the IMU's.
    pub fn from_config(cfg: &crate::config::Config, live_imu: bool, noise: ImuNoise) -> Self {
        EvStreamParams {
            clock: if live_imu {
                StampClock::Ours
            } else {
                StampClock::Replay {
                    speed: cfg.source.speed,
                }
            },
            noise,
            degraded_interval_ns: (1e9 / cfg.mavlink.odometry_max_hz) as i64,
            lost_ns: (cfg.service.health_timeout_s.lost * 1e9) as i64,
        }
    }
}

/// One ODOMETRY to send: the state (covariance and quality as sent) and its stamp on our
/// clock, ns.
#[derive(Debug, Clone, Copy)]
pub struct EvSample {
    pub out: EstimatorOutput,
    pub stamp_ns: TimestampNs,
    pub from_frame: bool,
}

/// Why an estimate was not sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Withheld {
    /// A camera-frame state without a usable covariance or quality (none is sent before).
    NoCovariance,
    /// An IMU-propagated state while tracking or initialising (frames carry the stream).
    Propagated,
    /// Vision is lost: the stream stops so that EKF2's own timeout and PX4's failsafes act.
    Lost,
    /// Closer than the minimum interval to the previous stamp (or not newer).
    TooClose,
    /// A replay's clock is not anchored yet (no IMU-propagated estimate so far).
    NoClock,
}

/// The stream's state: the clock anchor, the last frame state, the last stamp sent.
#[derive(Debug, Clone)]
pub struct EvStream {
    p: EvStreamParams,
    /// (recording time, our time) of the first IMU-propagated estimate, for
    /// [`StampClock::Replay`].
    anchor: Option<(TimestampNs, TimestampNs)>,
    last_frame: Option<EstimatorOutput>,
    last_stamp: Option<TimestampNs>,
}

/// Whether a frame state can be sent: every variance finite and non-negative, quality >= 1.
pub fn usable(out: &EstimatorOutput) -> bool {
    let ok = |v: &nalgebra::Vector3<f64>| v.iter().all(|x| x.is_finite() && *x >= 0.0);
    out.quality >= 1 && ok(&out.position_var) && ok(&out.rotation_var) && ok(&out.velocity_var)
}

impl EvStream {
    pub fn new(p: EvStreamParams) -> EvStream {
        EvStream {
            p,
            anchor: None,
            last_frame: None,
            last_stamp: None,
        }
    }

    /// Our clock minus the recording's, ns, once anchored (replays at speed 1 only: `t_ours =
    /// t_recorded + shift`); 0 when estimates are on our clock.
    pub fn shift_ns(&self) -> Option<i64> {
        match self.p.clock {
            StampClock::Ours => Some(0),
            StampClock::Replay { speed: 1.0 } => self.anchor.map(|(t, m)| m - t),
            StampClock::Replay { .. } => None,
        }
    }

    fn stamp(&self, t: TimestampNs) -> Option<TimestampNs> {
        match self.p.clock {
            StampClock::Ours => Some(t),
            StampClock::Replay { speed } => self
                .anchor
                .map(|(t0, m0)| m0 + ((t - t0) as f64 / speed).round() as i64),
        }
    }

    /// One estimate (`from_frame`: a camera-frame state, the estimate's `optimised`;
    /// `arrival_mono_ns`: when its input was delivered) with the vision state now: the
    /// ODOMETRY to send, or why not.
    pub fn offer(
        &mut self,
        out: &EstimatorOutput,
        from_frame: bool,
        arrival_mono_ns: TimestampNs,
        vision: VisionState,
    ) -> Result<EvSample, Withheld> {
        if !from_frame && self.anchor.is_none() {
            self.anchor = Some((out.t_ns, arrival_mono_ns));
        }
        let sample = if from_frame {
            if !usable(out) {
                return Err(Withheld::NoCovariance);
            }
            self.last_frame = Some(*out);
            *out
        } else {
            match vision {
                VisionState::Lost => return Err(Withheld::Lost),
                VisionState::Degraded => {}
                VisionState::Initialising | VisionState::Tracking => {
                    return Err(Withheld::Propagated);
                }
            }
            let Some(frame) = self.last_frame.filter(|f| f.t_ns < out.t_ns) else {
                return Err(Withheld::Propagated);
            };
            self.degrade(&frame, out)
        };
        let stamp = self.stamp(sample.t_ns).ok_or(Withheld::NoClock)?;
        let gap = if from_frame {
            EKF2_MIN_EV_INTERVAL_NS
        } else {
            EKF2_MIN_EV_INTERVAL_NS.max(self.p.degraded_interval_ns)
        };
        if self.last_stamp.is_some_and(|l| stamp < l + gap) {
            return Err(Withheld::TooClose);
        }
        self.last_stamp = Some(stamp);
        Ok(EvSample {
            out: sample,
            stamp_ns: stamp,
            from_frame,
        })
    }

    /// `out` (propagated from `frame` by the IMU alone) with the frame's variances grown over
    /// the gap by the IMU noise model and the quality falling linearly to 1 at the lost limit.
    ///
    /// Per axis, continuous white noise integrated over `dt`: rotation by the gyro noise (and
    /// its bias walk), velocity by the accelerometer noise and by gravity through the rotation
    /// error (tilt), position by the velocity's; applied to every axis, which overstates the
    /// vertical (a tilt moves only the horizontal), the safe side for EKF2.
    fn degrade(&self, frame: &EstimatorOutput, out: &EstimatorOutput) -> EstimatorOutput {
        let dt = (out.t_ns - frame.t_ns) as f64 * 1e-9;
        let n = &self.p.noise;
        let (sg2, sa2) = (n.gyro_noise_density.powi(2), n.accel_noise_density.powi(2));
        let (bg2, ba2) = (n.gyro_random_walk.powi(2), n.accel_random_walk.powi(2));
        let g2 = GRAVITY * GRAVITY;
        let (dt2, dt3, dt4, dt5) = (dt * dt, dt.powi(3), dt.powi(4), dt.powi(5));
        let mut o = *out;
        for i in 0..3 {
            let (r0, v0, p0) = (
                frame.rotation_var[i],
                frame.velocity_var[i],
                frame.position_var[i],
            );
            o.rotation_var[i] = r0 + sg2 * dt + bg2 * dt3 / 3.0;
            o.velocity_var[i] = v0 + sa2 * dt + ba2 * dt3 / 3.0 + g2 * (r0 * dt2 + sg2 * dt3 / 3.0);
            o.position_var[i] = p0
                + v0 * dt2
                + sa2 * dt3 / 3.0
                + ba2 * dt5 / 20.0
                + g2 * (r0 * dt4 / 4.0 + sg2 * dt5 / 20.0);
        }
        let left = (1.0 - dt / (self.p.lost_ns as f64 * 1e-9)).clamp(0.0, 1.0);
        o.quality = ((frame.quality as f64 * left).floor() as u8).max(1);
        o.resets = out.resets;
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    const MS: i64 = 1_000_000;

    fn params(clock: StampClock) -> EvStreamParams {
        EvStreamParams {
            clock,
            noise: ImuNoise {
                gyro_noise_density: 1.7e-4,
                accel_noise_density: 2.0e-3,
                gyro_random_walk: 1.9e-5,
                accel_random_walk: 3.0e-3,
            },
            degraded_interval_ns: 20 * MS,
            lost_ns: 1_000 * MS,
        }
    }

    fn est(t_ns: i64, var: f64, optimised: bool) -> EstimatorOutput {
        EstimatorOutput {
            t_ns,
            state: crate::imu::NavState::from_pose(
                &nalgebra::Isometry3::identity(),
                Vector3::zeros(),
            ),
            bias: crate::imu::ImuBias::default(),
            angular_velocity: Vector3::zeros(),
            position_var: Vector3::repeat(var),
            rotation_var: Vector3::repeat(var),
            velocity_var: Vector3::repeat(var),
            resets: 0,
            quality: 80,
            optimised,
        }
    }

    /// Offers a state of time `t` (variance 1e-4) delivered at `arrival` while tracking.
    fn tracking(s: &mut EvStream, t: i64, frame: bool, arrival: i64) -> Result<EvSample, Withheld> {
        s.offer(&est(t, 1e-4, frame), frame, arrival, VisionState::Tracking)
    }

    #[test]
    fn frames_only_while_tracking_stamped_at_capture() {
        let mut s = EvStream::new(params(StampClock::Replay { speed: 1.0 }));
        // A NaN covariance (not yet known): nothing is sent.
        let r = s.offer(&est(0, f64::NAN, true), true, 7, VisionState::Initialising);
        assert_eq!(r.unwrap_err(), Withheld::NoCovariance);
        // A frame before any IMU-propagated estimate: no clock yet.
        let t0 = 1_000 * MS;
        let r = tracking(&mut s, t0 - 100 * MS, true, 1);
        assert_eq!(r.unwrap_err(), Withheld::NoClock);
        assert_eq!(s.shift_ns(), None);
        // The first propagated state anchors the clock (and is withheld while tracking).
        let p = tracking(&mut s, t0 - 5 * MS, false, 4_995 * MS);
        assert_eq!(p.unwrap_err(), Withheld::Propagated);
        assert_eq!(s.shift_ns(), Some(4_000 * MS));
        // A frame's estimate delivered with a later IMU sample keeps its frame's time.
        let a = tracking(&mut s, t0, true, 5_030 * MS).unwrap();
        assert_eq!(a.stamp_ns, 5_000 * MS);
        let p = tracking(&mut s, t0 + 5 * MS, false, 0);
        assert_eq!(p.unwrap_err(), Withheld::Propagated);
        let b = tracking(&mut s, t0 + 100 * MS, true, 5_137 * MS).unwrap();
        assert_eq!(b.stamp_ns, 5_100 * MS);
        // A frame closer than EKF2's minimum interval is not sent.
        let c = tracking(&mut s, t0 + 110 * MS, true, 0);
        assert_eq!(c.unwrap_err(), Withheld::TooClose);
    }

    #[test]
    fn degraded_grows_the_covariance_drops_quality_and_lost_stops() {
        let mut s = EvStream::new(params(StampClock::Ours));
        let f = est(0, 1e-6, true);
        s.offer(&f, true, 0, VisionState::Tracking).unwrap();
        let mut last: Option<EvSample> = None;
        for k in 1..50 {
            let t = 300 * MS + k * 10 * MS;
            match s.offer(&est(t, 1e-6, false), false, t, VisionState::Degraded) {
                Ok(e) => {
                    assert!(e.stamp_ns == t && !e.from_frame);
                    if let Some(l) = last {
                        assert!(e.stamp_ns >= l.stamp_ns + 20 * MS);
                        assert!(e.out.position_var.x > l.out.position_var.x);
                        assert!(e.out.velocity_var.z > l.out.velocity_var.z);
                        assert!(e.out.rotation_var.y > l.out.rotation_var.y);
                        assert!(e.out.quality <= l.out.quality);
                    }
                    last = Some(e);
                }
                Err(w) => assert_eq!(w, Withheld::TooClose),
            }
        }
        let l = last.unwrap();
        assert!(
            l.out.quality >= 1 && l.out.quality < 80 / 2,
            "{}",
            l.out.quality
        );
        // Tilt through gravity dominates: at 0.78 s, g^2 * 1e-6 * dt^4 / 4 alone is ~9e-6 m^2.
        assert!(l.out.position_var.x > 5e-6, "{}", l.out.position_var.x);
        let t = 1_100 * MS;
        assert_eq!(
            s.offer(&est(t, 1e-6, false), false, t, VisionState::Lost)
                .unwrap_err(),
            Withheld::Lost
        );
        // Frames return: sent again, with their own covariance.
        let back = s
            .offer(&est(1_200 * MS, 1e-6, true), true, 0, VisionState::Lost)
            .unwrap();
        assert_eq!((back.out.quality, back.out.position_var.x), (80, 1e-6));
    }

    #[test]
    fn stamps_strictly_increase_over_a_mixed_feed() {
        let mut s = EvStream::new(params(StampClock::Ours));
        let mut sent = Vec::new();
        let mut vision = VisionState::Tracking;
        for k in 0..2000i64 {
            let t = k * 5 * MS;
            // A camera at 10 Hz with a blackout from 3 s to 4.5 s.
            let frame = k % 20 == 0 && !(600..900).contains(&k);
            if frame {
                vision = VisionState::Tracking;
            } else if (660..800).contains(&k) {
                vision = VisionState::Degraded;
            } else if (800..900).contains(&k) {
                vision = VisionState::Lost;
            }
            // A propagated state of the same time comes first, as the VIO publishes them.
            let _ = s
                .offer(&est(t, 1e-6, false), false, t, vision)
                .map(|e| sent.push(e));
            if frame {
                sent.push(s.offer(&est(t, 1e-6, true), true, t, vision).unwrap());
            }
        }
        assert!(sent.windows(2).all(|w| w[1].stamp_ns > w[0].stamp_ns));
        assert!(sent.iter().any(|e| !e.from_frame));
        assert!(
            sent.iter()
                .all(|e| e.from_frame || (3_300 * MS..4_000 * MS).contains(&e.stamp_ns))
        );
    }
}
