//! What the estimator would reach with drift-free tracks: on a simulated sequence written with
//! `--depth`, the front end runs as usual (which features exist, when they are lost), but each
//! observation is replaced by the true projection of the feature's first sighting (lifted with
//! the rendered depth and the true pose), plus white noise of NOISE_PX. Comparing the ATE with
//! `rpeod euroc` on the same folder separates front-end errors from estimator errors.
//! Run: `cargo run --release --example oracle_vio -- DIR NOISE_PX [WINDOW]` (writes
//! `oracle.tum` in the working directory; evaluate it with `rpeod eval --gt DIR --est oracle.tum`).
//!
//! Online calibration (`estimator::online_calib`): `ORACLE_TIME_OFFSET_S=0.01` projects each
//! observation at the pose `td` after its stamp (a camera stamped `td` early) and
//! `ORACLE_ESTIMATE=td|ext|both` turns the estimation on; with either, the features' velocities
//! are the backward differences of the oracle's own positions (as the front end computes them
//! from its tracks), and the final calibration estimate is printed. `ORACLE_CONFIG=FILE` takes
//! that configuration's `[estimator]`. It also prints the position NEES (`eval::consistency`).
//! `ORACLE_NOISE_CAM=0|1` puts the noise on one camera only: with 1 the landmarks' anchors
//! (always cam0 observations) are exact, which separates the anchor's share of the error.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::Context as _;
use nalgebra::{Point3, Vector2, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rpeod::dataset::{EurocSequence, Event, Player, PlayerOptions, Trajectory};
use rpeod::estimator::{EstimatorParams, Rig};
use rpeod::frontend::{Tracker, TrackerParams};
use rpeod::geometry::camera::Camera;
use rpeod::measurement::FrameFeatures;
use rpeod::target::DepthStream;
use rpeod::vio::{VioCore, imu_params};

mod common;
use common::{depth_at, pose_at};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        args.len() >= 3,
        "usage: oracle_vio SEQ_DIR NOISE_PX [WINDOW]"
    );
    let dir = PathBuf::from(&args[1]);
    let noise_px: f64 = args[2].parse()?;
    let seq = EurocSequence::open(&dir, &Default::default())?;
    let depth = DepthStream::open(&dir)?.context("the sequence has no mav0/depth0")?;
    let cals = [
        seq.cam0.as_ref().context("no cam0")?.calib.clone(),
        seq.cam1.as_ref().context("no cam1")?.calib.clone(),
    ];
    let cams = [
        Camera::from_calibration(&cals[0]),
        Camera::from_calibration(&cals[1]),
    ];
    let gt = seq.groundtruth_trajectory();
    let pose = |t: i64| pose_at(&gt, t);
    // `ORACLE_CONFIG=FILE`: that configuration's `[estimator]` instead of the defaults.
    let mut params = match std::env::var_os("ORACLE_CONFIG") {
        Some(p) => rpeod::config::Config::load(std::path::Path::new(&p))?.estimator,
        None => EstimatorParams::default(),
    };
    if let Some(w) = args.get(3) {
        params.window_size = w.parse()?;
    }
    let td_ns = match std::env::var("ORACLE_TIME_OFFSET_S") {
        Ok(v) => (v.parse::<f64>()? * 1e9).round() as i64,
        Err(_) => 0,
    };
    let estimate = std::env::var("ORACLE_ESTIMATE").unwrap_or_default();
    params.estimate_time_offset = matches!(estimate.as_str(), "td" | "both");
    params.estimate_extrinsics = matches!(estimate.as_str(), "ext" | "both");
    let calibrating = td_ns != 0 || !estimate.is_empty();
    // cam0 positions of the previous frame, for the velocities.
    let mut previous: (i64, HashMap<u64, (f64, f64)>) = (0, HashMap::new());
    let mut tracker = Tracker::new(TrackerParams::default(), &cals[0], Some(&cals[1]));
    let mut core = VioCore::new(
        params,
        Rig::from_calibration(&cals[0], Some(&cals[1])),
        imu_params(&seq),
    );
    let player = Player::new(
        &seq,
        PlayerOptions {
            speed: 0.0,
            stereo: true,
            load_images: true,
        },
    );
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let normal = Normal::new(0.0, noise_px.max(1e-12))?;
    // `ORACLE_NOISE_CAM=0|1`: noise on that camera's observations only. Anchors are cam0
    // observations, so with 1 they are exact and only the stereo partners are noisy.
    let noise_cam: Option<u8> = match std::env::var("ORACLE_NOISE_CAM") {
        Ok(v) => Some(v.parse().context("ORACLE_NOISE_CAM: 0 or 1")?),
        Err(_) => None,
    };
    let mut world: HashMap<u64, Option<Vector3<f64>>> = HashMap::new();
    let (mut ff, mut oracle) = (FrameFeatures::default(), FrameFeatures::default());
    let mut traj = Trajectory::default();
    // Optimised estimates with their position variances, for the consistency check.
    let mut with_var = Vec::new();
    for ev in player {
        match ev? {
            Event::Imu(s) => {
                if let (Some(o), _) = core.push_imu(&s)? {
                    traj.push(o.t_ns, o.state.pose());
                    with_var.push((o.t_ns, o.state.pose(), o.position_var));
                }
            }
            Event::Frame(f) => {
                let right = f.cam1.as_ref().map(|i| i.as_raw().as_slice());
                tracker.process(f.t_ns, f.cam0.as_raw(), right, &mut ff)?;
                let t_w_b = pose(f.t_ns).context("no ground truth at a frame")?;
                let d = depth.load(f.t_ns, 1_000_000)?;
                oracle.t_ns = ff.t_ns;
                oracle.tracked = ff.tracked;
                oracle.previous = ff.previous;
                oracle.obs.clear();
                for o in &ff.obs {
                    let p_w = *world.entry(o.id).or_insert_with(|| {
                        if o.cam != 0 {
                            return None;
                        }
                        let (u, v) = (o.u as f64, o.v as f64);
                        let z = depth_at(d.as_ref()?, u, v)?;
                        let ray = cams[0].unproject(&Vector2::new(u, v))?;
                        let p_c = Point3::from(ray * (z / ray.z));
                        Some((t_w_b * cals[0].t_b_s * p_c).coords)
                    });
                    let Some(p_w) = p_w else { continue };
                    let c = o.cam as usize;
                    let Some(t_w_b_seen) = pose(f.t_ns + td_ns) else {
                        continue;
                    };
                    let p = (t_w_b_seen * cals[c].t_b_s).inverse() * Point3::from(p_w);
                    let Some(uv) = cams[c].project(&p.coords) else {
                        continue;
                    };
                    let noisy = noise_cam.is_none_or(|k| k == o.cam);
                    let uv = if noise_px > 0.0 && noisy {
                        uv + Vector2::new(normal.sample(&mut rng), normal.sample(&mut rng))
                    } else {
                        uv
                    };
                    let Some(n) = cams[c].undistort_normalized(&uv) else {
                        continue;
                    };
                    let mut q = *o;
                    (q.u, q.v, q.x, q.y) = (uv.x as f32, uv.y as f32, n.x, n.y);
                    if calibrating {
                        let dt = (f.t_ns - previous.0) as f64 * 1e-9;
                        (q.vx, q.vy) = match previous.1.get(&o.id) {
                            Some(&(px, py)) if o.cam == 0 => ((n.x - px) / dt, (n.y - py) / dt),
                            _ => (0.0, 0.0),
                        };
                    }
                    oracle.obs.push(q);
                }
                previous.0 = f.t_ns;
                previous.1.clear();
                for q in oracle.obs.iter().filter(|q| q.cam == 0) {
                    previous.1.insert(q.id, (q.x, q.y));
                }
                if let Some(o) = core.push_frame(&oracle)? {
                    traj.push(o.t_ns, o.state.pose());
                    with_var.push((o.t_ns, o.state.pose(), o.position_var));
                }
            }
        }
    }
    if calibrating {
        println!("calibration: {:?}", core.estimator().calibration());
    }
    // With white noise of `pixel_sigma` on exact projections the estimator's noise model is
    // right, so its position NEES should be near 3 (`eval::consistency`).
    if let Some(c) = rpeod::eval::consistency::position_consistency(&gt, &with_var) {
        println!(
            "position NEES: mean {:.1}, median {:.1}, {:.3} of axis errors within 3 sigma ({} frames)",
            c.nees_mean, c.nees_median, c.within_3_sigma, c.frames
        );
    }
    rpeod::dataset::trajectory::write_tum(std::path::Path::new("oracle.tum"), &traj)?;
    println!(
        "wrote oracle.tum ({} poses, {} resets)",
        traj.len(),
        core.estimator().resets()
    );
    Ok(())
}
