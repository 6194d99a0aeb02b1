//! Writing the simulated streams into the ASL folder: IMU and ground truth (synthesised from the
//! motion, or a recorded IMU copied with its biases), the rendered stereo frames, and the
//! optional `target0` track and `depth0` images.

use std::fs::File;
use std::io::{BufWriter, Write as _};
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use rand::{Rng as _, SeedableRng as _};

use super::SimError;
use super::flight::{CopiedImu, Flight};
use super::imu::ImuSynth;
use super::options::SimOptions;
use super::render::CameraRig;
use super::rig::Rig;
use super::world::World;
use crate::calib::CameraCalibration;
use crate::dataset::DatasetError;
use crate::dataset::euroc_writer::EurocWriter;
use crate::dataset::trajectory::{GroundTruthState, create_file};
use crate::types::{ImuSample, TimestampNs};

/// Writes the IMU and the ground truth at every IMU sample; returns the sample count.
pub fn imu_and_groundtruth(
    w: &mut EurocWriter,
    flight: &Flight,
    opts: &SimOptions,
    rig: &Rig,
) -> Result<usize, SimError> {
    match &flight.copied_imu {
        Some(copied) => copy_imu(w, flight, copied),
        None => synthesise_imu(w, flight, opts, rig),
    }
}

/// The recorded samples within the flight, with the recording's biases at each.
fn copy_imu(w: &mut EurocWriter, flight: &Flight, copied: &CopiedImu) -> Result<usize, SimError> {
    let imu = copied.seq.imu.as_ref().ok_or_else(|| {
        SimError::Invalid(format!(
            "{}: no imu0/data.csv to copy",
            copied.dir.display()
        ))
    })?;
    let gt = copied.seq.groundtruth.clone().unwrap_or_default();
    let mut n = 0;
    for s in imu
        .samples
        .iter()
        .filter(|s| s.t_ns >= flight.t0_ns && s.t_ns <= flight.end_ns)
    {
        w.write_imu(s)?;
        let st = flight.state_at(s.t_ns);
        let (bg, ba) = interpolate_biases(&gt, s.t_ns);
        w.write_groundtruth(&GroundTruthState {
            t_ns: s.t_ns,
            pose: st.pose,
            velocity: Some(st.velocity),
            gyro_bias: bg,
            accel_bias: ba,
        })?;
        n += 1;
    }
    if n == 0 {
        return Err(SimError::Invalid(format!(
            "{}: its IMU does not overlap the trajectory's time span",
            copied.dir.display()
        )));
    }
    Ok(n)
}

/// The exact IMU of the motion at the configured rate, with noise and drifting biases unless
/// noise is off.
fn synthesise_imu(
    w: &mut EurocWriter,
    flight: &Flight,
    opts: &SimOptions,
    rig: &Rig,
) -> Result<usize, SimError> {
    let mut synth = ImuSynth::new(
        opts.seed,
        opts.rate_imu_hz,
        opts.noise.then_some(rig.imu.clone()),
    );
    let n = (flight.duration * opts.rate_imu_hz).floor() as usize;
    for k in 0..=n {
        let t_ns = flight.t0_ns + (k as f64 * 1e9 / opts.rate_imu_hz).round() as TimestampNs;
        let st = flight.state_at(t_ns);
        let (bg, ba) = (synth.gyro_bias, synth.accel_bias);
        let (gyro, accel) = synth.measure(&st);
        w.write_imu(&ImuSample { t_ns, gyro, accel })?;
        w.write_groundtruth(&GroundTruthState {
            t_ns,
            pose: st.pose,
            velocity: Some(st.velocity),
            gyro_bias: Some(bg),
            accel_bias: Some(ba),
        })?;
    }
    Ok(n + 1)
}

/// Ground-truth biases at `t`, linearly interpolated (None when the recording has none).
fn interpolate_biases(
    gt: &[GroundTruthState],
    t: TimestampNs,
) -> (Option<Vector3<f64>>, Option<Vector3<f64>>) {
    let k = gt.partition_point(|s| s.t_ns < t);
    let (a, b) = match (k.checked_sub(1).and_then(|i| gt.get(i)), gt.get(k)) {
        (Some(a), Some(b)) => (a, b),
        (Some(a), None) => (a, a),
        (None, Some(b)) => (b, b),
        (None, None) => return (None, None),
    };
    let f = if b.t_ns > a.t_ns {
        (t - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64
    } else {
        0.0
    };
    let lerp = |x: Option<Vector3<f64>>, y: Option<Vector3<f64>>| Some(x? + (y? - x?) * f);
    (
        lerp(a.gyro_bias, b.gyro_bias),
        lerp(a.accel_bias, b.accel_bias),
    )
}

/// A CSV file written row by row, naming itself in every error.
struct Csv {
    path: PathBuf,
    file: BufWriter<File>,
}

impl Csv {
    fn create(path: PathBuf, header: &str) -> Result<Self, DatasetError> {
        let mut c = Csv {
            file: create_file(&path)?,
            path,
        };
        c.row(format_args!("{header}"))?;
        Ok(c)
    }

    fn row(&mut self, line: std::fmt::Arguments<'_>) -> Result<(), DatasetError> {
        writeln!(self.file, "{line}").map_err(|e| DatasetError::Io {
            path: self.path.clone(),
            err: e,
        })
    }

    fn finish(mut self) -> Result<(), DatasetError> {
        self.file.flush().map_err(|e| DatasetError::Io {
            path: self.path,
            err: e,
        })
    }
}

/// `mav0/depth0`: 16-bit PNGs of cam0's depth in millimetres, listed in `data.csv`.
struct DepthWriter {
    dir: PathBuf,
    csv: Csv,
}

impl DepthWriter {
    fn create(out: &Path, cam0: &CameraCalibration) -> Result<Self, DatasetError> {
        let dir = out.join("mav0/depth0");
        std::fs::create_dir_all(dir.join("data")).map_err(|e| DatasetError::Io {
            path: dir.clone(),
            err: e,
        })?;
        std::fs::write(
            dir.join("sensor.yaml"),
            crate::dataset::sensor_yaml::camera_yaml(
                "depth aligned with cam0, 16-bit millimetres",
                cam0,
            ),
        )
        .map_err(|e| DatasetError::Io {
            path: dir.join("sensor.yaml"),
            err: e,
        })?;
        let csv = Csv::create(dir.join("data.csv"), "#timestamp [ns],filename")?;
        Ok(DepthWriter { dir, csv })
    }

    /// Writes the depth `d` (camera z, m) of the frame stamped `stamp`.
    fn write(
        &mut self,
        stamp: TimestampNs,
        d: &[f32],
        rig: &CameraRig,
    ) -> Result<(), DatasetError> {
        let mm = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
            rig.camera.width,
            rig.camera.height,
            d.iter()
                .map(|z| (z * 1000.0).round().clamp(0.0, 65535.0) as u16)
                .collect(),
        )
        .expect("sized buffer");
        let png = self.dir.join("data").join(format!("{stamp}.png"));
        mm.save(&png).map_err(|e| DatasetError::Image {
            path: png.clone(),
            msg: e.to_string(),
        })?;
        self.csv.row(format_args!("{stamp},{stamp}.png"))
    }
}

/// Renders and writes every frame (and the target's track and the depth with them), reporting
/// progress as (frames done, frames total); returns the count of frames written (dropped frames
/// and a blackout write none: no image, no `data.csv` row, as a camera driver that loses them).
pub fn frames(
    out: &Path,
    w: &mut EurocWriter,
    flight: &Flight,
    world: &mut World,
    rig: &Rig,
    opts: &SimOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<usize, SimError> {
    let renderers: Vec<CameraRig> = rig.cams.iter().map(CameraRig::new).collect();
    let n_frames = (flight.duration * opts.rate_cam_hz).floor() as usize + 1;
    let mut target_csv = match opts.target {
        true => Some(Csv::create(
            out.join("mav0/target0/data.csv"),
            "#timestamp [ns],p_x [m],p_y [m],p_z [m],v_x [m s^-1],v_y [m s^-1],v_z [m s^-1]",
        )?),
        false => None,
    };
    let mut depth = match opts.depth {
        true => Some(DepthWriter::create(out, &rig.written[0])?),
        false => None,
    };
    // One draw per frame whether or not it is used, so a blackout does not shift the drops.
    let mut drops = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed ^ 0xd20b_f4a3);
    let mut written = 0;
    for j in 0..n_frames {
        let t_ns = flight.t0_ns + (j as f64 * 1e9 / opts.rate_cam_hz).round() as TimestampNs;
        let draw: f64 = drops.random();
        if !opts
            .faults
            .keeps_frame((t_ns - flight.t0_ns) as f64 * 1e-9, draw)
        {
            progress(j + 1, n_frames);
            continue;
        }
        written += 1;
        if let (Some((p, v)), Some(csv)) = (world.place_target(flight, t_ns), &mut target_csv) {
            csv.row(format_args!(
                "{t_ns},{:?},{:?},{:?},{:?},{:?},{:?}",
                p.x, p.y, p.z, v.x, v.y, v.z
            ))?;
        }
        for (c, renderer) in renderers.iter().enumerate() {
            let (poses, effects) = rig.exposure(flight, t_ns, c);
            let want_depth = c == 0 && opts.depth;
            let (img, d) = renderer.render(
                &world.scene,
                &poses,
                &effects,
                opts.seed ^ ((j as u64) << 8) ^ c as u64,
                want_depth,
            );
            // Stamped `td` early: the camera's clock (t_imu = t_cam + td).
            let stamp = t_ns - rig.td_ns;
            w.write_frame(c, stamp, &img)?;
            if let (Some(d), Some(depth)) = (d, &mut depth) {
                depth.write(stamp, &d, renderer)?;
            }
        }
        progress(j + 1, n_frames);
    }
    for csv in [target_csv, depth.map(|d| d.csv)].into_iter().flatten() {
        csv.finish()?;
    }
    Ok(written)
}
