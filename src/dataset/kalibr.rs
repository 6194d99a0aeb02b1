//! Kalibr calibrations as users have them: `camchain-imucam.yaml` (cameras, their extrinsics to
//! the IMU and the camera-IMU time shift) and `imu.yaml` (noise densities, random walks, rate).
//!
//! Conventions, as Kalibr writes them: `T_cam_imu` maps IMU-frame points into the camera frame
//! (so rpeod's `T_B_S` for a camera is its inverse, the body being the IMU); `T_cn_cnm1` maps
//! camera n-1 into camera n; `timeshift_cam_imu` is the shift such that `t_imu = t_cam + shift`,
//! which is rpeod's time offset `td`; `T_i_b` in `imu.yaml` maps the body into the IMU frame.
//!
//! The copies other tools keep are read too: OpenVINS-style files start with the OpenCV directive
//! `%YAML:1.0` (dropped, as in `sensor_yaml`), may give `T_imu_cam` instead of `T_cam_imu`, and may
//! wrap a matrix as one flat list of 16 numbers or rows over several lines.

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use yaml_rust2::Yaml;

use super::DatasetError;
use super::sensor_yaml::{as_f64, distortion, intrinsics, load_yaml, resolution};
use crate::calib::{CameraCalibration, Distortion, ImuCalibration, Intrinsics};

/// `T_cn_cnm1` may disagree with the pair of `T_cam_imu` it is implied by: Kalibr estimates
/// both, and a user may have edited one. Past these the importer warns.
pub const BASELINE_CHECK_M: f64 = 1e-3;
pub const BASELINE_CHECK_DEG: f64 = 0.1;

/// One camera of a camchain, without a frame rate (Kalibr does not record one).
#[derive(Debug, Clone, PartialEq)]
pub struct KalibrCamera {
    /// The camchain's key, `cam0`, `cam1`, ...
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    /// `T_B_S`: camera optical frame -> body (IMU) frame.
    pub t_b_s: Isometry3<f64>,
    /// `timeshift_cam_imu` in seconds: `t_imu = t_cam + shift`.
    pub timeshift_cam_imu_s: f64,
    /// `T_cn_cnm1` as written (camera n-1 -> camera n), when the file has it.
    pub t_cn_cnm1: Option<Isometry3<f64>>,
    pub rostopic: Option<String>,
}

impl KalibrCamera {
    /// The calibration rpeod uses, with the frame rate that the camera's configuration or the
    /// sequence supplies.
    pub fn calibration(&self, rate_hz: f64) -> CameraCalibration {
        CameraCalibration {
            width: self.width,
            height: self.height,
            rate_hz,
            intrinsics: self.intrinsics,
            distortion: self.distortion,
            t_b_s: self.t_b_s,
        }
    }
}

/// A parsed `camchain-imucam.yaml`.
#[derive(Debug, Clone)]
pub struct KalibrCamchain {
    pub path: PathBuf,
    /// In file order of their names: `cam0` first.
    pub cameras: Vec<KalibrCamera>,
    /// Cross-check findings (`T_cn_cnm1` against the extrinsics pair, unequal time shifts).
    pub warnings: Vec<String>,
}

impl KalibrCamchain {
    pub fn read(path: &Path) -> Result<Self, DatasetError> {
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        Self::parse(path, &text)
    }

    /// Parses camchain text (the path only labels errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self, DatasetError> {
        let doc = load_yaml(path, text)?;
        let Yaml::Hash(map) = &doc else {
            return Err(DatasetError::layout(
                path,
                "expected a mapping of cameras (cam0, cam1, ...)",
            ));
        };
        let mut names: Vec<(u32, String)> = map
            .keys()
            .filter_map(|k| k.as_str())
            .filter_map(|k| {
                k.strip_prefix("cam")
                    .and_then(|n| n.parse::<u32>().ok())
                    .map(|n| (n, k.to_string()))
            })
            .collect();
        names.sort();
        if names.is_empty() {
            return Err(DatasetError::layout(
                path,
                "no camera found (expected keys cam0, cam1, ...)",
            ));
        }
        for (i, (n, name)) in names.iter().enumerate() {
            if *n as usize != i {
                return Err(DatasetError::yaml(
                    path,
                    name,
                    format!("cameras must be numbered from cam0 without gaps (missing cam{i})"),
                ));
            }
        }
        let mut cameras = Vec::with_capacity(names.len());
        for (_, name) in &names {
            let node = Node {
                path,
                prefix: name.clone(),
                yaml: &doc[name.as_str()],
            };
            cameras.push(node.camera(name)?);
        }
        let warnings = cross_check(&cameras);
        Ok(KalibrCamchain {
            path: path.to_path_buf(),
            cameras,
            warnings,
        })
    }

    /// The camera-IMU time offset rpeod uses (`t_imu = t_cam + td`): cam0's `timeshift_cam_imu`.
    pub fn time_offset_s(&self) -> f64 {
        self.cameras[0].timeshift_cam_imu_s
    }
}

/// Reads Kalibr's `imu.yaml`: either flat (the file given to `kalibr_calibrate_imu_camera`) or
/// with the figures under `imu0:` (the results file and OpenVINS's copies). Its rate comes from
/// `update_rate`, its extrinsics from `T_i_b` (identity when absent).
pub fn read_imu_yaml(path: &Path) -> Result<ImuCalibration, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    parse_imu_yaml(path, &text)
}

/// [`read_imu_yaml`] on text (the path only labels errors).
pub fn parse_imu_yaml(path: &Path, text: &str) -> Result<ImuCalibration, DatasetError> {
    let doc = load_yaml(path, text)?;
    if !matches!(doc, Yaml::Hash(_)) {
        return Err(DatasetError::layout(path, "expected a mapping of keys"));
    }
    let (yaml, prefix) = if matches!(doc["imu0"], Yaml::Hash(_)) {
        (&doc["imu0"], "imu0".to_string())
    } else {
        (&doc, String::new())
    };
    let node = Node { path, prefix, yaml };
    let t_i_b = match node.get("T_i_b") {
        Some(_) => node.matrix("T_i_b")?,
        None => Isometry3::identity(),
    };
    Ok(ImuCalibration {
        rate_hz: node.positive("update_rate")?,
        gyro_noise_density: node.positive("gyroscope_noise_density")?,
        gyro_random_walk: node.positive("gyroscope_random_walk")?,
        accel_noise_density: node.positive("accelerometer_noise_density")?,
        accel_random_walk: node.positive("accelerometer_random_walk")?,
        t_b_s: t_i_b.inverse(),
    })
}

/// `[calibration]`: Kalibr files that replace every opened sequence's `sensor.yaml` figures (the
/// global `--camchain` / `--imu-yaml` options take precedence).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationConfig {
    /// Kalibr `camchain-imucam.yaml`.
    pub camchain: Option<PathBuf>,
    /// Kalibr `imu.yaml`.
    pub imu: Option<PathBuf>,
}

/// An imported calibration that replaces a sequence's `sensor.yaml` figures: what
/// `--camchain` / `--imu-yaml` give every subcommand.
#[derive(Debug, Clone, Default)]
pub struct CalibrationOverride {
    pub camchain: Option<KalibrCamchain>,
    pub imu: Option<ImuCalibration>,
}

impl CalibrationOverride {
    /// Reads the files that are named.
    pub fn read(camchain: Option<&Path>, imu_yaml: Option<&Path>) -> Result<Self, DatasetError> {
        Ok(CalibrationOverride {
            camchain: camchain.map(KalibrCamchain::read).transpose()?,
            imu: imu_yaml.map(read_imu_yaml).transpose()?,
        })
    }

    pub fn is_empty(&self) -> bool {
        self.camchain.is_none() && self.imu.is_none()
    }

    /// The camchain's time offset (`t_imu = t_cam + td`), when a camchain is given.
    pub fn time_offset_s(&self) -> Option<f64> {
        self.camchain.as_ref().map(KalibrCamchain::time_offset_s)
    }

    /// Replaces the sequence's calibrations. A camera keeps its `sensor.yaml` frame rate (Kalibr
    /// records none); a camchain camera whose resolution differs from the folder's calibration is
    /// refused with both sizes named, and a folder camera the camchain lacks is left as it was
    /// (with a warning).
    pub fn apply(&self, seq: &mut super::EurocSequence) -> Result<(), DatasetError> {
        if let Some(chain) = &self.camchain {
            seq.warnings.extend(
                chain
                    .warnings
                    .iter()
                    .map(|w| format!("{}: {w}", chain.path.display())),
            );
            for (i, stream) in [&mut seq.cam0, &mut seq.cam1].into_iter().enumerate() {
                let Some(stream) = stream.as_mut() else {
                    continue;
                };
                let Some(cam) = chain.cameras.get(i) else {
                    seq.warnings.push(format!(
                        "{}: has no cam{i}; cam{i} keeps its sensor.yaml calibration",
                        chain.path.display()
                    ));
                    continue;
                };
                let old = &stream.calib;
                if (cam.width, cam.height) != (old.width, old.height) {
                    return Err(DatasetError::yaml(
                        &chain.path,
                        &format!("cam{i}.resolution"),
                        format!(
                            "{}x{} does not match the sequence's cam{i} ({}x{})",
                            cam.width, cam.height, old.width, old.height
                        ),
                    ));
                }
                stream.calib = cam.calibration(old.rate_hz);
            }
        }
        if let (Some(imu), Some(stream)) = (&self.imu, seq.imu.as_mut()) {
            stream.calib = Some(imu.clone());
        }
        Ok(())
    }
}

impl CalibrationOverride {
    /// A sequence without data that holds only the imported calibration, for live sensors:
    /// the cameras of the camchain (at `rate_hz`, Kalibr records no rate) and the IMU noise
    /// model of `imu.yaml`, both required. `root` labels messages.
    pub fn calibration_sequence(
        &self,
        root: &Path,
        rate_hz: f64,
    ) -> Result<super::EurocSequence, DatasetError> {
        let chain = self.camchain.as_ref().ok_or_else(|| {
            DatasetError::layout(root, "live cameras need a calibration: --camchain FILE")
        })?;
        let imu = self.imu.clone().ok_or_else(|| {
            DatasetError::layout(
                root,
                "live cameras need an IMU noise model: --imu-yaml FILE",
            )
        })?;
        let camera = |i: usize| {
            chain.cameras.get(i).map(|c| super::euroc::CameraStream {
                calib: c.calibration(rate_hz),
                frames: Vec::new(),
                listed_rows: 0,
                missing_files: 0,
            })
        };
        Ok(super::EurocSequence {
            root: root.to_path_buf(),
            name: chain.path.display().to_string(),
            cam0: camera(0),
            cam1: camera(1),
            imu: Some(super::euroc::ImuStream {
                calib: Some(imu),
                samples: Vec::new(),
                skipped_invalid: 0,
            }),
            groundtruth: None,
            leica: None,
            stereo_pairs: Vec::new(),
            body_comment: None,
            warnings: chain
                .warnings
                .iter()
                .map(|w| format!("{}: {w}", chain.path.display()))
                .collect(),
        })
    }
}

/// A mapping inside a file, with its key path for error messages (`cam1.intrinsics`).
struct Node<'a> {
    path: &'a Path,
    prefix: String,
    yaml: &'a Yaml,
}

impl Node<'_> {
    fn key(&self, key: &str) -> String {
        if self.prefix.is_empty() {
            key.to_string()
        } else {
            format!("{}.{key}", self.prefix)
        }
    }

    fn err(&self, key: &str, msg: impl Into<String>) -> DatasetError {
        DatasetError::yaml(self.path, &self.key(key), msg)
    }

    fn get(&self, key: &str) -> Option<&Yaml> {
        match &self.yaml[key] {
            Yaml::BadValue | Yaml::Null => None,
            v => Some(v),
        }
    }

    fn required(&self, key: &str) -> Result<&Yaml, DatasetError> {
        self.get(key).ok_or_else(|| self.err(key, "missing"))
    }

    fn string(&self, key: &str) -> Result<Option<String>, DatasetError> {
        match self.get(key) {
            None => Ok(None),
            Some(v) => v
                .as_str()
                .map(|s| Some(s.to_string()))
                .ok_or_else(|| self.err(key, "expected a string")),
        }
    }

    fn number(&self, key: &str) -> Result<f64, DatasetError> {
        let v = as_f64(self.required(key)?).ok_or_else(|| self.err(key, "expected a number"))?;
        if !v.is_finite() {
            return Err(self.err(key, "must be finite"));
        }
        Ok(v)
    }

    fn positive(&self, key: &str) -> Result<f64, DatasetError> {
        let v = self.number(key)?;
        if v > 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, "must be a positive number"))
        }
    }

    /// A list of numbers, nested lists flattened (matrices as rows or one flat list).
    fn numbers(&self, key: &str) -> Result<Vec<f64>, DatasetError> {
        let v = self.required(key)?;
        let mut out = Vec::new();
        flatten(v, &mut out).ok_or_else(|| self.err(key, "expected a list of numbers"))?;
        if out.iter().any(|v| !v.is_finite()) {
            return Err(self.err(key, "contains a non-finite number"));
        }
        Ok(out)
    }

    fn exactly(&self, key: &str, n: usize) -> Result<Vec<f64>, DatasetError> {
        let v = self.numbers(key)?;
        if v.len() != n {
            return Err(self.err(key, format!("expected {n} numbers, got {}", v.len())));
        }
        Ok(v)
    }

    fn matrix(&self, key: &str) -> Result<Isometry3<f64>, DatasetError> {
        let v = self.exactly(key, 16)?;
        crate::calib::isometry_from_row_major(&v).map_err(|e| self.err(key, e.to_string()))
    }

    fn camera(&self, name: &str) -> Result<KalibrCamera, DatasetError> {
        if !matches!(self.yaml, Yaml::Hash(_)) {
            return Err(DatasetError::yaml(self.path, name, "expected a mapping"));
        }
        let model = self
            .string("camera_model")?
            .unwrap_or_else(|| "pinhole".into());
        if model != "pinhole" {
            return Err(self.err(
                "camera_model",
                format!("`{model}` is not supported (expected `pinhole`)"),
            ));
        }
        let (width, height) =
            resolution(&self.exactly("resolution", 2)?).map_err(|m| self.err("resolution", m))?;
        let intrinsics =
            intrinsics(&self.exactly("intrinsics", 4)?).map_err(|m| self.err("intrinsics", m))?;
        let model = self
            .string("distortion_model")?
            .ok_or_else(|| self.err("distortion_model", "missing"))?;
        let d = self.numbers("distortion_coeffs")?;
        let distortion = match distortion(&model, &d) {
            Some(d) => d,
            None if matches!(
                model.as_str(),
                "radtan" | "radial-tangential" | "equidistant" | "equi"
            ) =>
            {
                return Err(self.err(
                    "distortion_coeffs",
                    format!("expected 4 numbers for `{model}`, got {}", d.len()),
                ));
            }
            None => {
                return Err(self.err(
                    "distortion_model",
                    format!("`{model}` is not supported (expected `radtan` or `equidistant`)"),
                ));
            }
        };
        let t_b_s = match (self.get("T_cam_imu"), self.get("T_imu_cam")) {
            (Some(_), Some(_)) => {
                return Err(self.err("T_cam_imu", "both T_cam_imu and T_imu_cam given; keep one"));
            }
            (Some(_), None) => self.matrix("T_cam_imu")?.inverse(),
            (None, Some(_)) => self.matrix("T_imu_cam")?,
            (None, None) => return Err(self.err("T_cam_imu", "missing")),
        };
        let timeshift_cam_imu_s = match self.get("timeshift_cam_imu") {
            Some(_) => self.number("timeshift_cam_imu")?,
            None => 0.0,
        };
        let t_cn_cnm1 = match self.get("T_cn_cnm1") {
            Some(_) => Some(self.matrix("T_cn_cnm1")?),
            None => None,
        };
        Ok(KalibrCamera {
            name: name.to_string(),
            width,
            height,
            intrinsics,
            distortion,
            t_b_s,
            timeshift_cam_imu_s,
            t_cn_cnm1,
            rostopic: self.string("rostopic")?,
        })
    }
}

fn flatten(v: &Yaml, out: &mut Vec<f64>) -> Option<()> {
    match v {
        Yaml::Array(items) => {
            for item in items {
                flatten(item, out)?;
            }
            Some(())
        }
        other => {
            out.push(as_f64(other)?);
            Some(())
        }
    }
}

/// `T_cn_cnm1` against the one the two `T_cam_imu` imply, and time shifts that differ (rpeod
/// applies one time offset to every camera).
fn cross_check(cameras: &[KalibrCamera]) -> Vec<String> {
    let mut warnings = Vec::new();
    for pair in cameras.windows(2) {
        let (prev, cur) = (&pair[0], &pair[1]);
        if let Some(written) = cur.t_cn_cnm1 {
            // T_cn_cnm1 = T_cn_b * T_b_cnm1.
            let implied = cur.t_b_s.inverse() * prev.t_b_s;
            let d = written.inverse() * implied;
            let dt = d.translation.vector.norm();
            let dr = d.rotation.angle().to_degrees();
            if dt > BASELINE_CHECK_M || dr > BASELINE_CHECK_DEG {
                warnings.push(format!(
                    "{}.T_cn_cnm1 disagrees with the T_cam_imu of {} and {} by {:.2} mm / \
                     {:.3} deg (warned past {} mm / {} deg); the T_cam_imu pair is used",
                    cur.name,
                    prev.name,
                    cur.name,
                    dt * 1e3,
                    dr,
                    BASELINE_CHECK_M * 1e3,
                    BASELINE_CHECK_DEG
                ));
            }
        }
    }
    if let Some(first) = cameras.first() {
        for c in &cameras[1..] {
            if c.timeshift_cam_imu_s != first.timeshift_cam_imu_s {
                warnings.push(format!(
                    "{}.timeshift_cam_imu ({} s) differs from {}'s ({} s); {}'s is used for all cameras",
                    c.name,
                    c.timeshift_cam_imu_s,
                    first.name,
                    first.timeshift_cam_imu_s,
                    first.name
                ));
            }
        }
    }
    warnings
}

#[cfg(test)]
mod tests {
    use super::*;

    const CHAIN: &str = "\
cam0:
  T_cam_imu:
  - [0.0, -1.0, 0.0, 0.1]
  - [1.0, 0.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  distortion_coeffs: [-0.28, 0.07, 0.0002, 0.00002]
  distortion_model: radtan
  intrinsics: [458.0, 457.0, 367.0, 248.0]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
  timeshift_cam_imu: 0.005
cam1:
  T_cam_imu:
  - [0.0, -1.0, 0.0, -0.01]
  - [1.0, 0.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
  T_cn_cnm1:
  - [1.0, 0.0, 0.0, -0.11]
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  distortion_coeffs: [0.1, 0.01, -0.002, 0.0003]
  distortion_model: equidistant
  intrinsics: [300.0, 300.0, 320.0, 240.0]
  resolution: [640, 480]
  timeshift_cam_imu: 0.005
";

    fn p() -> &'static Path {
        Path::new("chain.yaml")
    }

    #[test]
    fn reads_kalibr_layout_and_inverts_t_cam_imu() {
        let c = KalibrCamchain::parse(p(), CHAIN).unwrap();
        assert_eq!(c.cameras.len(), 2);
        assert!(c.warnings.is_empty(), "{:?}", c.warnings);
        let c0 = &c.cameras[0];
        assert_eq!((c0.width, c0.height), (752, 480));
        // T_cam_imu maps an IMU point into the camera: the inverse maps the camera origin to
        // the camera's position in the IMU frame, R^T * -t = (0, 0.1, 0).
        let origin = c0.t_b_s * nalgebra::Point3::origin();
        assert!((origin.coords - nalgebra::Vector3::new(0.0, 0.1, 0.0)).norm() < 1e-12);
        assert_eq!(c.time_offset_s(), 0.005);
        assert!(matches!(
            c.cameras[1].distortion,
            Distortion::Equidistant { k1, .. } if k1 == 0.1
        ));
        assert_eq!(c0.rostopic.as_deref(), Some("/cam0/image_raw"));
        assert_eq!(c0.calibration(20.0).rate_hz, 20.0);
    }

    #[test]
    fn warns_when_t_cn_cnm1_disagrees_with_the_pair() {
        let bad = CHAIN.replace("[1.0, 0.0, 0.0, -0.11]", "[1.0, 0.0, 0.0, -0.115]");
        let c = KalibrCamchain::parse(p(), &bad).unwrap();
        assert_eq!(c.warnings.len(), 1, "{:?}", c.warnings);
        assert!(
            c.warnings[0].contains("cam1.T_cn_cnm1"),
            "{}",
            c.warnings[0]
        );
        assert!(c.warnings[0].contains("5.00 mm"), "{}", c.warnings[0]);
    }

    #[test]
    fn reads_openvins_style_copies() {
        // `%YAML:1.0`, T_imu_cam, a flat matrix wrapped over lines.
        let text = "%YAML:1.0 # need to specify the file type at the top!\n\
cam0:\n  T_imu_cam: [0.0, 1.0, 0.0, 0.1,\n     -1.0, 0.0, 0.0, 0.0,\n     0.0, 0.0, 1.0, 0.0,\n     0.0, 0.0, 0.0, 1.0]\n  \
distortion_coeffs: [0.0, 0.0, 0.0, 0.0]\n  distortion_model: radtan\n  intrinsics: [1.0, 1.0, 0.5, 0.5]\n  resolution: [2, 2]\n";
        let c = KalibrCamchain::parse(p(), text).unwrap();
        let origin = c.cameras[0].t_b_s * nalgebra::Point3::origin();
        assert!((origin.coords - nalgebra::Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-12);
        assert_eq!(c.time_offset_s(), 0.0);
    }

    #[test]
    fn errors_name_the_file_and_key() {
        let cases = [
            (CHAIN.replace("resolution: [752, 480]", "resolution: [752]"), "cam0.resolution"),
            (CHAIN.replace("distortion_model: radtan", "distortion_model: fov"), "cam0.distortion_model"),
            (CHAIN.replace("camera_model: pinhole\n  distortion_coeffs: [0.1", "camera_model: omni\n  distortion_coeffs: [0.1"), "cam1.camera_model"),
            (CHAIN.replace("intrinsics: [300.0", "intrinsics: [-300.0"), "cam1.intrinsics"),
            (CHAIN.replace("[1.0, 0.0, 0.0, 0.0]\n  - [0.0, 0.0, 1.0, 0.0]\n  - [0.0, 0.0, 0.0, 1.0]\n  camera_model: pinhole\n  distortion_coeffs: [-0.28", "[1.0, 0.0, 0.0, 0.0]\n  - [0.0, 0.0, 1.0, 0.0]\n  - [0.0, 0.0, 0.0, 2.0]\n  camera_model: pinhole\n  distortion_coeffs: [-0.28"), "cam0.T_cam_imu"),
            (CHAIN.replace("timeshift_cam_imu: 0.005\ncam1", "timeshift_cam_imu: soon\ncam1"), "cam0.timeshift_cam_imu"),
            (CHAIN.replace("cam1:", "cam2:"), "cam2"),
        ];
        for (text, key) in cases {
            let e = KalibrCamchain::parse(p(), &text).unwrap_err().to_string();
            assert!(e.starts_with("chain.yaml"), "{e}");
            assert!(e.contains(&format!("`{key}`")), "{key}: {e}");
        }
        let e = KalibrCamchain::parse(p(), "cam0: [1, 2\n")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("chain.yaml:"), "{e}");
        let e = KalibrCamchain::parse(p(), "imu0: {}\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("no camera found"), "{e}");
    }

    #[test]
    fn imu_yaml_flat_and_nested() {
        let flat = "#Accelerometers\naccelerometer_noise_density: 1.86e-03\n\
accelerometer_random_walk: 4.33e-04\ngyroscope_noise_density: 1.87e-04\n\
gyroscope_random_walk: 2.66e-05\nrostopic: /imu0\nupdate_rate: 200.0\n";
        let imu = parse_imu_yaml(Path::new("imu.yaml"), flat).unwrap();
        assert_eq!(imu.rate_hz, 200.0);
        assert_eq!(imu.accel_noise_density, 1.86e-3);
        assert_eq!(imu.gyro_random_walk, 2.66e-5);
        assert_eq!(imu.t_b_s, Isometry3::identity());
        let nested = format!(
            "%YAML:1.0\nimu0:\n  T_i_b: [1, 0, 0, 0.5, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n{}",
            flat.lines()
                .filter(|l| !l.starts_with('#'))
                .map(|l| format!("  {l}\n"))
                .collect::<String>()
        );
        let imu = parse_imu_yaml(Path::new("imu.yaml"), &nested).unwrap();
        assert_eq!(imu.gyro_noise_density, 1.87e-4);
        // T_i_b maps the body into the IMU; T_B_S is its inverse.
        assert!((imu.t_b_s.translation.vector.x + 0.5).abs() < 1e-15);
        let e = parse_imu_yaml(
            Path::new("imu.yaml"),
            &flat.replace("update_rate: 200.0", "update_rate: 0"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("imu.yaml") && e.contains("`update_rate`"), "{e}");
        let e = parse_imu_yaml(
            Path::new("imu.yaml"),
            &nested.replace("  gyroscope_random_walk: 2.66e-05\n", ""),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("`imu0.gyroscope_random_walk`: missing"), "{e}");
    }

    #[test]
    fn a_calibration_sequence_holds_the_camchain_and_imu() {
        let imu_text = "accelerometer_noise_density: 1.86e-03\naccelerometer_random_walk: 4.33e-04\n\
gyroscope_noise_density: 1.87e-04\ngyroscope_random_walk: 2.66e-05\nupdate_rate: 200.0\n";
        let chain = KalibrCamchain::parse(p(), CHAIN).unwrap();
        let imu = parse_imu_yaml(Path::new("imu.yaml"), imu_text).unwrap();
        let both = CalibrationOverride {
            camchain: Some(chain.clone()),
            imu: Some(imu.clone()),
        };
        let seq = both.calibration_sequence(Path::new("live"), 30.0).unwrap();
        let cam0 = seq.cam0.as_ref().unwrap();
        assert_eq!(cam0.calib, chain.cameras[0].calibration(30.0));
        assert!(cam0.frames.is_empty());
        assert_eq!(seq.cam1.as_ref().unwrap().calib.width, 640);
        assert_eq!(seq.imu.as_ref().unwrap().calib.as_ref(), Some(&imu));
        assert!(seq.stereo_pairs.is_empty());
        let no_imu = CalibrationOverride {
            camchain: Some(chain),
            imu: None,
        };
        let e = no_imu
            .calibration_sequence(Path::new("live"), 30.0)
            .unwrap_err();
        assert!(e.to_string().contains("--imu-yaml"), "{e}");
        let e = CalibrationOverride::default()
            .calibration_sequence(Path::new("live"), 30.0)
            .unwrap_err();
        assert!(e.to_string().contains("--camchain"), "{e}");
    }
}
