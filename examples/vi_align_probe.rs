//! Runs the monocular visual-inertial alignment (`estimator::vi_align`) on the first seconds of
//! a EuRoC folder, once per frame over the last ~second of frames (0.1 s apart, as the
//! estimator selects them), and prints what it found against the ground truth: scale error of
//! the distance flown, velocity and tilt errors, gyro bias, or why it refused.
//! Run: `cargo run --release --example vi_align_probe -- DIR [SECONDS [SPACING_S]]`.

use std::path::PathBuf;

use anyhow::Context as _;
use nalgebra::Vector2;
use rpeod::dataset::{EurocSequence, Event, Player, PlayerOptions};
use rpeod::estimator::static_init::tilt_error_deg;
use rpeod::estimator::vi_align::{AlignFrame, AlignParams, align};
use rpeod::frontend::{Tracker, TrackerParams};
use rpeod::measurement::FrameFeatures;
use rpeod::vio::imu_params;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() >= 2, "usage: vi_align_probe SEQ_DIR [SECONDS]");
    let dir = PathBuf::from(&args[1]);
    let seconds: f64 = args.get(2).map_or(Ok(3.0), |s| s.parse())?;
    let spacing_ns = (args.get(3).map_or(Ok(0.1), |s| s.parse::<f64>())? * 1e9) as i64 - 5_000_000;
    let seq = EurocSequence::open(&dir, &Default::default())?;
    let cal = seq.cam0.as_ref().context("no cam0")?.calib.clone();
    let gt = seq.groundtruth_trajectory();
    let gt_rows = seq.groundtruth.clone().context("no ground truth")?;
    let mut tracker = Tracker::new(
        TrackerParams {
            stereo: false,
            ..TrackerParams::default()
        },
        &cal,
        None,
    );
    let player = Player::new(
        &seq,
        PlayerOptions {
            speed: 0.0,
            stereo: false,
            load_images: true,
        },
    );
    let params = imu_params(&seq);
    let p = AlignParams {
        focal_px: 0.5 * (cal.intrinsics.fx + cal.intrinsics.fy),
        ..AlignParams::default()
    };
    let mut imu = Vec::new();
    let mut frames: Vec<AlignFrame> = Vec::new();
    let mut ff = FrameFeatures::default();
    let mut t_first = None;
    let gt_at = |t: i64| gt.stamps_ns.partition_point(|&s| s < t).min(gt.len() - 1);
    for ev in player {
        match ev? {
            Event::Imu(s) => imu.push(s),
            Event::Frame(f) => {
                let t0 = *t_first.get_or_insert(f.t_ns);
                if (f.t_ns - t0) as f64 * 1e-9 > seconds {
                    break;
                }
                tracker.process(f.t_ns, f.cam0.as_raw(), None, &mut ff)?;
                frames.push(AlignFrame {
                    t_ns: ff.t_ns,
                    features: ff
                        .obs
                        .iter()
                        .filter(|o| o.cam == 0)
                        .map(|o| (o.id, Vector2::new(o.x, o.y)))
                        .collect(),
                });
                // The estimator's selection: back from the newest, 0.1 s apart, at most 10.
                let mut sel: Vec<&AlignFrame> = Vec::new();
                for a in frames.iter().rev() {
                    if sel.len() >= 10 {
                        break;
                    }
                    if sel.last().is_none_or(|l| l.t_ns - a.t_ns >= spacing_ns) {
                        sel.push(a);
                    }
                }
                sel.reverse();
                let sel: Vec<AlignFrame> = sel.into_iter().cloned().collect();
                if imu.last().is_none_or(|s| s.t_ns < f.t_ns) {
                    continue;
                }
                let t = (f.t_ns - t0) as f64 * 1e-9;
                if std::env::var_os("PROBE_SFM").is_some()
                    && let Ok(sfm) = rpeod::estimator::vi_align::structure_from_motion(&sel, &p)
                {
                    // SfM against the truth: relative rotation error of consecutive frames,
                    // and the angle between the estimated and true camera displacement.
                    let t_b_c = cal.t_b_s;
                    let cam = |k: usize| gt.poses[gt_at(sel[k].t_ns)] * t_b_c;
                    let (mut rot_err, mut dir_err): (f64, f64) = (0.0, 0.0);
                    let mut ratios = Vec::new();
                    for k in 1..sel.len() {
                        let rel_est = sfm.poses[k] * sfm.poses[k - 1].inverse();
                        let rel_gt = cam(k).inverse() * cam(k - 1);
                        rot_err =
                            rot_err.max(rel_est.rotation.angle_to(&rel_gt.rotation).to_degrees());
                        // Displacement in the c0 frame vs truth in the reference camera frame.
                        let c_est = sfm.poses[k].inverse().translation.vector
                            - sfm.poses[0].inverse().translation.vector;
                        let l = sfm.reference;
                        let c_gt = cam(l).inverse_transform_vector(
                            &(cam(k).translation.vector - cam(0).translation.vector),
                        );
                        dir_err = dir_err.max(c_est.angle(&c_gt).to_degrees());
                        ratios.push(c_gt.norm() / c_est.norm());
                    }
                    println!(
                        "   sfm: ref {}, max rel-rot err {rot_err:.3} deg, max dir err {dir_err:.2} deg, scale ratios {:?}",
                        sfm.reference,
                        ratios.iter().map(|r| format!("{r:.3}")).collect::<Vec<_>>()
                    );
                }
                match align(&sel, &imu, &cal.t_b_s, &params, &p) {
                    Ok(a) => {
                        let (i0, i1) = (gt_at(sel[0].t_ns), gt_at(sel[sel.len() - 1].t_ns));
                        let n = a.states.len() - 1;
                        let d_est = (a.states[n].position - a.states[0].position).norm();
                        let d_true = (gt.poses[i1].translation.vector
                            - gt.poses[i0].translation.vector)
                            .norm();
                        let mut verr: f64 = 0.0;
                        let mut tilt: f64 = 0.0;
                        for (k, s) in a.states.iter().enumerate() {
                            let g = &gt_rows[gt_at(sel[k].t_ns)];
                            let ve = s.rotation.inverse() * s.velocity;
                            let vg = g.pose.rotation.inverse() * g.velocity.unwrap_or_default();
                            verr = verr.max((ve - vg).norm());
                            tilt = tilt.max(tilt_error_deg(&s.rotation, &g.pose.rotation));
                        }
                        let bg = gt_rows[gt_at(sel[n].t_ns)].gyro_bias.unwrap_or_default();
                        println!(
                            "{t:.2} s: OK scale err {:+.1} % (std {:.2}), max |v| err {verr:.3} m/s, tilt {tilt:.2} deg, bg err {:.4}, |g| err {:+.2}, ref {} {:.0} px, {} pts",
                            (d_est / d_true - 1.0) * 100.0,
                            a.scale_rel_std,
                            (a.gyro_bias - bg).norm(),
                            a.gravity_error,
                            a.reference,
                            a.parallax_px,
                            a.points.len()
                        );
                    }
                    Err(e) => println!("{t:.2} s: {e}"),
                }
            }
        }
    }
    Ok(())
}
