//! `rpeod record`'s writer: a live rig's frames as an EuRoC ASL folder (`mav0/cam0`, `cam1`,
//! PNGs named by their ns stamps, `data.csv`, `sensor.yaml`), so a flight can be replayed with
//! `rpeod euroc` / `rpeod run --source euroc:DIR`, checked with `rpeod info --verify`, and turned
//! into a bag by Kalibr's `kalibr_bagcreater --folder DIR/mav0`.
//!
//! The stamps are CLOCK_MONOTONIC, as the rig gives them (the folder's `body.yaml` says so). A
//! recording made without a calibration gets nominal intrinsics (focal length = image width,
//! centre principal point, no distortion, identity extrinsics) and says so in every camera's
//! `sensor.yaml` comment; a recording made with `--camchain` carries the imported calibration.

use std::path::Path;

use crate::calib::{CameraCalibration, Distortion, ImuCalibration, Intrinsics};
use crate::dataset::DatasetError;
use crate::dataset::euroc_writer::{EurocWriter, WriterSetup};
use crate::types::TimestampNs;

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
}

/// Writes frames as they come; [`Recorder::finish`] flushes (every CSV row is whole).
pub struct Recorder {
    writer: EurocWriter,
    cameras: usize,
    frames: u64,
    out_of_order: u64,
    span: Option<(TimestampNs, TimestampNs)>,
}

impl Recorder {
    /// Creates `out/mav0/...` for `cameras` (cam0, and cam1 for stereo). `calibrated` = false
    /// marks the sensor.yaml figures as nominal.
    pub fn create(
        out: &Path,
        cameras: &[CameraCalibration],
        imu: Option<&ImuCalibration>,
        calibrated: bool,
    ) -> Result<Self, DatasetError> {
        let comment = if calibrated {
            "recorded by rpeod record; stamps on CLOCK_MONOTONIC"
        } else {
            "recorded by rpeod record; stamps on CLOCK_MONOTONIC; UNCALIBRATED: nominal \
             intrinsics and extrinsics, calibrate (Kalibr) and import with --camchain"
        };
        let writer = EurocWriter::create(
            out,
            &WriterSetup {
                cameras,
                imu,
                groundtruth: false,
                comment,
            },
        )?;
        Ok(Recorder {
            writer,
            cameras: cameras.len(),
            frames: 0,
            out_of_order: 0,
            span: None,
        })
    }

    /// Writes one rig frame (both images under one stamp). A frame whose stamp does not
    /// increase is counted and skipped; an I/O error is returned.
    pub fn write(&mut self, f: &LiveFrame) -> Result<(), DatasetError> {
        if self.span.is_some_and(|(_, last)| f.t_ns <= last) {
            self.out_of_order += 1;
            return Ok(());
        }
        self.writer.write_frame(0, f.t_ns, &f.cam0)?;
        if self.cameras > 1 {
            match &f.cam1 {
                Some(img) => self.writer.write_frame(1, f.t_ns, img)?,
                None => {
                    return Err(DatasetError::Layout {
                        path: "cam1".into(),
                        msg: "a stereo recording got a frame without cam1".into(),
                    });
                }
            }
        }
        self.frames += 1;
        let first = self.span.map_or(f.t_ns, |(a, _)| a);
        self.span = Some((first, f.t_ns));
        Ok(())
    }

    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Flushes every CSV and says what was written.
    pub fn finish(self) -> Result<RecordSummary, DatasetError> {
        self.writer.finish()?;
        let seconds = self.span.map_or(0.0, |(a, b)| (b - a) as f64 * 1e-9);
        let rate_hz = if self.frames > 1 && seconds > 0.0 {
            (self.frames - 1) as f64 / seconds
        } else {
            0.0
        };
        Ok(RecordSummary {
            frames: self.frames,
            seconds,
            rate_hz,
            out_of_order: self.out_of_order,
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
        let mut r = Recorder::create(dir.path(), &[cal.clone(), cal.clone()], None, false).unwrap();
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

    #[test]
    fn a_mono_recording_has_no_cam1() {
        let dir = tempfile::tempdir().unwrap();
        let cal = nominal_calibration(8, 6, 30.0);
        let mut r = Recorder::create(dir.path(), std::slice::from_ref(&cal), None, true).unwrap();
        r.write(&frame(1_000, 1, false)).unwrap();
        r.write(&frame(2_000, 2, false)).unwrap();
        assert_eq!(r.frames(), 2);
        r.finish().unwrap();
        let seq = EurocSequence::open(dir.path(), &ReadOptions::default()).unwrap();
        assert_eq!(seq.cam0.unwrap().frames.len(), 2);
        assert!(seq.cam1.is_none());
    }
}
