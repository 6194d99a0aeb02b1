//! Reading and writing EuRoC/Kalibr `sensor.yaml` files.
//!
//! The real files begin with OpenCV's `%YAML:1.0` directive, which is not valid YAML (a YAML
//! directive is `%YAML 1.2` followed by `---`), so strict parsers reject them. Directive lines
//! carry no data, so they are dropped before parsing; everything else is parsed strictly.

use std::fmt::Write as _;
use std::path::Path;

use yaml_rust2::{Yaml, YamlLoader};

use super::DatasetError;
use crate::calib::{
    CameraCalibration, Distortion, ImuCalibration, Intrinsics, isometry_from_row_major,
    isometry_to_row_major,
};

/// A parsed `sensor.yaml`, with the path kept for error messages.
pub struct SensorYaml {
    path: std::path::PathBuf,
    doc: Yaml,
}

impl SensorYaml {
    /// Reads and parses a sensor.yaml file.
    pub fn read(path: &Path) -> Result<Self, DatasetError> {
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        Self::parse(path, &text)
    }

    /// Parses sensor.yaml text (the path only labels errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self, DatasetError> {
        let doc = load_yaml(path, text)?;
        if !matches!(doc, Yaml::Hash(_) | Yaml::Null) {
            return Err(DatasetError::layout(path, "expected a mapping of keys"));
        }
        Ok(SensorYaml {
            path: path.to_path_buf(),
            doc,
        })
    }

    fn get(&self, key: &str) -> Option<&Yaml> {
        match &self.doc[key] {
            Yaml::BadValue | Yaml::Null => None,
            v => Some(v),
        }
    }

    fn err(&self, key: &str, msg: impl Into<String>) -> DatasetError {
        DatasetError::yaml(&self.path, key, msg)
    }

    fn required(&self, key: &str) -> Result<&Yaml, DatasetError> {
        self.get(key).ok_or_else(|| self.err(key, "missing"))
    }

    /// A string value, if present.
    pub fn string(&self, key: &str) -> Option<String> {
        self.get(key).and_then(|v| v.as_str().map(str::to_string))
    }

    fn number(&self, key: &str) -> Result<f64, DatasetError> {
        as_f64(self.required(key)?).ok_or_else(|| self.err(key, "expected a number"))
    }

    fn numbers(&self, key: &str, n: usize) -> Result<Vec<f64>, DatasetError> {
        let v = self.required(key)?;
        let list = v
            .as_vec()
            .ok_or_else(|| self.err(key, format!("expected a list of {n} numbers")))?;
        let vals: Option<Vec<f64>> = list.iter().map(as_f64).collect();
        let vals = vals.ok_or_else(|| self.err(key, "expected only numbers"))?;
        if vals.len() != n {
            return Err(self.err(key, format!("expected {n} numbers, got {}", vals.len())));
        }
        if vals.iter().any(|v| !v.is_finite()) {
            return Err(self.err(key, "contains a non-finite number"));
        }
        Ok(vals)
    }

    /// `T_BS`, the sensor-to-body transform; identity when the file has none.
    pub fn t_bs(&self) -> Result<nalgebra::Isometry3<f64>, DatasetError> {
        let Some(block) = self.get("T_BS") else {
            return Ok(nalgebra::Isometry3::identity());
        };
        let dims = (as_f64(&block["rows"]), as_f64(&block["cols"]));
        if dims != (Some(4.0), Some(4.0)) {
            return Err(self.err("T_BS", "expected rows: 4 and cols: 4"));
        }
        let data = block["data"]
            .as_vec()
            .ok_or_else(|| self.err("T_BS.data", "expected a list of 16 numbers"))?;
        let vals: Option<Vec<f64>> = data.iter().map(as_f64).collect();
        let vals = vals.ok_or_else(|| self.err("T_BS.data", "expected only numbers"))?;
        isometry_from_row_major(&vals).map_err(|e| self.err("T_BS", e.to_string()))
    }

    /// Interprets the file as a camera's calibration.
    pub fn camera(&self) -> Result<CameraCalibration, DatasetError> {
        if let Some(model) = self.string("camera_model")
            && model != "pinhole"
        {
            return Err(self.err(
                "camera_model",
                format!("`{model}` is not supported (expected `pinhole`)"),
            ));
        }
        let (width, height) =
            resolution(&self.numbers("resolution", 2)?).map_err(|m| self.err("resolution", m))?;
        let intrinsics =
            intrinsics(&self.numbers("intrinsics", 4)?).map_err(|m| self.err("intrinsics", m))?;
        let model = self
            .string("distortion_model")
            .ok_or_else(|| self.err("distortion_model", "missing"))?;
        let d = self.numbers("distortion_coefficients", 4)?;
        let distortion = distortion(&model, &d).ok_or_else(|| {
            self.err(
                "distortion_model",
                format!(
                    "`{model}` is not supported (expected `radial-tangential` or `equidistant`)"
                ),
            )
        })?;
        let rate_hz = self.number("rate_hz")?;
        if rate_hz <= 0.0 {
            return Err(self.err("rate_hz", "must be positive"));
        }
        Ok(CameraCalibration {
            width,
            height,
            rate_hz,
            intrinsics,
            distortion,
            t_b_s: self.t_bs()?,
        })
    }

    /// Interprets the file as an IMU's calibration.
    pub fn imu(&self) -> Result<ImuCalibration, DatasetError> {
        let positive = |key: &str| -> Result<f64, DatasetError> {
            let v = self.number(key)?;
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(self.err(key, "must be a positive number"))
            }
        };
        Ok(ImuCalibration {
            rate_hz: positive("rate_hz")?,
            gyro_noise_density: positive("gyroscope_noise_density")?,
            gyro_random_walk: positive("gyroscope_random_walk")?,
            accel_noise_density: positive("accelerometer_noise_density")?,
            accel_random_walk: positive("accelerometer_random_walk")?,
            t_b_s: self.t_bs()?,
        })
    }
}

/// Parses YAML as EuRoC and Kalibr files are written: OpenCV's `%YAML:1.0` directive lines are
/// blanked (not removed, so error lines stay true); everything else is parsed strictly.
pub(crate) fn load_yaml(path: &Path, text: &str) -> Result<Yaml, DatasetError> {
    let cleaned: String = text
        .lines()
        .map(|l| if l.starts_with('%') { "" } else { l })
        .collect::<Vec<_>>()
        .join("\n");
    let docs = YamlLoader::load_from_str(&cleaned).map_err(|e| {
        DatasetError::parse(
            path,
            e.marker().line() as u64,
            format!("invalid YAML: {}", e.info()),
        )
    })?;
    Ok(docs.into_iter().next().unwrap_or(Yaml::Null))
}

/// `[width, height]` as image sizes.
pub(crate) fn resolution(res: &[f64]) -> Result<(u32, u32), &'static str> {
    if res.len() != 2
        || res
            .iter()
            .any(|&v| v < 1.0 || v.fract() != 0.0 || v > 65535.0)
    {
        return Err("expected two positive integers [width, height]");
    }
    Ok((res[0] as u32, res[1] as u32))
}

/// `[fu, fv, cu, cv]`.
pub(crate) fn intrinsics(k: &[f64]) -> Result<Intrinsics, &'static str> {
    if k.len() != 4 {
        return Err("expected 4 numbers [fu, fv, cu, cv]");
    }
    if k[0] <= 0.0 || k[1] <= 0.0 {
        return Err("focal lengths must be positive");
    }
    Ok(Intrinsics {
        fx: k[0],
        fy: k[1],
        cx: k[2],
        cy: k[3],
    })
}

/// A distortion model by any of its names in EuRoC, Kalibr and OpenVINS files, with its four
/// coefficients; `None` for a model rpeod does not implement.
pub(crate) fn distortion(model: &str, d: &[f64]) -> Option<Distortion> {
    match (model, d) {
        ("radial-tangential" | "radtan", &[k1, k2, p1, p2]) => {
            Some(Distortion::RadialTangential { k1, k2, p1, p2 })
        }
        ("equidistant" | "equi", &[k1, k2, k3, k4]) => {
            Some(Distortion::Equidistant { k1, k2, k3, k4 })
        }
        _ => None,
    }
}

pub(crate) fn as_f64(v: &Yaml) -> Option<f64> {
    match v {
        Yaml::Real(_) => v.as_f64(),
        Yaml::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

/// A YAML double-quoted scalar, so free text (with `:` or `#`) stays one value.
pub fn yaml_string(s: &str) -> String {
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

fn t_bs_block(t: &nalgebra::Isometry3<f64>) -> String {
    let m = isometry_to_row_major(t);
    let mut s = String::from("T_BS:\n  cols: 4\n  rows: 4\n  data: [");
    for (i, v) in m.iter().enumerate() {
        if i > 0 {
            s.push_str(if i % 4 == 0 { ",\n         " } else { ", " });
        }
        write!(s, "{v:?}").unwrap();
    }
    s.push_str("]\n");
    s
}

/// Renders a camera `sensor.yaml` in EuRoC's layout (with the `%YAML:1.0` line other tools expect).
pub fn camera_yaml(comment: &str, c: &CameraCalibration) -> String {
    let d = c.distortion.coefficients();
    format!(
        "%YAML:1.0\n# General sensor definitions.\nsensor_type: camera\ncomment: {}\n\n\
         # Sensor extrinsics wrt. the body-frame.\n{}\n# Camera specific definitions.\n\
         rate_hz: {:?}\nresolution: [{}, {}]\ncamera_model: pinhole\n\
         intrinsics: [{:?}, {:?}, {:?}, {:?}] #fu, fv, cu, cv\n\
         distortion_model: {}\ndistortion_coefficients: [{:?}, {:?}, {:?}, {:?}]\n",
        yaml_string(comment),
        t_bs_block(&c.t_b_s),
        c.rate_hz,
        c.width,
        c.height,
        c.intrinsics.fx,
        c.intrinsics.fy,
        c.intrinsics.cx,
        c.intrinsics.cy,
        c.distortion.yaml_name(),
        d[0],
        d[1],
        d[2],
        d[3],
    )
}

/// Renders an IMU `sensor.yaml` in EuRoC's layout.
pub fn imu_yaml(comment: &str, c: &ImuCalibration) -> String {
    format!(
        "%YAML:1.0\nsensor_type: imu\ncomment: {}\n\n\
         # Sensor extrinsics wrt. the body-frame.\n{}rate_hz: {:?}\n\n\
         # inertial sensor noise model parameters (static)\n\
         gyroscope_noise_density: {:e}     # [ rad / s / sqrt(Hz) ]   ( gyro \"white noise\" )\n\
         gyroscope_random_walk: {:e}       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )\n\
         accelerometer_noise_density: {:e}  # [ m / s^2 / sqrt(Hz) ]   ( accel \"white noise\" )\n\
         accelerometer_random_walk: {:e}    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )\n",
        yaml_string(comment),
        t_bs_block(&c.t_b_s),
        c.rate_hz,
        c.gyro_noise_density,
        c.gyro_random_walk,
        c.accel_noise_density,
        c.accel_random_walk,
    )
}

/// Renders a ground-truth (or any pose sensor's) `sensor.yaml`.
pub fn pose_sensor_yaml(
    sensor_type: &str,
    comment: &str,
    t_bs: &nalgebra::Isometry3<f64>,
) -> String {
    format!(
        "%YAML:1.0\nsensor_type: {sensor_type}\ncomment: {}\n\n{}",
        yaml_string(comment),
        t_bs_block(t_bs)
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Vector3};

    const CAM0: &str = r#"%YAML:1.0
# General sensor definitions.
sensor_type: camera
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"#;

    #[test]
    fn parses_opencv_flavoured_camera_yaml() {
        let y = SensorYaml::parse(Path::new("cam0/sensor.yaml"), CAM0).unwrap();
        let c = y.camera().unwrap();
        assert_eq!((c.width, c.height), (752, 480));
        assert_eq!(c.rate_hz, 20.0);
        assert_eq!(c.intrinsics.fx, 458.654);
        assert_eq!(
            c.distortion,
            Distortion::RadialTangential {
                k1: -0.28340811,
                k2: 0.07395907,
                p1: 0.00019359,
                p2: 1.76187114e-05
            }
        );
        assert!((c.t_b_s.translation.vector.x + 0.0216401454975).abs() < 1e-15);
    }

    #[test]
    fn camera_yaml_round_trips() {
        let c = CameraCalibration {
            width: 640,
            height: 400,
            rate_hz: 30.0,
            intrinsics: Intrinsics {
                fx: 300.5,
                fy: 301.25,
                cx: 320.0,
                cy: 200.125,
            },
            distortion: Distortion::Equidistant {
                k1: 0.01,
                k2: -0.002,
                k3: 3e-4,
                k4: -1e-5,
            },
            t_b_s: Isometry3::new(
                Vector3::new(0.05, 0.01, -0.02),
                Vector3::new(0.1, -1.5, 0.2),
            ),
        };
        let text = camera_yaml("test: a \"quoted\" comment # with marks", &c);
        let parsed = SensorYaml::parse(Path::new("x.yaml"), &text).unwrap();
        assert_eq!(
            parsed.string("comment").as_deref(),
            Some("test: a \"quoted\" comment # with marks")
        );
        let back = parsed.camera().unwrap();
        assert_eq!(back.width, c.width);
        assert_eq!(back.distortion, c.distortion);
        assert_eq!(back.intrinsics, c.intrinsics);
        let dev = (back.t_b_s.to_homogeneous() - c.t_b_s.to_homogeneous())
            .abs()
            .max();
        assert!(dev < 1e-14, "{dev}");
    }

    #[test]
    fn imu_yaml_round_trips() {
        let c = ImuCalibration::euroc_default();
        let back = SensorYaml::parse(Path::new("imu.yaml"), &imu_yaml("t", &c))
            .unwrap()
            .imu()
            .unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn errors_name_the_key() {
        let bad = CAM0.replace("[752, 480]", "[752]");
        let e = SensorYaml::parse(Path::new("cam0/sensor.yaml"), &bad)
            .unwrap()
            .camera()
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cam0/sensor.yaml") && e.contains("resolution"),
            "{e}"
        );
        let bad = CAM0.replace("radial-tangential", "fov");
        let e = SensorYaml::parse(Path::new("c.yaml"), &bad)
            .unwrap()
            .camera()
            .unwrap_err()
            .to_string();
        assert!(e.contains("distortion_model") && e.contains("fov"), "{e}");
        let e = SensorYaml::parse(Path::new("c.yaml"), "a: [1, 2\nb: 3")
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("c.yaml") && e.contains("invalid YAML"), "{e}");
    }
}
