//! `rpeod record`'s writer: a live rig's frames as an EuRoC ASL folder (`mav0/cam0`, `cam1`,
//! PNGs named by their ns stamps, `data.csv`, `sensor.yaml`), so a flight can be replayed with
//! `rpeod euroc` / `rpeod run --source euroc:DIR`, checked with `rpeod info --verify`, and turned
//! into a bag by Kalibr's `kalibr_bagcreater --folder DIR/mav0`; with `imu0/` (PX4's IMU on
//! our clock) and `depth0/` (16-bit millimetres, the depth camera's own calibration) when asked.
//!
//! The stamps are CLOCK_MONOTONIC, as the rig gives them (the folder's `body.yaml` says so),
//! the cameras' moved once by the configured time shift onto the IMU clock (`README.txt` in
//! the folder says so, so that nobody applies it a second time on replay). A
//! recording made without a calibration gets nominal intrinsics (focal length = image width,
//! centre principal point, no distortion, identity extrinsics) and says so in every camera's
//! `sensor.yaml` comment; a recording made with `--camchain` carries the imported calibration.

use std::path::Path;

use std::io::Write as _;

use crate::calib::{CameraCalibration, Distortion, ImuCalibration, Intrinsics};
use crate::dataset::DatasetError;
use crate::dataset::euroc_writer::{EurocWriter, WriterSetup};
use crate::target::depth::DepthImage;
use crate::types::{ImuSample, TimestampNs};

use super::rig::LiveFrame;

/// A stand-in calibration for a camera recorded before it was calibrated.
pub fn nominal_calibration(width: u32, height: u32, rate_hz: f64) -> CameraCalibration {
    CameraCalibration {
        width,
        height,
        rate_hz,
        intrinsics: Intrinsics {
            fx: width as f64,
            fy: width as f64,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
        },
        distortion: Distortion::RadialTangential {
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
        },
        t_b_s: nalgebra::Isometry3::identity(),
    }
}

/// What a recording holds besides its cameras.
#[derive(Debug, Clone, Default)]
pub struct RecordLayout<'a> {
    /// cam0, and cam1 for stereo.
    pub cameras: &'a [CameraCalibration],
    /// `imu0/` (the samples come through [`Recorder::write_imu`]).
    pub imu: Option<&'a ImuCalibration>,
    /// `depth0/` with the depth camera's own calibration.
    pub depth: Option<&'a CameraCalibration>,
    /// False marks the sensor.yaml figures as nominal.
    pub calibrated: bool,
    /// Added to every camera (and depth) stamp once, ns: the camchain's `timeshift_cam_imu`,
    /// so the folder's stamps are on the IMU's clock (`t_imu = t_cam + shift`).
    pub time_shift_ns: TimestampNs,
}

/// What a recording wrote.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RecordSummary {
    pub frames: u64,
    /// First to last frame, s.
    pub seconds: f64,
    /// Mean frame rate over that span, Hz (0 with fewer than two frames).
    pub rate_hz: f64,
    /// Frames not written because their stamp did not increase.
    pub out_of_order: u64,
    pub imu_samples: u64,
    /// Mean IMU rate over its first to last sample, Hz.
    pub imu_rate_hz: f64,
    pub depth_frames: u64,
}

/// The note written as `README.txt` beside `mav0/`: how the stamps were made.
fn readme(layout: &RecordLayout<'_>) -> String {
    let mut s = String::from(
        "Recorded by `rpeod record` (EuRoC ASL layout: mav0/cam0, cam1, imu0, depth0).\n\n",
    );
    s += "Clock: CLOCK_MONOTONIC of the recording machine, ns. Camera frames carry the \
          driver's buffer timestamp (or their arrival time when the driver's clock is not \
          CLOCK_MONOTONIC).\n";
    if layout.imu.is_some() {
        s += "IMU: PX4's HIGHRES_IMU mapped onto CLOCK_MONOTONIC through TIMESYNC (PX4's FRD \
              body turned into FLU: x forward, y left, z up; imu0's T_BS is the identity, so \
              the camera extrinsics are in that FLU body). Frames before the first IMU sample \
              were not written.\n";
    }
    s += &format!(
        "Time shift: {:.9} s (timeshift_cam_imu, t_imu = t_cam + shift) was ADDED ONCE to every \
         camera and depth stamp: the stamps here are already on the IMU clock, so replay this \
         folder with a time offset of 0 (not the camchain's timeshift again).\n",
        layout.time_shift_ns as f64 * 1e-9
    );
    if layout.depth.is_some() {
        s += "Depth: depth0/ holds 16-bit PNGs in millimetres (the configured depth scale \
              applied), with the depth camera's own intrinsics and extrinsics in \
              depth0/sensor.yaml (not registered to cam0).\n";
    }
    if !layout.calibrated {
        s += "UNCALIBRATED: nominal intrinsics and extrinsics; calibrate (Kalibr) and import \
              with --camchain / --imu-yaml.\n";
    }
    s += "\nKalibr: kalibr_bagcreater --folder mav0 --output-bag recording.bag\n";
    s
}

/// `mav0/depth0`: 16-bit millimetre PNGs listed in `data.csv`, as [`crate::target::DepthStream`]
/// reads them.
struct DepthWriter {
    dir: std::path::PathBuf,
    csv: std::io::BufWriter<std::fs::File>,
    last: Option<TimestampNs>,
}

/// Writes frames as they come; [`Recorder::finish`] flushes (every CSV row is whole).
pub struct Recorder {
    writer: EurocWriter,
    depth: Option<DepthWriter>,
    cameras: usize,
    shift_ns: TimestampNs,
    frames: u64,
    out_of_order: u64,
    span: Option<(TimestampNs, TimestampNs)>,
    imu: u64,
    imu_span: Option<(TimestampNs, TimestampNs)>,
    depth_frames: u64,
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> DatasetError + '_ {
    move |e| DatasetError::io(path, e)
}

impl Recorder {
    /// Creates `out/mav0/...` (and `out/README.txt`) for `layout`.
    pub fn create(out: &Path, layout: &RecordLayout<'_>) -> Result<Self, DatasetError> {
        let shift = if layout.time_shift_ns != 0 {
            format!(
                "; camera stamps shifted by {:.9} s onto the IMU clock (see README.txt)",
                layout.time_shift_ns as f64 * 1e-9
            )
        } else {
            String::new()
        };
        let comment = if layout.calibrated {
            format!("recorded by rpeod record; stamps on CLOCK_MONOTONIC{shift}")
        } else {
            format!(
                "recorded by rpeod record; stamps on CLOCK_MONOTONIC{shift}; UNCALIBRATED: \
                 nominal intrinsics and extrinsics, calibrate (Kalibr) and import with --camchain"
            )
        };
        let writer = EurocWriter::create(
            out,
            &WriterSetup {
                cameras: layout.cameras,
                imu: layout.imu,
                groundtruth: false,
                comment: &comment,
            },
        )?;
        let note = out.join("README.txt");
        std::fs::write(&note, readme(layout)).map_err(io_err(&note))?;
        let depth = match layout.depth {
            Some(cal) => {
                let dir = out.join("mav0/depth0");
                std::fs::create_dir_all(dir.join("data")).map_err(io_err(&dir))?;
                let yaml = dir.join("sensor.yaml");
                let text = crate::dataset::sensor_yaml::camera_yaml(
                    &format!("{comment}; depth camera, 16-bit millimetres, not registered to cam0"),
                    cal,
                );
                std::fs::write(&yaml, text).map_err(io_err(&yaml))?;
                let path = dir.join("data.csv");
                let mut csv =
                    std::io::BufWriter::new(std::fs::File::create(&path).map_err(io_err(&path))?);
                writeln!(csv, "#timestamp [ns],filename").map_err(io_err(&path))?;
                Some(DepthWriter {
                    dir,
                    csv,
                    last: None,
                })
            }
            None => None,
        };
        Ok(Recorder {
            writer,
            depth,
            cameras: layout.cameras.len(),
            shift_ns: layout.time_shift_ns,
            frames: 0,
            out_of_order: 0,
            span: None,
            imu: 0,
            imu_span: None,
            depth_frames: 0,
        })
    }

    /// Writes one rig frame (both images under one stamp, shifted). A frame whose stamp does
    /// not increase is counted and skipped; an I/O error is returned.
    pub fn write(&mut self, f: &LiveFrame) -> Result<(), DatasetError> {
        let t = f.t_ns + self.shift_ns;
        if self.span.is_some_and(|(_, last)| t <= last) {
            self.out_of_order += 1;
            return Ok(());
        }
        self.writer.write_frame(0, t, &f.cam0)?;
        if self.cameras > 1 {
            match &f.cam1 {
                Some(img) => self.writer.write_frame(1, t, img)?,
                None => {
                    return Err(DatasetError::Layout {
                        path: "cam1".into(),
                        msg: "a stereo recording got a frame without cam1".into(),
                    });
                }
            }
        }
        self.frames += 1;
        let first = self.span.map_or(t, |(a, _)| a);
        self.span = Some((first, t));
        Ok(())
    }

    /// Appends one IMU sample (on the IMU clock already: no shift).
    pub fn write_imu(&mut self, s: &ImuSample) -> Result<(), DatasetError> {
        self.writer.write_imu(s)?;
        self.imu += 1;
        let first = self.imu_span.map_or(s.t_ns, |(a, _)| a);
        self.imu_span = Some((first, s.t_ns));
        Ok(())
    }

    /// Writes one depth image (millimetres) at its camera stamp (shifted); a stamp that does not
    /// increase is skipped.
    pub fn write_depth(&mut self, t_ns: TimestampNs, mm: &DepthImage) -> Result<(), DatasetError> {
        let Some(d) = self.depth.as_mut() else {
            return Err(DatasetError::Layout {
                path: "depth0".into(),
                msg: "the recording was set up without depth".into(),
            });
        };
        let t = t_ns + self.shift_ns;
        if d.last.is_some_and(|l| t <= l) {
            return Ok(());
        }
        let png = d.dir.join("data").join(format!("{t}.png"));
        mm.save_with_format(&png, image::ImageFormat::Png)
            .map_err(|e| DatasetError::Image {
                path: png.clone(),
                msg: e.to_string(),
            })?;
        writeln!(d.csv, "{t},{t}.png").map_err(io_err(&d.dir.join("data.csv")))?;
        d.last = Some(t);
        self.depth_frames += 1;
        Ok(())
    }

    pub fn frames(&self) -> u64 {
        self.frames
    }

    pub fn imu_samples(&self) -> u64 {
        self.imu
    }

    pub fn depth_frames(&self) -> u64 {
        self.depth_frames
    }

    /// Flushes every CSV and says what was written.
    pub fn finish(self) -> Result<RecordSummary, DatasetError> {
        self.writer.finish()?;
        if let Some(mut d) = self.depth {
            d.csv.flush().map_err(io_err(&d.dir.join("data.csv")))?;
        }
        let rate = |n: u64, span: Option<(TimestampNs, TimestampNs)>| {
            let s = span.map_or(0.0, |(a, b)| (b - a) as f64 * 1e-9);
            let r = if n > 1 && s > 0.0 {
                (n - 1) as f64 / s
            } else {
                0.0
            };
            (s, r)
        };
        let (seconds, rate_hz) = rate(self.frames, self.span);
        let (_, imu_rate_hz) = rate(self.imu, self.imu_span);
        Ok(RecordSummary {
            frames: self.frames,
            seconds,
            rate_hz,
            out_of_order: self.out_of_order,
            imu_samples: self.imu,
            imu_rate_hz,
            depth_frames: self.depth_frames,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{EurocSequence, ReadOptions, euroc::load_image};
    use image::GrayImage;

    fn frame(t_ns: TimestampNs, v: u8, stereo: bool) -> LiveFrame {
        let img = |v: u8| GrayImage::from_fn(8, 6, move |x, y| image::Luma([v + (x + y) as u8]));
        LiveFrame {
            t_ns,
            cam0: img(v),
            cam1: stereo.then(|| img(v + 100)),
        }
    }

    /// A stereo recording read back by the EuRoC reader: every frame, both cameras, paired,
    /// the pixels and stamps as written, and the calibration in sensor.yaml.
    #[test]
    fn a_recording_reads_back_through_the_euroc_reader() {
        let dir = tempfile::tempdir().unwrap();
        let cal = nominal_calibration(8, 6, 20.0);
        let cams = [cal.clone(), cal.clone()];
        let layout = RecordLayout {
            cameras: &cams,
            ..Default::default()
        };
        let mut r = Recorder::create(dir.path(), &layout).unwrap();
        let t0 = 7_000_000_000_123;
        for k in 0..10 {
            r.write(&frame(t0 + k * 50_000_000, k as u8, true)).unwrap();
        }
        // A repeated stamp is skipped, not written twice.
        r.write(&frame(t0 + 9 * 50_000_000, 0, true)).unwrap();
        let s = r.finish().unwrap();
        assert_eq!(s.frames, 10);
        assert_eq!(s.out_of_order, 1);
        assert!((s.rate_hz - 20.0).abs() < 1e-9, "{s:?}");
        assert!((s.seconds - 0.45).abs() < 1e-9);

        let seq = EurocSequence::open(dir.path(), &ReadOptions::default()).unwrap();
        let cam0 = seq.cam0.as_ref().unwrap();
        let cam1 = seq.cam1.as_ref().unwrap();
        assert_eq!(cam0.frames.len(), 10);
        assert_eq!(cam1.frames.len(), 10);
        assert_eq!(seq.stereo_pairs.len(), 10);
        assert_eq!(cam0.calib, cal);
        for (k, row) in cam0.frames.iter().enumerate() {
            assert_eq!(row.t_ns, t0 + k as i64 * 50_000_000);
            let img = load_image(&row.path, Some(&cam0.calib)).unwrap();
            assert_eq!(img, frame(0, k as u8, false).cam0);
        }
        let right = load_image(&cam1.frames[3].path, Some(&cam1.calib)).unwrap();
        assert_eq!(right, frame(0, 103, false).cam0);
        let yaml = std::fs::read_to_string(dir.path().join("mav0/cam0/sensor.yaml")).unwrap();
        assert!(yaml.contains("UNCALIBRATED"), "{yaml}");
    }

    /// IMU and depth beside the camera: imu0 read back by the EuRoC reader, depth0 by the
    /// target's depth stream, which sees from depth0/sensor.yaml that the depth camera is not
    /// cam0; the time shift moves camera and depth stamps, not the IMU's.
    #[test]
    fn imu_and_unregistered_depth_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let cal = nominal_calibration(8, 6, 20.0);
        let mut depth_cal = nominal_calibration(4, 3, 20.0);
        depth_cal.t_b_s = nalgebra::Isometry3::translation(0.05, 0.0, 0.0);
        let imu = ImuCalibration::euroc_default();
        let layout = RecordLayout {
            cameras: std::slice::from_ref(&cal),
            imu: Some(&imu),
            depth: Some(&depth_cal),
            calibrated: true,
            time_shift_ns: 1_000,
        };
        let mut r = Recorder::create(dir.path(), &layout).unwrap();
        let t0 = 5_000_000_000;
        for k in 0..200 {
            r.write_imu(&ImuSample {
                t_ns: t0 + k * 5_000_000,
                gyro: nalgebra::Vector3::new(0.0, 0.0, 0.1),
                accel: nalgebra::Vector3::new(9.81, 0.0, 0.0),
            })
            .unwrap();
        }
        for k in 0..4 {
            r.write(&frame(t0 + k * 50_000_000, k as u8, false))
                .unwrap();
            let mm = DepthImage::from_pixel(4, 3, image::Luma([1500 + k as u16]));
            r.write_depth(t0 + k * 50_000_000, &mm).unwrap();
        }
        let s = r.finish().unwrap();
        assert_eq!((s.frames, s.imu_samples, s.depth_frames), (4, 200, 4));
        assert!((s.imu_rate_hz - 200.0).abs() < 1e-9, "{s:?}");
        let seq = EurocSequence::open(dir.path(), &ReadOptions::default()).unwrap();
        let imu_back = seq.imu.as_ref().unwrap();
        assert_eq!(imu_back.samples.len(), 200);
        assert_eq!(imu_back.samples[0].t_ns, t0, "the IMU is not shifted");
        assert_eq!(imu_back.calib.as_ref().unwrap().rate_hz, imu.rate_hz);
        assert_eq!(seq.cam0.as_ref().unwrap().frames[0].t_ns, t0 + 1_000);
        let d = crate::target::DepthStream::open(dir.path())
            .unwrap()
            .unwrap();
        assert_eq!(d.len(), 4);
        let img = d.load(t0 + 50_000_000 + 1_000, 0).unwrap().unwrap();
        assert_eq!(img.get_pixel(0, 0).0[0], 1501);
        let yaml = dir.path().join("mav0/depth0/sensor.yaml");
        let back = crate::dataset::sensor_yaml::SensorYaml::read(&yaml)
            .unwrap()
            .camera()
            .unwrap();
        assert_eq!((back.width, back.height), (4, 3));
        assert!(!crate::target::depth::DepthCamera::is_registered(
            &back, &cal
        ));
        let note = std::fs::read_to_string(dir.path().join("README.txt")).unwrap();
        assert!(
            note.contains("0.000001000 s") && note.contains("not registered"),
            "{note}"
        );
    }

    #[test]
    fn a_mono_recording_has_no_cam1() {
        let dir = tempfile::tempdir().unwrap();
        let cal = nominal_calibration(8, 6, 30.0);
        let layout = RecordLayout {
            cameras: std::slice::from_ref(&cal),
            calibrated: true,
            ..Default::default()
        };
        let mut r = Recorder::create(dir.path(), &layout).unwrap();
        r.write(&frame(1_000, 1, false)).unwrap();
        r.write(&frame(2_000, 2, false)).unwrap();
        assert_eq!(r.frames(), 2);
        r.finish().unwrap();
        let seq = EurocSequence::open(dir.path(), &ReadOptions::default()).unwrap();
        assert_eq!(seq.cam0.unwrap().frames.len(), 2);
        assert!(seq.cam1.is_none());
    }
}
