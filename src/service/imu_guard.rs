//! The IMU stream as the estimator may trust it, between the queue and the [`super::Odometry`]:
//! - a break (no sample for more than [`MAX_IMU_GAP_NS`], as a lost link or an autopilot reboot
//!   cause when the IMU is PX4's) is reported instead of being preintegrated: over a gap the
//!   preintegration has nothing but the two samples around it, and integrating "nothing" for
//!   seconds put the estimate tens of metres off. The estimator stage resets the estimator
//!   instead ([`super::Odometry::imu_gap`]);
//! - a lone spike (one sample far from both neighbours, which agree) is replaced by the mean of
//!   its neighbours and counted. A flying vehicle's specific force and rate do not jump
//!   [`SPIKE_ACCEL`] or [`SPIKE_GYRO`] for one 5 ms sample and come back (PX4's readings are
//!   averaged over each sample's interval by its IMU integration; its `IMU_ACCEL_CUTOFF` /
//!   `IMU_GYRO_CUTOFF` low-pass filters, by their own parameter descriptions in PX4-Autopilot,
//!   shape only the controllers' signal, not what the estimators get), while
//!   an 8 g sample kicks the integrated velocity by 0.4 m/s, which the visual factors then
//!   fight. An impact (a hard landing, a collision) of one sample is smoothed the same way.
//!
//! Judging a sample needs the next one, so every sample goes on one sample late (5 ms at
//! 200 Hz): a frame's estimate waits for the IMU sample after the one that closes it. Frames
//! still come after every sample up to their time: the estimator stage judges the held sample
//! by the next one when it is already queued, else lets it go unjudged.

use crate::types::{ImuSample, TimestampNs};
use nalgebra::Vector3;

/// A longer interval between two IMU samples is a break, not a slow sample, ns. Above PX4's
/// slowest HIGHRES_IMU rate we ask for by far (50 Hz = 20 ms) and above the 200 ms dropouts the
/// estimator bridges within its accuracy (`tools/soak.py`'s `imu_gap`), under the health's
/// lost timeout (1 s), so vision is already lost when the break ends.
pub const MAX_IMU_GAP_NS: TimestampNs = 500_000_000;

/// A one-sample jump of the specific force this large (m/s^2, 3 g) that comes back at the next
/// sample is a spike.
pub const SPIKE_ACCEL: f64 = 3.0 * 9.81;

/// The same for the angular rate, rad/s (about 170 degree/s within 5 ms).
pub const SPIKE_GYRO: f64 = 3.0;

/// A break in the IMU stream: the last sample before it and the first after it, ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImuGap {
    pub last_ns: TimestampNs,
    pub next_ns: TimestampNs,
}

/// What [`ImuGuard::push`] passes on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Passed<T> {
    /// The sample to give the estimator now (`T` carries it with its arrival stamps).
    pub sample: Option<T>,
    /// A break between the sample passed and the one now held.
    pub gap: Option<ImuGap>,
    /// The sample passed was a spike and was replaced by its neighbours' mean.
    pub despiked: bool,
}

/// See the module's documentation. `T` is the sample with whatever travels with it.
#[derive(Debug)]
pub struct ImuGuard<T> {
    held: Option<T>,
    prev: Option<ImuSample>,
    spikes: u64,
    gaps: u64,
}

impl<T> Default for ImuGuard<T> {
    fn default() -> Self {
        ImuGuard {
            held: None,
            prev: None,
            spikes: 0,
            gaps: 0,
        }
    }
}

/// Whether `x` is far (`limit`) from both neighbours while they are close to each other.
fn lone(prev: &Vector3<f64>, x: &Vector3<f64>, next: &Vector3<f64>, limit: f64) -> bool {
    (x - prev).norm() > limit && (x - next).norm() > limit && (next - prev).norm() < 0.5 * limit
}

impl<T: AsMut<ImuSample> + AsRef<ImuSample>> ImuGuard<T> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Takes the next sample (in time order) and returns the previous one, judged.
    pub fn push(&mut self, next: T) -> Passed<T> {
        let n = *next.as_ref();
        let Some(mut held) = self.held.replace(next) else {
            // The first sample, or the first after a flush: a break follows the last one passed.
            let gap = self
                .prev
                .filter(|p| n.t_ns - p.t_ns > MAX_IMU_GAP_NS)
                .map(|p| ImuGap {
                    last_ns: p.t_ns,
                    next_ns: n.t_ns,
                });
            self.gaps += gap.is_some() as u64;
            return Passed {
                sample: None,
                gap,
                despiked: false,
            };
        };
        let h = held.as_mut();
        let mut despiked = false;
        let gap = (n.t_ns - h.t_ns > MAX_IMU_GAP_NS).then_some(ImuGap {
            last_ns: h.t_ns,
            next_ns: n.t_ns,
        });
        // Across a break (before or after) there is no neighbour to judge by.
        if let Some(p) = self
            .prev
            .filter(|p| gap.is_none() && h.t_ns - p.t_ns <= MAX_IMU_GAP_NS)
        {
            if lone(&p.accel, &h.accel, &n.accel, SPIKE_ACCEL) {
                h.accel = 0.5 * (p.accel + n.accel);
                despiked = true;
            }
            if lone(&p.gyro, &h.gyro, &n.gyro, SPIKE_GYRO) {
                h.gyro = 0.5 * (p.gyro + n.gyro);
                despiked = true;
            }
        }
        self.spikes += despiked as u64;
        self.gaps += gap.is_some() as u64;
        self.prev = Some(*h);
        Passed {
            sample: Some(held),
            gap,
            despiked,
        }
    }

    /// The time of the sample held for judging, ns.
    pub fn held_ns(&self) -> Option<TimestampNs> {
        self.held.as_ref().map(|h| h.as_ref().t_ns)
    }

    /// The held sample, unjudged (it has no next neighbour yet): at the end of the stream, or
    /// when a frame must not wait for the next sample.
    pub fn flush(&mut self) -> Option<T> {
        let held = self.held.take()?;
        self.prev = Some(*held.as_ref());
        Some(held)
    }

    /// Spikes replaced so far.
    pub fn spikes(&self) -> u64 {
        self.spikes
    }

    /// Breaks seen so far.
    pub fn gaps(&self) -> u64 {
        self.gaps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Clone, Copy, PartialEq)]
    struct S(ImuSample);
    impl AsRef<ImuSample> for S {
        fn as_ref(&self) -> &ImuSample {
            &self.0
        }
    }
    impl AsMut<ImuSample> for S {
        fn as_mut(&mut self) -> &mut ImuSample {
            &mut self.0
        }
    }

    /// A smooth 200 Hz motion: gravity plus a 2 m/s^2, 1 Hz swing; a 1 rad/s, 1 Hz yaw rate.
    fn sample(k: i64) -> S {
        let t = k as f64 * 0.005;
        let w = 2.0 * std::f64::consts::PI * t;
        S(ImuSample {
            t_ns: k * 5_000_000,
            gyro: Vector3::new(0.0, 0.0, w.sin()),
            accel: Vector3::new(2.0 * w.cos(), 0.0, 9.81),
        })
    }

    fn run(samples: impl IntoIterator<Item = S>) -> (Vec<S>, Vec<ImuGap>, ImuGuard<S>) {
        let mut g = ImuGuard::new();
        let (mut out, mut gaps) = (Vec::new(), Vec::new());
        for s in samples {
            let p = g.push(s);
            out.extend(p.sample);
            gaps.extend(p.gap);
        }
        out.extend(g.flush());
        (out, gaps, g)
    }

    #[test]
    fn a_smooth_stream_passes_unchanged_one_sample_late() {
        let input: Vec<S> = (0..400).map(sample).collect();
        let mut g = ImuGuard::new();
        assert_eq!(g.push(input[0]).sample, None, "held until the next one");
        assert_eq!(g.push(input[1]).sample, Some(input[0]));
        let (out, gaps, g) = run(input.clone());
        assert_eq!(out, input);
        assert!(gaps.is_empty());
        assert_eq!((g.spikes(), g.gaps()), (0, 0));
    }

    #[test]
    fn a_lone_spike_is_replaced_by_its_neighbours_mean() {
        let mut input: Vec<S> = (0..100).map(sample).collect();
        // soak.py's knock: 8 g and 6 rad/s on one sample.
        input[50].0.accel.x += 8.0 * 9.81;
        input[50].0.gyro.x += 6.0;
        let (out, _, g) = run(input.clone());
        assert_eq!(g.spikes(), 1);
        let mean = 0.5 * (input[49].0.accel + input[51].0.accel);
        assert!((out[50].0.accel - mean).norm() < 1e-12);
        assert!(out[50].0.gyro.x.abs() < 1e-12);
        assert_eq!(out[50].0.t_ns, input[50].0.t_ns);
        for k in (0..100).filter(|k| *k != 50) {
            assert_eq!(out[k], input[k], "{k}");
        }
    }

    #[test]
    fn a_step_is_not_a_spike() {
        // A sustained change (a real, if violent, manoeuvre): the neighbours disagree.
        let input: Vec<S> = (0..100)
            .map(|k| {
                let mut s = sample(k);
                if k >= 50 {
                    s.0.accel.x += 5.0 * 9.81;
                }
                s
            })
            .collect();
        let (out, _, g) = run(input.clone());
        assert_eq!(g.spikes(), 0);
        assert_eq!(out, input);
    }

    #[test]
    fn a_break_is_reported_once_with_its_ends() {
        let input: Vec<S> = (0..100).chain(1100..1200).map(sample).collect();
        let (out, gaps, g) = run(input.clone());
        assert_eq!(out, input, "samples pass unchanged");
        assert_eq!(
            gaps,
            vec![ImuGap {
                last_ns: 99 * 5_000_000,
                next_ns: 1100 * 5_000_000
            }]
        );
        assert_eq!(g.gaps(), 1);
        // A 200 ms dropout is bridged, not a break.
        let input: Vec<S> = (0..100).chain(140..200).map(sample).collect();
        assert!(run(input).1.is_empty());
    }

    #[test]
    fn a_break_after_a_flush_is_still_reported() {
        let mut g = ImuGuard::new();
        g.push(sample(0));
        assert_eq!(g.flush(), Some(sample(0)));
        assert_eq!(g.held_ns(), None);
        let p = g.push(sample(1000));
        assert_eq!(p.sample, None);
        assert_eq!(
            p.gap,
            Some(ImuGap {
                last_ns: 0,
                next_ns: 1000 * 5_000_000
            })
        );
        assert_eq!(g.held_ns(), Some(1000 * 5_000_000));
        assert_eq!(g.gaps(), 1);
    }

    #[test]
    fn no_spike_is_judged_across_a_break() {
        // The samples on both sides of a break differ a lot (the vehicle moved on): no spike.
        let mut input: Vec<S> = (0..100).chain(1100..1200).map(sample).collect();
        input[100].0.accel.x += 8.0 * 9.81;
        let (out, gaps, g) = run(input.clone());
        assert_eq!(gaps.len(), 1);
        assert_eq!(g.spikes(), 0);
        assert_eq!(out, input);
    }
}
