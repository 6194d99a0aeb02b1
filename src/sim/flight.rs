//! What is flown: the motion (a named scenario, or a smoothing spline through a recorded
//! trajectory), the clock it starts on, the span rendered, and the recorded IMU copied instead
//! of a synthetic one.

use std::path::PathBuf;

use super::motion::{Motion, MotionState};
use super::options::{MotionSource, SimOptions};
use super::scenarios::Room;
use super::{SIM_T0_NS, SimError, spline};
use crate::dataset::{EurocSequence, ReadOptions, Trajectory};
use crate::types::{ImuSample, TimestampNs};

/// A recorded IMU to copy: its ASL folder and the sequence read from it.
pub struct CopiedImu {
    pub dir: PathBuf,
    pub seq: EurocSequence,
}

impl CopiedImu {
    /// The copied samples (empty when the sequence has no IMU).
    pub fn samples(&self) -> &[ImuSample] {
        self.seq
            .imu
            .as_ref()
            .map(|i| i.samples.as_slice())
            .unwrap_or_default()
    }
}

/// The flight of one simulation.
pub struct Flight {
    pub motion: Box<dyn Motion>,
    /// The room kind it flies in.
    pub room: Room,
    /// Absolute time of the motion's t = 0, ns.
    pub t0_ns: TimestampNs,
    /// Last rendered instant, ns.
    pub end_ns: TimestampNs,
    /// Rendered span, s: the motion's, cut to `--seconds` and to a copied IMU's end.
    pub duration: f64,
    /// For the report and the calibration comments.
    pub label: String,
    /// A scenario flown with motion blur and image effects.
    pub hard: bool,
    pub copied_imu: Option<CopiedImu>,
}

impl Flight {
    /// The motion `opts` asks for; a copied IMU must cover the rendered span: its end clips it,
    /// a late start is refused.
    pub fn load(opts: &SimOptions) -> Result<Self, SimError> {
        let (motion, room, t0_ns, label): (Box<dyn Motion>, Room, TimestampNs, String) =
            match &opts.motion {
                MotionSource::Scenario(s) => (
                    Box::new(s.motion(opts.seconds)),
                    s.room(),
                    SIM_T0_NS,
                    s.name().to_string(),
                ),
                MotionSource::Trajectory(path) => {
                    let traj: Trajectory = if path.is_dir() {
                        EurocSequence::open(path, &ReadOptions::default())?.groundtruth_trajectory()
                    } else {
                        crate::dataset::trajectory::read_trajectory(path)?
                    };
                    let traj = crop_start(traj, opts.start_s, path)?;
                    let fit = spline::SplineMotion::fit(&traj, Some(opts.seconds), 0.1, 1e-3)?;
                    let t0 = fit.t0_ns;
                    (
                        Box::new(fit),
                        Room::Vicon,
                        t0,
                        format!("trajectory {}", path.display()),
                    )
                }
            };
        let copied_imu = match &opts.imu_from {
            Some(dir) => Some(copied_imu(dir, t0_ns)?),
            None => None,
        };
        let imu_span = copied_imu.as_ref().map_or(f64::INFINITY, |c| {
            let last = c.samples().last().map_or(t0_ns, |s| s.t_ns);
            (last - t0_ns) as f64 * 1e-9
        });
        let duration = motion.duration().min(opts.seconds).min(imu_span);
        Ok(Flight {
            motion,
            room,
            t0_ns,
            end_ns: t0_ns + (duration * 1e9).round() as TimestampNs,
            duration,
            label,
            hard: matches!(opts.motion, MotionSource::Scenario(s) if s.hard()),
            copied_imu,
        })
    }

    /// The true state at absolute time `t_ns`.
    pub fn state_at(&self, t_ns: TimestampNs) -> MotionState {
        self.motion.state((t_ns - self.t0_ns) as f64 * 1e-9)
    }
}

/// `traj` from `start_s` after its first sample on (a later span of a long recording).
fn crop_start(
    traj: Trajectory,
    start_s: f64,
    path: &std::path::Path,
) -> Result<Trajectory, SimError> {
    if start_s <= 0.0 {
        return Ok(traj);
    }
    let (Some(&first), Some(&last)) = (traj.stamps_ns.first(), traj.stamps_ns.last()) else {
        return Ok(traj);
    };
    let from = first + (start_s * 1e9).round() as TimestampNs;
    let k = traj.stamps_ns.partition_point(|&t| t < from);
    if traj.len() - k < 2 {
        return Err(SimError::Invalid(format!(
            "{}: --start-s {start_s} is past the trajectory's end ({:.3} s long)",
            path.display(),
            (last - first) as f64 * 1e-9
        )));
    }
    Ok(Trajectory {
        stamps_ns: traj.stamps_ns[k..].to_vec(),
        poses: traj.poses[k..].to_vec(),
    })
}

/// Reads the IMU of `dir`, refusing one that starts more than 10 ms after `t0_ns` or ends
/// before it.
fn copied_imu(dir: &std::path::Path, t0_ns: TimestampNs) -> Result<CopiedImu, SimError> {
    let c = CopiedImu {
        dir: dir.to_path_buf(),
        seq: EurocSequence::open(dir, &ReadOptions::default())?,
    };
    let samples = c.samples();
    let (Some(first), Some(last)) = (samples.first(), samples.last()) else {
        return Err(SimError::Invalid(format!(
            "{}: no imu0/data.csv to copy",
            dir.display()
        )));
    };
    if first.t_ns > t0_ns + 10_000_000 || last.t_ns <= t0_ns {
        return Err(SimError::Invalid(format!(
            "{}: its IMU ({:.3}..{:.3} s) does not cover the start of the trajectory ({:.3} s)",
            dir.display(),
            first.t_ns as f64 * 1e-9,
            last.t_ns as f64 * 1e-9,
            t0_ns as f64 * 1e-9
        )));
    }
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    fn line(n: usize) -> Trajectory {
        Trajectory {
            stamps_ns: (0..n as i64)
                .map(|k| 1_000_000_000 + k * 10_000_000)
                .collect(),
            poses: (0..n)
                .map(|k| Isometry3::translation(k as f64 * 0.01, 0.0, 0.0))
                .collect(),
        }
    }

    #[test]
    fn a_start_offset_crops_the_recording_and_one_past_its_end_is_refused() {
        let p = std::path::Path::new("gt.csv");
        let t = crop_start(line(300), 1.0, p).unwrap();
        assert_eq!(t.stamps_ns[0], 2_000_000_000);
        assert_eq!(t.len(), 200);
        assert!((t.poses[0].translation.x - 1.0).abs() < 1e-12);
        assert_eq!(crop_start(line(300), 0.0, p).unwrap().len(), 300);
        let e = crop_start(line(300), 5.0, p).unwrap_err().to_string();
        assert!(
            e.contains("gt.csv") && e.contains("past the trajectory's end"),
            "{e}"
        );
    }
}
