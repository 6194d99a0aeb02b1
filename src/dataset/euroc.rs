//! Reader for EuRoC MAV "ASL" dataset folders.
//!
//! Layout: `<seq>/mav0/{cam0,cam1}/{sensor.yaml,data.csv,data/*.png}`, `imu0/{sensor.yaml,data.csv}`,
//! `state_groundtruth_estimate0/{sensor.yaml,data.csv}`, optional `leica0/`, `body.yaml`.
//! Every stream is optional (some recordings hold only IMU and ground truth), but a present stream
//! must be well-formed: malformed rows are errors naming file and line. Rows whose image file is
//! missing are the one exception: real recordings have them (EuRoC's cam1 lists frames that were
//! never written), so they are dropped with a single warning per stream.

use std::path::{Path, PathBuf};

use image::GrayImage;
use nalgebra::Vector3;
use serde::Serialize;

use super::DatasetError;
use super::csv_rows::{check_increasing, read_rows};
use super::sensor_yaml::SensorYaml;
use super::trajectory::{GroundTruthState, Trajectory, read_euroc_groundtruth};
use crate::calib::{CameraCalibration, ImuCalibration};
use crate::types::{ImuSample, TimestampNs};

/// Choices the reader cannot make for the caller; the `[dataset]` config section.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReadOptions {
    /// cam0 and cam1 rows closer than this (ns) form a stereo pair.
    pub stereo_max_dt_ns: TimestampNs,
    /// Drop IMU rows with non-finite values (with one warning) instead of failing.
    pub skip_invalid_imu: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            stereo_max_dt_ns: 1_000_000,
            skip_invalid_imu: false,
        }
    }
}

impl ReadOptions {
    /// The first `[dataset]` key with a value the reader cannot use, and why.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        if self.stereo_max_dt_ns < 0 {
            return Some(("dataset.stereo_max_dt_ns", "must be >= 0".into()));
        }
        None
    }
}

/// One image row whose file exists.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageRow {
    pub t_ns: TimestampNs,
    pub path: PathBuf,
}

/// One camera: calibration and the frames that exist on disk.
#[derive(Debug, Clone)]
pub struct CameraStream {
    pub calib: CameraCalibration,
    pub frames: Vec<ImageRow>,
    /// Rows in data.csv, including skipped ones.
    pub listed_rows: usize,
    /// Rows skipped because their image file does not exist.
    pub missing_files: usize,
}

/// The IMU stream.
#[derive(Debug, Clone)]
pub struct ImuStream {
    /// `None` when the folder has no `imu0/sensor.yaml`.
    pub calib: Option<ImuCalibration>,
    pub samples: Vec<ImuSample>,
    /// Rows dropped for non-finite values (only with `skip_invalid_imu`).
    pub skipped_invalid: usize,
}

/// A synchronised stereo frame: indices into `cam0.frames` and `cam1.frames`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StereoPair {
    pub t_ns: TimestampNs,
    pub left: usize,
    pub right: usize,
}

/// A whole ASL sequence, indexed but with images not yet decoded.
#[derive(Debug, Clone)]
pub struct EurocSequence {
    /// The folder that holds `mav0`.
    pub root: PathBuf,
    pub name: String,
    pub cam0: Option<CameraStream>,
    pub cam1: Option<CameraStream>,
    pub imu: Option<ImuStream>,
    pub groundtruth: Option<Vec<GroundTruthState>>,
    /// Leica laser-tracker positions (`leica0`), world frame, metres.
    pub leica: Option<Vec<(TimestampNs, Vector3<f64>)>>,
    pub stereo_pairs: Vec<StereoPair>,
    pub body_comment: Option<String>,
    /// Everything the reader skipped or doubted, in the words it logged them.
    pub warnings: Vec<String>,
}

impl EurocSequence {
    /// Opens an ASL folder: `path` may be the sequence folder or its `mav0`.
    pub fn open(path: &Path, opts: &ReadOptions) -> Result<Self, DatasetError> {
        if !path.exists() {
            return Err(DatasetError::layout(path, "no such file or folder"));
        }
        let (root, mav0) = if path.file_name().is_some_and(|n| n == "mav0") && path.is_dir() {
            (
                path.parent().unwrap_or(Path::new(".")).to_path_buf(),
                path.to_path_buf(),
            )
        } else {
            (path.to_path_buf(), path.join("mav0"))
        };
        if !mav0.is_dir() {
            return Err(DatasetError::layout(
                path,
                "not an EuRoC ASL sequence: it has no `mav0` folder (expected mav0/cam0, mav0/imu0, ...)",
            ));
        }
        let name = root
            .canonicalize()
            .ok()
            .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| root.display().to_string());
        let mut warnings = Vec::new();

        let cam0 = read_camera(&mav0.join("cam0"), &mut warnings)?;
        let cam1 = read_camera(&mav0.join("cam1"), &mut warnings)?;
        let imu = read_imu(&mav0.join("imu0"), opts, &mut warnings)?;
        let gt_csv = mav0.join("state_groundtruth_estimate0/data.csv");
        let groundtruth = if gt_csv.is_file() {
            Some(read_euroc_groundtruth(&gt_csv)?)
        } else {
            None
        };
        let leica_csv = mav0.join("leica0/data.csv");
        let leica = if leica_csv.is_file() {
            Some(read_leica(&leica_csv)?)
        } else {
            None
        };
        let body_yaml = mav0.join("body.yaml");
        let body_comment = if body_yaml.is_file() {
            SensorYaml::read(&body_yaml)?.string("comment")
        } else {
            None
        };
        if cam0.is_none() && cam1.is_none() && imu.is_none() && groundtruth.is_none() {
            return Err(DatasetError::layout(
                &mav0,
                "holds none of cam0/, cam1/, imu0/ or state_groundtruth_estimate0/ with a data.csv",
            ));
        }
        let stereo_pairs = match (&cam0, &cam1) {
            (Some(l), Some(r)) => match_stereo(&l.frames, &r.frames, opts.stereo_max_dt_ns),
            _ => Vec::new(),
        };
        Ok(EurocSequence {
            root,
            name,
            cam0,
            cam1,
            imu,
            groundtruth,
            leica,
            stereo_pairs,
            body_comment,
            warnings,
        })
    }

    /// Ground truth as a pose trajectory (empty when the folder has none).
    pub fn groundtruth_trajectory(&self) -> Trajectory {
        let mut t = Trajectory::default();
        for s in self.groundtruth.iter().flatten() {
            t.push(s.t_ns, s.pose);
        }
        t
    }

    /// Time span of the camera stream(s) (cam0 first), else of the IMU, in ns.
    pub fn time_span_ns(&self) -> Option<(TimestampNs, TimestampNs)> {
        let cam = self.cam0.as_ref().or(self.cam1.as_ref());
        if let Some(c) = cam
            && let (Some(a), Some(b)) = (c.frames.first(), c.frames.last())
        {
            return Some((a.t_ns, b.t_ns));
        }
        let imu = self.imu.as_ref()?;
        Some((imu.samples.first()?.t_ns, imu.samples.last()?.t_ns))
    }

    /// The numbers `rpeod info` prints.
    pub fn summary(&self) -> SequenceSummary {
        let span = |a: TimestampNs, b: TimestampNs| (b - a) as f64 * 1e-9;
        let imu = self.imu.as_ref();
        let imu_samples = imu.map_or(0, |i| i.samples.len());
        let imu_span_s = imu
            .and_then(|i| Some(span(i.samples.first()?.t_ns, i.samples.last()?.t_ns)))
            .unwrap_or(0.0);
        let imu_rate_hz = if imu_samples > 1 && imu_span_s > 0.0 {
            (imu_samples - 1) as f64 / imu_span_s
        } else {
            0.0
        };
        let gt = self.groundtruth.as_ref();
        SequenceSummary {
            sequence: self.name.clone(),
            path: self.root.display().to_string(),
            cam0_frames: self.cam0.as_ref().map_or(0, |c| c.frames.len()),
            cam1_frames: self.cam1.as_ref().map_or(0, |c| c.frames.len()),
            cam0_rows_skipped: self.cam0.as_ref().map_or(0, |c| c.missing_files),
            cam1_rows_skipped: self.cam1.as_ref().map_or(0, |c| c.missing_files),
            stereo_pairs: self.stereo_pairs.len(),
            imu_samples,
            imu_rate_hz,
            imu_span_s,
            imu_rows_skipped: imu.map_or(0, |i| i.skipped_invalid),
            duration_s: self.time_span_ns().map_or(0.0, |(a, b)| span(a, b)),
            start_ns: self.time_span_ns().map(|s| s.0),
            has_groundtruth: gt.is_some_and(|g| !g.is_empty()),
            groundtruth_rows: gt.map_or(0, |g| g.len()),
            groundtruth_span_s: gt
                .and_then(|g| Some(span(g.first()?.t_ns, g.last()?.t_ns)))
                .unwrap_or(0.0),
            groundtruth_has_biases: gt.is_some_and(|g| g.iter().all(|s| s.gyro_bias.is_some())),
            leica_rows: self.leica.as_ref().map_or(0, |l| l.len()),
            body: self.body_comment.clone(),
            calibration: CalibrationSummary {
                cam0: self.cam0.as_ref().map(|c| c.calib.clone()),
                cam1: self.cam1.as_ref().map(|c| c.calib.clone()),
                imu: imu.and_then(|i| i.calib.clone()),
            },
            warnings: self.warnings.clone(),
        }
    }
}

/// What `rpeod info --json` prints. Durations in seconds, rates in Hz.
#[derive(Debug, Clone, Serialize)]
pub struct SequenceSummary {
    pub sequence: String,
    pub path: String,
    pub cam0_frames: usize,
    pub cam1_frames: usize,
    pub cam0_rows_skipped: usize,
    pub cam1_rows_skipped: usize,
    pub stereo_pairs: usize,
    pub imu_samples: usize,
    pub imu_rate_hz: f64,
    pub imu_span_s: f64,
    pub imu_rows_skipped: usize,
    /// Span of the camera frames (of the IMU when there are no cameras).
    pub duration_s: f64,
    pub start_ns: Option<TimestampNs>,
    pub has_groundtruth: bool,
    pub groundtruth_rows: usize,
    pub groundtruth_span_s: f64,
    pub groundtruth_has_biases: bool,
    pub leica_rows: usize,
    pub body: Option<String>,
    pub calibration: CalibrationSummary,
    pub warnings: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct CalibrationSummary {
    pub cam0: Option<CameraCalibration>,
    pub cam1: Option<CameraCalibration>,
    pub imu: Option<ImuCalibration>,
}

fn warn(warnings: &mut Vec<String>, msg: String) {
    tracing::warn!("{msg}");
    warnings.push(msg);
}

fn read_camera(
    dir: &Path,
    warnings: &mut Vec<String>,
) -> Result<Option<CameraStream>, DatasetError> {
    let csv = dir.join("data.csv");
    if !csv.is_file() {
        if dir.is_dir() {
            return Err(DatasetError::layout(dir, "camera folder has no data.csv"));
        }
        return Ok(None);
    }
    let yaml = dir.join("sensor.yaml");
    if !yaml.is_file() {
        return Err(DatasetError::layout(
            &yaml,
            "missing: a camera needs its calibration (resolution, intrinsics, distortion, T_BS)",
        ));
    }
    let calib = SensorYaml::read(&yaml)?.camera()?;
    let rows = read_rows(&csv, 2, 2)?;
    let mut stamps = Vec::with_capacity(rows.len());
    let mut frames = Vec::with_capacity(rows.len());
    let mut missing: Vec<(u64, String)> = Vec::new();
    for row in &rows {
        let t_ns = row.timestamp(&csv, 0)?;
        stamps.push((row.line, t_ns));
        let name = &row.fields[1];
        if name.is_empty() {
            return Err(DatasetError::parse(&csv, row.line, "empty image file name"));
        }
        let path = dir.join("data").join(name);
        if path.is_file() {
            frames.push(ImageRow { t_ns, path });
        } else {
            missing.push((row.line, name.to_string()));
        }
    }
    check_increasing(&csv, stamps)?;
    if let Some((line, name)) = missing.first() {
        warn(
            warnings,
            format!(
                "{}: {} of {} rows name image files that do not exist (first: line {line}, data/{name}); those rows are skipped",
                csv.display(),
                missing.len(),
                rows.len()
            ),
        );
    }
    Ok(Some(CameraStream {
        calib,
        frames,
        listed_rows: rows.len(),
        missing_files: missing.len(),
    }))
}

fn read_imu(
    dir: &Path,
    opts: &ReadOptions,
    warnings: &mut Vec<String>,
) -> Result<Option<ImuStream>, DatasetError> {
    let csv = dir.join("data.csv");
    if !csv.is_file() {
        return Ok(None);
    }
    let yaml = dir.join("sensor.yaml");
    let calib = if yaml.is_file() {
        Some(SensorYaml::read(&yaml)?.imu()?)
    } else {
        None
    };
    let rows = read_rows(&csv, 7, 7)?;
    let mut samples = Vec::with_capacity(rows.len());
    let mut stamps = Vec::with_capacity(rows.len());
    let mut skipped: Vec<u64> = Vec::new();
    for row in &rows {
        let t_ns = row.timestamp(&csv, 0)?;
        let mut v = [0.0; 6];
        let mut bad = None;
        for (i, slot) in v.iter_mut().enumerate() {
            match row.float(&csv, i + 1) {
                Ok(x) => *slot = x,
                Err(e) => {
                    bad = Some(e);
                    break;
                }
            }
        }
        if let Some(e) = bad {
            // Only non-finite values may be skipped; text that is not a number is always an error.
            let non_finite = row
                .fields
                .iter()
                .skip(1)
                .any(|f| f.parse::<f64>().is_ok_and(|x| !x.is_finite()));
            if opts.skip_invalid_imu && non_finite {
                skipped.push(row.line);
                continue;
            }
            return Err(e);
        }
        stamps.push((row.line, t_ns));
        samples.push(ImuSample {
            t_ns,
            gyro: Vector3::new(v[0], v[1], v[2]),
            accel: Vector3::new(v[3], v[4], v[5]),
        });
    }
    check_increasing(&csv, stamps)?;
    if let Some(first) = skipped.first() {
        warn(
            warnings,
            format!(
                "{}: {} rows with non-finite values skipped (first: line {first})",
                csv.display(),
                skipped.len()
            ),
        );
    }
    Ok(Some(ImuStream {
        calib,
        samples,
        skipped_invalid: skipped.len(),
    }))
}

fn read_leica(csv: &Path) -> Result<Vec<(TimestampNs, Vector3<f64>)>, DatasetError> {
    let rows = read_rows(csv, 4, 4)?;
    let mut out = Vec::with_capacity(rows.len());
    for row in &rows {
        out.push((
            row.timestamp(csv, 0)?,
            Vector3::new(row.float(csv, 1)?, row.float(csv, 2)?, row.float(csv, 3)?),
        ));
    }
    check_increasing(csv, rows.iter().zip(&out).map(|(r, o)| (r.line, o.0)))?;
    Ok(out)
}

/// Pairs each left frame with the nearest right frame within `max_dt`; both lists are sorted, so
/// one forward pass suffices and each right frame is used at most once.
fn match_stereo(left: &[ImageRow], right: &[ImageRow], max_dt: TimestampNs) -> Vec<StereoPair> {
    let mut pairs = Vec::with_capacity(left.len().min(right.len()));
    let mut j = 0;
    for (i, l) in left.iter().enumerate() {
        while j + 1 < right.len()
            && (right[j + 1].t_ns - l.t_ns).abs() <= (right[j].t_ns - l.t_ns).abs()
        {
            j += 1;
        }
        let Some(r) = right.get(j) else { break };
        if (r.t_ns - l.t_ns).abs() <= max_dt
            && pairs.last().is_none_or(|p: &StereoPair| p.right != j)
        {
            pairs.push(StereoPair {
                t_ns: l.t_ns,
                left: i,
                right: j,
            });
        }
    }
    pairs
}

/// Decodes one image as 8-bit grey, checking its size against the calibration.
///
/// Colour or 16-bit PNGs are converted to 8-bit luma (EuRoC's cameras are 8-bit grey; other
/// recorders are not always).
pub fn load_image(
    path: &Path,
    calib: Option<&CameraCalibration>,
) -> Result<GrayImage, DatasetError> {
    let img = image::ImageReader::open(path)
        .map_err(|e| DatasetError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DatasetError::io(path, e))?
        .decode()
        .map_err(|e| DatasetError::Image {
            path: path.to_path_buf(),
            msg: e.to_string(),
        })?;
    let grey = match img {
        image::DynamicImage::ImageLuma8(g) => g,
        other => other.to_luma8(),
    };
    if let Some(c) = calib
        && (grey.width(), grey.height()) != (c.width, c.height)
    {
        return Err(DatasetError::Image {
            path: path.to_path_buf(),
            msg: format!(
                "image is {}x{} but the calibration says {}x{}",
                grey.width(),
                grey.height(),
                c.width,
                c.height
            ),
        });
    }
    Ok(grey)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(ts: &[i64]) -> Vec<ImageRow> {
        ts.iter()
            .map(|&t| ImageRow {
                t_ns: t,
                path: PathBuf::new(),
            })
            .collect()
    }

    #[test]
    fn stereo_matching_pairs_nearest_within_tolerance() {
        let l = rows(&[0, 50, 100, 150, 200]);
        let r = rows(&[1, 49, 120, 151, 400]);
        let p = match_stereo(&l, &r, 2);
        let idx: Vec<_> = p.iter().map(|p| (p.left, p.right)).collect();
        assert_eq!(idx, vec![(0, 0), (1, 1), (3, 3)]);
        assert!(match_stereo(&l, &[], 2).is_empty());
    }
}
