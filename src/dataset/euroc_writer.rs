//! Writer for EuRoC ASL folders, so sequences rpeod produces (the simulator, recordings) are read
//! by every tool that reads EuRoC: same folder names, CSV headers, ns timestamps, 8-bit grey PNG.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use image::GrayImage;

use super::DatasetError;
use super::sensor_yaml::{camera_yaml, imu_yaml, pose_sensor_yaml};
use super::trajectory::{EUROC_GT_HEADER, GroundTruthState, create_file, write_groundtruth_row};
use crate::calib::{CameraCalibration, ImuCalibration};
use crate::types::{ImuSample, TimestampNs};

type Csv = std::io::BufWriter<std::fs::File>;

/// What the writer is asked to produce.
pub struct WriterSetup<'a> {
    /// Calibrations of cam0 (and cam1 for stereo).
    pub cameras: &'a [CameraCalibration],
    pub imu: Option<&'a ImuCalibration>,
    pub groundtruth: bool,
    /// Goes into `body.yaml` and the sensor comments.
    pub comment: &'a str,
}

/// Streams a sequence to disk row by row; call [`EurocWriter::finish`] to flush.
pub struct EurocWriter {
    mav0: PathBuf,
    cams: Vec<(PathBuf, Csv, Option<TimestampNs>)>,
    imu: Option<(Csv, Option<TimestampNs>)>,
    gt: Option<(Csv, Option<TimestampNs>)>,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> DatasetError + '_ {
    move |e| DatasetError::io(path, e)
}

impl EurocWriter {
    /// Creates `<root>/mav0/...` with the sensor.yaml files and CSV headers.
    pub fn create(root: &Path, setup: &WriterSetup<'_>) -> Result<Self, DatasetError> {
        let mav0 = root.join("mav0");
        std::fs::create_dir_all(&mav0).map_err(io(&mav0))?;
        let body = mav0.join("body.yaml");
        std::fs::write(
            &body,
            format!(
                "%YAML:1.0\ncomment: {}\n",
                super::sensor_yaml::yaml_string(setup.comment)
            ),
        )
        .map_err(io(&body))?;
        let mut cams = Vec::new();
        for (i, calib) in setup.cameras.iter().enumerate() {
            let dir = mav0.join(format!("cam{i}"));
            let data = dir.join("data");
            std::fs::create_dir_all(&data).map_err(io(&data))?;
            let yaml = dir.join("sensor.yaml");
            std::fs::write(
                &yaml,
                camera_yaml(&format!("{} cam{i}", setup.comment), calib),
            )
            .map_err(io(&yaml))?;
            let csv_path = dir.join("data.csv");
            let mut csv = create_file(&csv_path)?;
            writeln!(csv, "#timestamp [ns],filename").map_err(io(&csv_path))?;
            cams.push((dir, csv, None));
        }
        let imu = match setup.imu {
            Some(calib) => {
                let dir = mav0.join("imu0");
                std::fs::create_dir_all(&dir).map_err(io(&dir))?;
                let yaml = dir.join("sensor.yaml");
                std::fs::write(&yaml, imu_yaml(setup.comment, calib)).map_err(io(&yaml))?;
                let csv_path = dir.join("data.csv");
                let mut csv = create_file(&csv_path)?;
                writeln!(
                    csv,
                    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
                )
                .map_err(io(&csv_path))?;
                Some((csv, None))
            }
            None => None,
        };
        let gt = if setup.groundtruth {
            let dir = mav0.join("state_groundtruth_estimate0");
            std::fs::create_dir_all(&dir).map_err(io(&dir))?;
            let yaml = dir.join("sensor.yaml");
            std::fs::write(
                &yaml,
                pose_sensor_yaml(
                    "visual-inertial",
                    "ground truth",
                    &nalgebra::Isometry3::identity(),
                ),
            )
            .map_err(io(&yaml))?;
            let csv_path = dir.join("data.csv");
            let mut csv = create_file(&csv_path)?;
            writeln!(csv, "{EUROC_GT_HEADER}").map_err(io(&csv_path))?;
            Some((csv, None))
        } else {
            None
        };
        Ok(EurocWriter {
            mav0,
            cams,
            imu,
            gt,
        })
    }

    fn ordered(
        path: &Path,
        last: &mut Option<TimestampNs>,
        t: TimestampNs,
    ) -> Result<(), DatasetError> {
        if last.is_some_and(|p| t <= p) {
            return Err(DatasetError::layout(
                path,
                format!(
                    "timestamp {t} written after {}: rows must strictly increase",
                    last.unwrap_or(0)
                ),
            ));
        }
        *last = Some(t);
        Ok(())
    }

    /// Writes camera `cam`'s frame at `t_ns` as `<t_ns>.png`.
    pub fn write_frame(
        &mut self,
        cam: usize,
        t_ns: TimestampNs,
        img: &GrayImage,
    ) -> Result<(), DatasetError> {
        let mav0 = self.mav0.clone();
        let (dir, csv, last) = self
            .cams
            .get_mut(cam)
            .ok_or_else(|| DatasetError::layout(&mav0, format!("no camera {cam} was set up")))?;
        Self::ordered(&dir.join("data.csv"), last, t_ns)?;
        let name = format!("{t_ns}.png");
        let png = dir.join("data").join(&name);
        img.save_with_format(&png, image::ImageFormat::Png)
            .map_err(|e| DatasetError::Image {
                path: png.clone(),
                msg: e.to_string(),
            })?;
        writeln!(csv, "{t_ns},{name}").map_err(io(&dir.join("data.csv")))
    }

    /// Appends one IMU sample.
    pub fn write_imu(&mut self, s: &ImuSample) -> Result<(), DatasetError> {
        let path = self.mav0.join("imu0/data.csv");
        let (csv, last) = self
            .imu
            .as_mut()
            .ok_or_else(|| DatasetError::layout(&path, "the writer was set up without an IMU"))?;
        Self::ordered(&path, last, s.t_ns)?;
        writeln!(
            csv,
            "{},{:?},{:?},{:?},{:?},{:?},{:?}",
            s.t_ns, s.gyro.x, s.gyro.y, s.gyro.z, s.accel.x, s.accel.y, s.accel.z
        )
        .map_err(io(&path))
    }

    /// Appends one ground-truth state.
    pub fn write_groundtruth(&mut self, s: &GroundTruthState) -> Result<(), DatasetError> {
        let path = self.mav0.join("state_groundtruth_estimate0/data.csv");
        let (csv, last) = self.gt.as_mut().ok_or_else(|| {
            DatasetError::layout(&path, "the writer was set up without ground truth")
        })?;
        Self::ordered(&path, last, s.t_ns)?;
        write_groundtruth_row(csv, s).map_err(io(&path))
    }

    /// Flushes every CSV.
    pub fn finish(mut self) -> Result<(), DatasetError> {
        let mav0 = self.mav0.clone();
        for (dir, csv, _) in &mut self.cams {
            csv.flush().map_err(io(&dir.join("data.csv")))?;
        }
        if let Some((csv, _)) = &mut self.imu {
            csv.flush().map_err(io(&mav0.join("imu0/data.csv")))?;
        }
        if let Some((csv, _)) = &mut self.gt {
            csv.flush()
                .map_err(io(&mav0.join("state_groundtruth_estimate0/data.csv")))?;
        }
        Ok(())
    }
}
