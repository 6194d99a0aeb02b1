//! The simulator: EuRoC-format synthetic sequences with rendered stereo images, IMU and ground
//! truth, physically consistent by construction (the IMU is the exact derivative of the ground
//! truth, the images are ray-traced through the written calibration).

pub mod imu;
pub mod motion;
pub mod render;
pub mod scenarios;
pub mod scene;
pub mod spline;
pub mod target_dataset;
pub mod texture;

use std::io::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::calib::{
    CameraCalibration, Distortion, ImuCalibration, Intrinsics, isometry_from_row_major,
};
use crate::dataset::euroc_writer::{EurocWriter, WriterSetup};
use crate::dataset::trajectory::{GroundTruthState, create_file};
use crate::dataset::{DatasetError, EurocSequence, ReadOptions, Trajectory};
use crate::types::{ImuSample, TimestampNs};
use motion::{Motion, MotionState};
use render::{CameraRig, Effects};
use scenarios::{Room, Scenario};
use scene::{Aabb, Billboard, Material, Scene};
use texture::Texture;

/// Why a simulation could not be written.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Spline(#[from] spline::SplineError),
    #[error("{0}")]
    Invalid(String),
}

/// Camera model of the simulated stereo pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CameraKind {
    /// EuRoC's cam0/cam1 calibration (pinhole + radial-tangential).
    Pinhole,
    /// Kannala-Brandt equidistant fisheye on the same mounting (about 200 deg diagonal).
    Fisheye,
}

/// Where the motion comes from.
#[derive(Debug, Clone)]
pub enum MotionSource {
    Scenario(Scenario),
    /// A recorded trajectory (TUM or EuRoC CSV), fitted by a smoothing spline.
    Trajectory(PathBuf),
}

/// Everything `rpeod simulate` can be asked.
#[derive(Debug, Clone)]
pub struct SimOptions {
    pub motion: MotionSource,
    /// Length in seconds (a recorded trajectory is cropped to its first `seconds`).
    pub seconds: f64,
    pub seed: u64,
    pub camera: CameraKind,
    /// Copy the real IMU of this ASL sequence (use with a trajectory from the same sequence).
    pub imu_from: Option<PathBuf>,
    pub target: bool,
    pub depth: bool,
    pub noise: bool,
    pub rate_cam_hz: f64,
    pub rate_imu_hz: f64,
    /// Folder with the CC0 photos used as textures (procedural textures otherwise).
    pub photos: Option<PathBuf>,
    /// Camera-IMU time offset `td`, s: every camera (and depth) stamp is written as the true
    /// capture time minus `td`, so an estimator needs `t_imu = t_cam + td` (the images are those
    /// of `td = 0`; IMU, ground truth and the target's track stay on the true clock).
    pub time_offset_s: f64,
    /// Calibration error written into cam0/cam1's `T_BS` (the images are rendered with the true
    /// mounting): see [`perturb_extrinsics`]. Rotation, deg, and translation, m.
    pub extrinsic_error_deg: f64,
    pub extrinsic_error_m: f64,
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            motion: MotionSource::Scenario(Scenario::ViconEasy),
            seconds: 20.0,
            seed: 1,
            camera: CameraKind::Pinhole,
            imu_from: None,
            target: false,
            depth: false,
            noise: true,
            rate_cam_hz: 20.0,
            rate_imu_hz: 200.0,
            photos: crate::shared::shared_path("data/images"),
            time_offset_s: 0.0,
            extrinsic_error_deg: 0.0,
            extrinsic_error_m: 0.0,
        }
    }
}

/// What was written.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SimReport {
    pub out: String,
    pub motion: String,
    pub frames: usize,
    pub imu_samples: usize,
    pub duration_s: f64,
    pub path_length_m: f64,
    pub max_speed_mps: f64,
    pub elapsed_s: f64,
}

/// Axis of the simulator's extrinsic rotation error, in the camera frame (unit).
pub const EXTRINSIC_ERROR_AXIS: [f64; 3] = [1.0 / 3.0, 2.0 / 3.0, -2.0 / 3.0];
/// Direction of its translation error, in the body frame (unit).
pub const EXTRINSIC_ERROR_DIRECTION: [f64; 3] = [2.0 / 3.0, -2.0 / 3.0, 1.0 / 3.0];

/// The stereo pair as written with a calibration error: cam0's `T_BS` becomes
/// `R Exp(deg * EXTRINSIC_ERROR_AXIS)`, `t + m * EXTRINSIC_ERROR_DIRECTION` (the estimator's
/// extrinsic perturbation), and cam1 keeps its true mounting on cam0 (`T_c0_c1`), so the pair
/// moves rigidly.
pub fn perturb_extrinsics(
    cams: &[CameraCalibration; 2],
    deg: f64,
    m: f64,
) -> [CameraCalibration; 2] {
    let axis = Vector3::from(EXTRINSIC_ERROR_AXIS);
    let dir = Vector3::from(EXTRINSIC_ERROR_DIRECTION);
    let t0 = cams[0].t_b_s;
    let t0_err = Isometry3::from_parts(
        (t0.translation.vector + dir * m).into(),
        t0.rotation * crate::geometry::so3::exp(&(axis * deg.to_radians())),
    );
    let t_c0_c1 = t0.inverse() * cams[1].t_b_s;
    let mut out = cams.clone();
    out[0].t_b_s = t0_err;
    out[1].t_b_s = t0_err * t_c0_c1;
    out
}

/// First timestamp of simulated sequences (an epoch-like value, like EuRoC's).
pub const SIM_T0_NS: TimestampNs = 1_700_000_000_000_000_000;

/// EuRoC's cam0 and cam1 calibration (from the dataset's sensor.yaml files).
pub fn euroc_stereo() -> [CameraCalibration; 2] {
    let t0 = isometry_from_row_major(&[
        0.0148655429818,
        -0.999880929698,
        0.00414029679422,
        -0.0216401454975,
        0.999557249008,
        0.0149672133247,
        0.025715529948,
        -0.064676986768,
        -0.0257744366974,
        0.00375618835797,
        0.999660727178,
        0.00981073058949,
        0.0,
        0.0,
        0.0,
        1.0,
    ])
    .expect("EuRoC cam0 T_BS is rigid");
    let t1 = isometry_from_row_major(&[
        0.0125552670891,
        -0.999755099723,
        0.0182237714554,
        -0.0198435579556,
        0.999598781151,
        0.0130119051815,
        0.0251588363115,
        0.0453689425024,
        -0.0253898008918,
        0.0179005838253,
        0.999517347078,
        0.00786212447038,
        0.0,
        0.0,
        0.0,
        1.0,
    ])
    .expect("EuRoC cam1 T_BS is rigid");
    let cam = |k: [f64; 4], d: [f64; 4], t| CameraCalibration {
        width: 752,
        height: 480,
        rate_hz: 20.0,
        intrinsics: Intrinsics {
            fx: k[0],
            fy: k[1],
            cx: k[2],
            cy: k[3],
        },
        distortion: Distortion::RadialTangential {
            k1: d[0],
            k2: d[1],
            p1: d[2],
            p2: d[3],
        },
        t_b_s: t,
    };
    [
        cam(
            [458.654, 457.296, 367.215, 248.375],
            [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05],
            t0,
        ),
        cam(
            [457.587, 456.134, 379.999, 255.238],
            [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05],
            t1,
        ),
    ]
}

/// A fisheye pair on EuRoC's mounting.
pub fn fisheye_stereo() -> [CameraCalibration; 2] {
    euroc_stereo().map(|mut c| {
        c.intrinsics = Intrinsics {
            fx: 250.0,
            fy: 250.0,
            cx: 375.5,
            cy: 239.5,
        };
        c.distortion = Distortion::Equidistant {
            k1: 0.0121,
            k2: -0.0132,
            k3: 0.0043,
            k4: -0.0007,
        };
        c
    })
}

/// Wall textures: the CC0 photos without people (a person on a wall would be a false target for
/// the detector) plus procedural ones; the astronaut photo, when found, is appended last and used
/// only for the target billboard. Returns the textures, how many are for walls, and the
/// astronaut's index.
fn load_textures(photos: Option<&Path>, seed: u64) -> (Vec<Texture>, usize, Option<usize>) {
    let mut textures = Vec::new();
    let load = |name: &str| -> Option<Texture> {
        let path = photos?.join(name);
        match image::open(&path) {
            Ok(img) => Some(Texture::from_image(&img.to_luma8(), 512)),
            Err(e) => {
                tracing::warn!("texture {}: {e}; skipped", path.display());
                None
            }
        }
    };
    for name in [
        "chelsea.png",
        "coffee.png",
        "motorcycle_left.png",
        "rocket.jpg",
    ] {
        textures.extend(load(name));
    }
    for k in 0..4 {
        textures.push(Texture::procedural(seed.wrapping_add(k * 7919), 512));
    }
    let walls = textures.len();
    let astronaut = load("astronaut.png").map(|t| {
        textures.push(t);
        walls
    });
    (textures, walls, astronaut)
}

fn random_material(
    rng: &mut ChaCha8Rng,
    n_textures: usize,
    texels_per_m: f64,
    light: f32,
    panel_m: f64,
) -> Material {
    Material {
        texture: rng.random_range(0..n_textures),
        texels_per_m: texels_per_m * rng.random_range(0.7..1.4),
        offset: (rng.random_range(0.0..4096.0), rng.random_range(0.0..4096.0)),
        gain: light * rng.random_range(0.85..1.1),
        bias: rng.random_range(-10.0..10.0),
        panel_m,
        salt: rng.random(),
    }
}

/// Lighting per face (index 2*axis + positive): floors bright, ceilings dim, walls in between,
/// so edges between faces show as they do under real room lights.
const FACE_LIGHT: [f32; 6] = [0.8, 0.7, 0.75, 0.85, 0.9, 0.55];

/// Builds the room around the flight: walls, floor, ceiling and obstacle boxes kept at least
/// `clearance` from every sample of the path (and the target's path).
fn build_scene(
    room: Room,
    bounds: Aabb,
    keep_clear: &[Vector3<f64>],
    photos: Option<&Path>,
    seed: u64,
) -> (Scene, Option<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (textures, n, astronaut) = load_textures(photos, seed);
    let (wall_density, panel_m, n_boxes, size_range, clearance) = match room {
        Room::Vicon => (300.0, 1.1, 8, (0.4, 1.3), 0.9),
        Room::Hall => (160.0, 2.5, 16, (1.0, 3.5), 1.5),
    };
    let room_faces =
        std::array::from_fn(|i| random_material(&mut rng, n, wall_density, FACE_LIGHT[i], panel_m));
    let mut boxes = Vec::new();
    let mut attempts = 0;
    while boxes.len() < n_boxes && attempts < 2000 {
        attempts += 1;
        let sx = rng.random_range(size_range.0..size_range.1);
        let sy = rng.random_range(size_range.0..size_range.1);
        let sz = rng.random_range(size_range.0..size_range.1 * 1.6);
        let x = rng.random_range(bounds.min.x + 0.2..bounds.max.x - sx - 0.2);
        let y = rng.random_range(bounds.min.y + 0.2..bounds.max.y - sy - 0.2);
        let b = Aabb {
            min: Vector3::new(x, y, bounds.min.z),
            max: Vector3::new(x + sx, y + sy, bounds.min.z + sz),
        };
        if keep_clear.iter().any(|p| b.contains(p, clearance))
            || boxes
                .iter()
                .any(|(o, _): &(Aabb, _)| o.contains(&b.min, 0.1))
        {
            continue;
        }
        let faces = std::array::from_fn(|i| {
            random_material(
                &mut rng,
                n,
                wall_density * 1.5,
                FACE_LIGHT[i],
                f64::INFINITY,
            )
        });
        boxes.push((b, faces));
    }
    (
        Scene {
            room: bounds,
            room_faces,
            boxes,
            billboard: None,
            spheres: Vec::new(),
            wall_textures: n,
            textures,
        },
        astronaut,
    )
}

/// The target: a person billboard walking an ellipse on the floor at about 0.4 m/s.
pub struct TargetPath {
    centre: Vector3<f64>,
    radii: (f64, f64),
    omega: f64,
}

impl TargetPath {
    /// Centre of the billboard (world) and its velocity at `t`.
    pub fn state(&self, t: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (s, c) = (self.omega * t).sin_cos();
        let p = self.centre + Vector3::new(self.radii.0 * c, self.radii.1 * s, 0.0);
        let v = Vector3::new(
            -self.radii.0 * self.omega * s,
            self.radii.1 * self.omega * c,
            0.0,
        );
        (p, v)
    }
}

/// Billboard size, metres (square, like the photo).
const TARGET_SIZE: f64 = 1.2;

fn path_stats(motion: &dyn Motion, duration: f64) -> (Vec<Vector3<f64>>, f64, f64, Aabb) {
    let mut samples = Vec::new();
    let (mut len, mut vmax) = (0.0, 0.0f64);
    let mut lo = Vector3::repeat(f64::MAX);
    let mut hi = Vector3::repeat(f64::MIN);
    let n = (duration * 20.0).ceil() as usize;
    let mut prev: Option<Vector3<f64>> = None;
    for k in 0..=n {
        let (p, v, _) = motion.translational(duration * k as f64 / n as f64);
        if let Some(q) = prev {
            len += (p - q).norm();
        }
        prev = Some(p);
        vmax = vmax.max(v.norm());
        lo = lo.inf(&p);
        hi = hi.sup(&p);
        samples.push(p);
    }
    (samples, len, vmax, Aabb { min: lo, max: hi })
}

/// Writes a simulated sequence to `out` (an ASL folder), reporting progress through `progress`
/// (frames done, frames total).
pub fn simulate(
    out: &Path,
    opts: &SimOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<SimReport, SimError> {
    let start = std::time::Instant::now();
    if !(opts.seconds > 0.0 && opts.seconds.is_finite()) {
        return Err(SimError::Invalid(
            "--seconds must be a positive number".into(),
        ));
    }
    if !(opts.rate_cam_hz > 0.0
        && opts.rate_imu_hz >= opts.rate_cam_hz
        && opts.rate_imu_hz <= 10_000.0)
    {
        return Err(SimError::Invalid(
            "rates must satisfy 0 < camera rate <= IMU rate <= 10000 Hz".into(),
        ));
    }
    if !(opts.time_offset_s.is_finite() && opts.time_offset_s.abs() <= 0.5) {
        return Err(SimError::Invalid(
            "--time-offset-ms must be between -500 and 500".into(),
        ));
    }
    if !(opts.extrinsic_error_deg.is_finite()
        && opts.extrinsic_error_m.is_finite()
        && opts.extrinsic_error_deg.abs() <= 30.0
        && opts.extrinsic_error_m.abs() <= 0.5)
    {
        return Err(SimError::Invalid(
            "--extrinsic-error-deg must be within 30 deg and --extrinsic-error-m within 0.5 m"
                .into(),
        ));
    }
    // Motion.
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
    // A copied IMU must cover the rendered span: clip to its end, refuse a late start.
    let real = match &opts.imu_from {
        Some(dir) => {
            let real = EurocSequence::open(dir, &ReadOptions::default())?;
            let samples = real
                .imu
                .as_ref()
                .map(|i| i.samples.as_slice())
                .unwrap_or_default();
            let (Some(first), Some(last)) = (samples.first().copied(), samples.last().copied())
            else {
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
            Some((dir.clone(), real, (last.t_ns - t0_ns) as f64 * 1e-9))
        }
        None => None,
    };
    let duration = motion
        .duration()
        .min(opts.seconds)
        .min(real.as_ref().map_or(f64::INFINITY, |r| r.2));
    let hard = matches!(opts.motion, MotionSource::Scenario(s) if s.hard());

    // World: the scenario's room, or a Vicon-sized room around a recorded path.
    let (mut keep, path_len, vmax, path_box) = path_stats(motion.as_ref(), duration);
    let bounds = match (&opts.motion, room) {
        (MotionSource::Scenario(_), Room::Vicon) => Aabb {
            min: Vector3::new(-4.0, -4.0, 0.0),
            max: Vector3::new(4.0, 4.0, 4.0),
        },
        (MotionSource::Scenario(_), Room::Hall) => Aabb {
            min: Vector3::new(-10.0, -10.0, 0.0),
            max: Vector3::new(10.0, 10.0, 10.0),
        },
        (MotionSource::Trajectory(_), _) => {
            let c = 0.5 * (path_box.min + path_box.max);
            let half_x = (0.5 * (path_box.max.x - path_box.min.x) + 2.0).max(4.0);
            let half_y = (0.5 * (path_box.max.y - path_box.min.y) + 2.0).max(4.0);
            Aabb {
                min: Vector3::new(c.x - half_x, c.y - half_y, (path_box.min.z - 0.8).min(0.0)),
                max: Vector3::new(c.x + half_x, c.y + half_y, (path_box.max.z + 1.5).max(4.0)),
            }
        }
    };
    if !(0..3).all(|i| path_box.min[i] > bounds.min[i] && path_box.max[i] < bounds.max[i]) {
        return Err(SimError::Invalid(format!(
            "the flight leaves the {room:?} room"
        )));
    }
    let target = opts.target.then(|| {
        let c = Vector3::new(
            0.5 * (bounds.min.x + bounds.max.x),
            0.5 * (bounds.min.y + bounds.max.y),
            bounds.min.z + 0.5 * TARGET_SIZE,
        );
        let r = 0.3 * (bounds.max.x - bounds.min.x).min(bounds.max.y - bounds.min.y);
        TargetPath {
            centre: c,
            radii: (r, 0.7 * r),
            omega: 0.4 / r,
        }
    });
    if let Some(tp) = &target {
        for k in 0..200 {
            keep.push(tp.state(duration * k as f64 / 200.0).0);
        }
    }
    // Each room kind draws its own world from the seed.
    let world_seed = opts.seed ^ if room == Room::Hall { 0x4a11 } else { 0x51c0 };
    let (mut scene, astronaut) =
        build_scene(room, bounds, &keep, opts.photos.as_deref(), world_seed);
    let target_texture = match (&target, astronaut) {
        (Some(_), None) => {
            return Err(SimError::Invalid(
                "--target needs the photo data/images/astronaut.png from the shared data (set RPEOD_SHARED)".into(),
            ));
        }
        (_, t) => t,
    };

    // Sensors and writer.
    let cams = match opts.camera {
        CameraKind::Pinhole => euroc_stereo(),
        CameraKind::Fisheye => fisheye_stereo(),
    }
    .map(|mut c| {
        c.rate_hz = opts.rate_cam_hz;
        c
    });
    let imu_calib = ImuCalibration {
        rate_hz: opts.rate_imu_hz,
        ..ImuCalibration::euroc_default()
    };
    // What the calibration files say (the truth unless an error is asked for).
    let written = if opts.extrinsic_error_deg != 0.0 || opts.extrinsic_error_m != 0.0 {
        perturb_extrinsics(&cams, opts.extrinsic_error_deg, opts.extrinsic_error_m)
    } else {
        cams.clone()
    };
    let td_ns = (opts.time_offset_s * 1e9).round() as TimestampNs;
    let mut w = EurocWriter::create(
        out,
        &WriterSetup {
            cameras: &written,
            imu: Some(&imu_calib),
            groundtruth: true,
            comment: &format!(
                "rpeod simulator: {label}, seed {}{}",
                opts.seed,
                calibration_note(opts)
            ),
        },
    )?;
    let state_at =
        |t_ns: TimestampNs| -> MotionState { motion.state((t_ns - t0_ns) as f64 * 1e-9) };
    let end_ns = t0_ns + (duration * 1e9).round() as TimestampNs;

    // IMU and ground truth.
    let mut imu_samples = 0;
    match &real {
        Some((dir, real, _)) => {
            let imu = real.imu.as_ref().ok_or_else(|| {
                SimError::Invalid(format!("{}: no imu0/data.csv to copy", dir.display()))
            })?;
            let gt = real.groundtruth.clone().unwrap_or_default();
            for s in imu
                .samples
                .iter()
                .filter(|s| s.t_ns >= t0_ns && s.t_ns <= end_ns)
            {
                w.write_imu(s)?;
                let st = state_at(s.t_ns);
                let (bg, ba) = interpolate_biases(&gt, s.t_ns);
                w.write_groundtruth(&GroundTruthState {
                    t_ns: s.t_ns,
                    pose: st.pose,
                    velocity: Some(st.velocity),
                    gyro_bias: bg,
                    accel_bias: ba,
                })?;
                imu_samples += 1;
            }
            if imu_samples == 0 {
                return Err(SimError::Invalid(format!(
                    "{}: its IMU does not overlap the trajectory's time span",
                    dir.display()
                )));
            }
        }
        None => {
            let mut synth = imu::ImuSynth::new(
                opts.seed,
                opts.rate_imu_hz,
                opts.noise.then_some(imu_calib.clone()),
            );
            let n = (duration * opts.rate_imu_hz).floor() as usize;
            for k in 0..=n {
                let t_ns = t0_ns + (k as f64 * 1e9 / opts.rate_imu_hz).round() as TimestampNs;
                let st = state_at(t_ns);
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
                imu_samples += 1;
            }
        }
    }

    // Images.
    let rigs: Vec<CameraRig> = cams.iter().map(CameraRig::new).collect();
    let n_frames = (duration * opts.rate_cam_hz).floor() as usize + 1;
    let mut target_csv = match &target {
        Some(_) => {
            let p = out.join("mav0/target0/data.csv");
            let mut f = create_file(&p)?;
            writeln!(
                f,
                "#timestamp [ns],p_x [m],p_y [m],p_z [m],v_x [m s^-1],v_y [m s^-1],v_z [m s^-1]"
            )
            .map_err(|e| DatasetError::Io {
                path: p.clone(),
                err: e,
            })?;
            Some((p, f))
        }
        None => None,
    };
    let depth_dir = out.join("mav0/depth0");
    let mut depth_csv = if opts.depth {
        std::fs::create_dir_all(depth_dir.join("data")).map_err(|e| DatasetError::Io {
            path: depth_dir.clone(),
            err: e,
        })?;
        std::fs::write(
            depth_dir.join("sensor.yaml"),
            crate::dataset::sensor_yaml::camera_yaml(
                "depth aligned with cam0, 16-bit millimetres",
                &written[0],
            ),
        )
        .map_err(|e| DatasetError::Io {
            path: depth_dir.join("sensor.yaml"),
            err: e,
        })?;
        let p = depth_dir.join("data.csv");
        let mut f = create_file(&p)?;
        writeln!(f, "#timestamp [ns],filename").map_err(|e| DatasetError::Io {
            path: p.clone(),
            err: e,
        })?;
        Some((p, f))
    } else {
        None
    };
    for j in 0..n_frames {
        let t_ns = t0_ns + (j as f64 * 1e9 / opts.rate_cam_hz).round() as TimestampNs;
        let t = (t_ns - t0_ns) as f64 * 1e-9;
        if let (Some(tp), Some(tex)) = (&target, target_texture) {
            let (p, v) = tp.state(t);
            let cam = state_at(t_ns).pose.translation.vector;
            let mut n = cam - p;
            n.z = 0.0;
            let normal = if n.norm() > 1e-6 {
                n.normalize()
            } else {
                Vector3::x()
            };
            scene.billboard = Some(Billboard {
                base: p - Vector3::new(0.0, 0.0, 0.5 * TARGET_SIZE),
                width: TARGET_SIZE,
                height: TARGET_SIZE,
                normal,
                texture: tex,
            });
            if let Some((path, f)) = &mut target_csv {
                writeln!(
                    f,
                    "{t_ns},{:?},{:?},{:?},{:?},{:?},{:?}",
                    p.x, p.y, p.z, v.x, v.y, v.z
                )
                .map_err(|e| DatasetError::Io {
                    path: path.clone(),
                    err: e,
                })?;
            }
        }
        // Exposure 8 ms: three sub-poses for motion blur in the hard scenario.
        let poses: Vec<Isometry3<f64>> = if hard && opts.noise {
            [-4_000_000, 0, 4_000_000]
                .iter()
                .map(|dt| state_at((t_ns + dt).clamp(t0_ns, end_ns)).pose)
                .collect()
        } else {
            vec![state_at(t_ns).pose]
        };
        let effects = if hard && opts.noise {
            Effects {
                noise_sigma: 2.5,
                vignetting: 0.35,
                gain: 1.0 + 0.25 * (0.5 * t).sin() as f32,
            }
        } else {
            Effects::default()
        };
        for (c, rig) in rigs.iter().enumerate() {
            let want_depth = c == 0 && opts.depth;
            let (img, depth) = rig.render(
                &scene,
                &poses,
                &effects,
                opts.seed ^ ((j as u64) << 8) ^ c as u64,
                want_depth,
            );
            // Stamped `td` early: the camera's clock (t_imu = t_cam + td).
            let stamp = t_ns - td_ns;
            w.write_frame(c, stamp, &img)?;
            if let (Some(d), Some((path, f))) = (depth, &mut depth_csv) {
                let mm = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
                    rig.camera.width,
                    rig.camera.height,
                    d.iter()
                        .map(|z| (z * 1000.0).round().clamp(0.0, 65535.0) as u16)
                        .collect(),
                )
                .expect("sized buffer");
                let png = depth_dir.join("data").join(format!("{stamp}.png"));
                mm.save(&png).map_err(|e| DatasetError::Image {
                    path: png.clone(),
                    msg: e.to_string(),
                })?;
                writeln!(f, "{stamp},{stamp}.png").map_err(|e| DatasetError::Io {
                    path: path.clone(),
                    err: e,
                })?;
            }
        }
        progress(j + 1, n_frames);
    }
    for (path, mut f) in [target_csv, depth_csv].into_iter().flatten() {
        f.flush().map_err(|e| DatasetError::Io { path, err: e })?;
    }
    w.finish()?;
    Ok(SimReport {
        out: out.display().to_string(),
        motion: label,
        frames: n_frames,
        imu_samples,
        duration_s: duration,
        path_length_m: path_len,
        max_speed_mps: vmax,
        elapsed_s: start.elapsed().as_secs_f64(),
    })
}

/// What the written calibration hides, for the sensor.yaml comments (empty when nothing).
fn calibration_note(opts: &SimOptions) -> String {
    let mut note = String::new();
    if opts.time_offset_s != 0.0 {
        note += &format!(
            "; camera stamps = capture time - {} s (t_imu = t_cam + td)",
            opts.time_offset_s
        );
    }
    if opts.extrinsic_error_deg != 0.0 || opts.extrinsic_error_m != 0.0 {
        note += &format!(
            "; T_BS off by {} deg, {} m (sim::perturb_extrinsics)",
            opts.extrinsic_error_deg, opts.extrinsic_error_m
        );
    }
    note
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
