//! Trajectory files: TUM (`t x y z qx qy qz qw`, seconds, x-y-z-w quaternion) and EuRoC
//! ground-truth CSV (ns, position, w-first quaternion, optional velocity and biases).
//!
//! A pose here is `T_w_b`: it maps body points into the world frame.

use std::io::Write as _;
use std::path::Path;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

use super::DatasetError;
use super::csv_rows::{check_increasing, read_rows};
use super::timestamp::{format_ns_as_seconds, parse_seconds_to_ns};
use crate::types::TimestampNs;

/// A timed sequence of poses `T_w_b`, timestamps strictly increasing.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectory {
    pub stamps_ns: Vec<TimestampNs>,
    pub poses: Vec<Isometry3<f64>>,
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.stamps_ns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.stamps_ns.is_empty()
    }

    pub fn push(&mut self, t_ns: TimestampNs, pose: Isometry3<f64>) {
        self.stamps_ns.push(t_ns);
        self.poses.push(pose);
    }

    /// Duration from the first to the last pose, seconds.
    pub fn span_s(&self) -> f64 {
        match (self.stamps_ns.first(), self.stamps_ns.last()) {
            (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
            _ => 0.0,
        }
    }
}

/// One EuRoC ground-truth row (`state_groundtruth_estimate0/data.csv`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundTruthState {
    pub t_ns: TimestampNs,
    /// `T_w_b`.
    pub pose: Isometry3<f64>,
    /// World-frame velocity, m/s.
    pub velocity: Option<Vector3<f64>>,
    /// Gyroscope bias, rad/s, and accelerometer bias, m/s^2 (IMU frame).
    pub gyro_bias: Option<Vector3<f64>>,
    pub accel_bias: Option<Vector3<f64>>,
}

/// The header EuRoC writes, reproduced so other tools recognise our files.
pub const EUROC_GT_HEADER: &str = "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]";

fn make_rotation(
    path: &Path,
    line: u64,
    w: f64,
    x: f64,
    y: f64,
    z: f64,
) -> Result<UnitQuaternion<f64>, DatasetError> {
    let q = Quaternion::new(w, x, y, z);
    let n = q.norm();
    if !(0.99..=1.01).contains(&n) {
        return Err(DatasetError::parse(
            path,
            line,
            format!("quaternion has norm {n:.6}, expected 1"),
        ));
    }
    Ok(UnitQuaternion::from_quaternion(q))
}

/// Reads an EuRoC ground-truth CSV with 8, 11 or 17 columns.
pub fn read_euroc_groundtruth(path: &Path) -> Result<Vec<GroundTruthState>, DatasetError> {
    let rows = read_rows(path, 8, 17)?;
    let mut out = Vec::with_capacity(rows.len());
    for row in &rows {
        let n = row.fields.len();
        if n != 8 && n != 11 && n != 17 {
            return Err(DatasetError::parse(
                path,
                row.line,
                format!("expected 8, 11 or 17 fields (pose, +velocity, +biases), found {n}"),
            ));
        }
        let t_ns = row.timestamp(path, 0)?;
        let mut v = [0.0; 16];
        for (i, slot) in v.iter_mut().enumerate().take(n - 1) {
            *slot = row.float(path, i + 1)?;
        }
        let q = make_rotation(path, row.line, v[3], v[4], v[5], v[6])?;
        let vec3 = |i: usize| Vector3::new(v[i], v[i + 1], v[i + 2]);
        out.push(GroundTruthState {
            t_ns,
            pose: Isometry3::from_parts(Translation3::from(vec3(0)), q),
            velocity: (n >= 11).then(|| vec3(7)),
            gyro_bias: (n == 17).then(|| vec3(10)),
            accel_bias: (n == 17).then(|| vec3(13)),
        });
    }
    check_increasing(path, rows.iter().zip(&out).map(|(r, s)| (r.line, s.t_ns)))?;
    Ok(out)
}

/// Writes EuRoC ground-truth CSV: 17 columns (missing velocity or biases written as zeros).
pub fn write_euroc_groundtruth(
    path: &Path,
    states: &[GroundTruthState],
) -> Result<(), DatasetError> {
    let mut w = create_file(path)?;
    let io = |e| DatasetError::io(path, e);
    writeln!(w, "{EUROC_GT_HEADER}").map_err(io)?;
    for s in states {
        write_groundtruth_row(&mut w, s).map_err(io)?;
    }
    w.flush().map_err(io)
}

/// One ground-truth CSV row (shared with the streaming EuRoC writer).
pub(crate) fn write_groundtruth_row(
    w: &mut impl std::io::Write,
    s: &GroundTruthState,
) -> std::io::Result<()> {
    let p = s.pose.translation.vector;
    let q = s.pose.rotation;
    let z = Vector3::zeros();
    let v = s.velocity.unwrap_or(z);
    let bg = s.gyro_bias.unwrap_or(z);
    let ba = s.accel_bias.unwrap_or(z);
    writeln!(
        w,
        "{},{:?},{:?},{:?},{:?},{:?},{:?},{:?},{:?},{:?},{:?},{:?},{:?},{:?},{:?},{:?},{:?}",
        s.t_ns,
        p.x,
        p.y,
        p.z,
        q.w,
        q.i,
        q.j,
        q.k,
        v.x,
        v.y,
        v.z,
        bg.x,
        bg.y,
        bg.z,
        ba.x,
        ba.y,
        ba.z
    )
}

/// Reads a TUM trajectory: `t x y z qx qy qz qw` per line, `#` comments, whitespace-separated.
pub fn read_tum(path: &Path) -> Result<Trajectory, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    let mut traj = Trajectory::default();
    let mut lines = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = (i + 1) as u64;
        let l = raw.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() != 8 {
            return Err(DatasetError::parse(
                path,
                line,
                format!(
                    "expected 8 whitespace-separated fields `t x y z qx qy qz qw`, found {}",
                    f.len()
                ),
            ));
        }
        let t = parse_seconds_to_ns(f[0]).ok_or_else(|| {
            DatasetError::parse(
                path,
                line,
                format!("timestamp `{}` is not a number of seconds", f[0]),
            )
        })?;
        let mut v = [0.0; 7];
        for (k, slot) in v.iter_mut().enumerate() {
            let s = f[k + 1];
            *slot = match s.parse::<f64>() {
                Ok(x) if x.is_finite() => x,
                _ => {
                    return Err(DatasetError::parse(
                        path,
                        line,
                        format!("field {} `{s}` is not a finite number", k + 2),
                    ));
                }
            };
        }
        let q = make_rotation(path, line, v[6], v[3], v[4], v[5])?;
        traj.push(
            t,
            Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), q),
        );
        lines.push(line);
    }
    check_increasing(path, lines.into_iter().zip(traj.stamps_ns.iter().copied()))?;
    Ok(traj)
}

/// Writes a TUM trajectory with exact nanosecond timestamps.
pub fn write_tum(path: &Path, traj: &Trajectory) -> Result<(), DatasetError> {
    let mut w = create_file(path)?;
    let io = |e| DatasetError::io(path, e);
    writeln!(w, "# timestamp[s] tx ty tz qx qy qz qw").map_err(io)?;
    for (t, p) in traj.stamps_ns.iter().zip(&traj.poses) {
        let v = p.translation.vector;
        let q = p.rotation;
        writeln!(
            w,
            "{} {:?} {:?} {:?} {:?} {:?} {:?} {:?}",
            format_ns_as_seconds(*t),
            v.x,
            v.y,
            v.z,
            q.i,
            q.j,
            q.k,
            q.w
        )
        .map_err(io)?;
    }
    w.flush().map_err(io)
}

/// Reads a trajectory in either format, chosen by content: comma-separated rows are EuRoC
/// ground-truth CSV, whitespace-separated rows are TUM.
pub fn read_trajectory(path: &Path) -> Result<Trajectory, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    let first = text
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty() && !l.starts_with('#'));
    match first {
        None => Err(DatasetError::layout(
            path,
            "no trajectory rows (empty file)",
        )),
        Some(l) if l.contains(',') => {
            let states = read_euroc_groundtruth(path)?;
            let mut t = Trajectory::default();
            for s in states {
                t.push(s.t_ns, s.pose);
            }
            Ok(t)
        }
        Some(_) => read_tum(path),
    }
}

/// Creates a file (and its parent folders) for buffered writing.
pub(crate) fn create_file(path: &Path) -> Result<std::io::BufWriter<std::fs::File>, DatasetError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
    }
    let f = std::fs::File::create(path).map_err(|e| DatasetError::io(path, e))?;
    Ok(std::io::BufWriter::new(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Trajectory {
        let mut t = Trajectory::default();
        for i in 0..5 {
            let a = i as f64 * 0.3;
            t.push(
                1_403_715_540_412_142_992 + i * 50_000_000,
                Isometry3::new(Vector3::new(a, -a, 0.5 * a), Vector3::new(0.1, a, -0.2)),
            );
        }
        t
    }

    #[test]
    fn tum_round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.tum");
        let t = sample();
        write_tum(&p, &t).unwrap();
        let back = read_tum(&p).unwrap();
        assert_eq!(back.stamps_ns, t.stamps_ns);
        for (a, b) in back.poses.iter().zip(&t.poses) {
            assert!((a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-15);
        }
        assert_eq!(read_trajectory(&p).unwrap().stamps_ns, t.stamps_ns);
    }

    #[test]
    fn euroc_groundtruth_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("gt.csv");
        let states: Vec<_> = sample()
            .stamps_ns
            .iter()
            .zip(sample().poses)
            .map(|(t, pose)| GroundTruthState {
                t_ns: *t,
                pose,
                velocity: Some(Vector3::new(1.0, 2.0, 3.0)),
                gyro_bias: Some(Vector3::new(1e-3, 2e-3, 3e-3)),
                accel_bias: Some(Vector3::new(-0.1, 0.2, 0.3)),
            })
            .collect();
        write_euroc_groundtruth(&p, &states).unwrap();
        let back = read_euroc_groundtruth(&p).unwrap();
        assert_eq!(back.len(), states.len());
        assert_eq!(back[3].velocity, states[3].velocity);
        assert_eq!(back[3].accel_bias, states[3].accel_bias);
        assert_eq!(read_trajectory(&p).unwrap().len(), 5);
    }

    #[test]
    fn bad_rows_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.tum");
        std::fs::write(&p, "# header\n1.0 0 0 0 0 0 0 1\n2.0 0 0 x 0 0 0 1\n").unwrap();
        let e = read_tum(&p).unwrap_err().to_string();
        assert!(e.contains("bad.tum:3") && e.contains("`x`"), "{e}");
        std::fs::write(&p, "1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n").unwrap();
        let e = read_tum(&p).unwrap_err().to_string();
        assert!(
            e.contains("bad.tum:2") && e.contains("strictly increase"),
            "{e}"
        );
        std::fs::write(&p, "1.0 0 0 0 0 0 0 3\n").unwrap();
        let e = read_tum(&p).unwrap_err().to_string();
        assert!(e.contains("norm"), "{e}");
        std::fs::write(&p, "1.0 0 0 0 0 0\n").unwrap();
        let e = read_tum(&p).unwrap_err().to_string();
        assert!(e.contains("bad.tum:1") && e.contains("found 6"), "{e}");
    }
}
