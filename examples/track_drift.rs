//! How far the front end's tracks slide on the scene as they age: on a simulated sequence
//! written with `--depth`, each cam0 track's first observation is lifted to 3-D with the
//! rendered depth and the true pose, then projected into every later frame (both cameras) with
//! the true poses; the distance to where the tracker put the feature is its drift.
//! Run: `rpeod simulate --depth --out DIR ...`, `rpeod track DIR --out obs.csv`, then
//! `cargo run --release --example track_drift -- DIR obs.csv`.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::Context as _;
use nalgebra::{Point3, Vector2};
use rpeod::dataset::EurocSequence;
use rpeod::geometry::camera::Camera;
use rpeod::target::DepthStream;

mod common;
use common::{depth_at, pose_at};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() == 3, "usage: track_drift SEQ_DIR OBS_CSV");
    let dir = PathBuf::from(&args[1]);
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
    // id -> observations (t, cam, u, v) in file order (time order).
    let text = std::fs::read_to_string(&args[2])?;
    let mut tracks: HashMap<u64, Vec<(i64, u8, f64, f64)>> = HashMap::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        tracks.entry(f[2].parse()?).or_default().push((
            f[0].parse()?,
            f[1].parse()?,
            f[3].parse()?,
            f[4].parse()?,
        ));
    }
    let mut times: Vec<i64> = tracks
        .values()
        .flat_map(|o| o.iter().map(|x| x.0))
        .collect();
    times.sort_unstable();
    times.dedup();
    let frame_of = |t: i64| times.binary_search(&t).unwrap_or(0);
    // Buckets of track age in frames; errors per camera.
    let edges = [0usize, 1, 2, 5, 10, 20, 40, 80, usize::MAX];
    let mut errs: Vec<[Vec<f64>; 2]> = vec![Default::default(); edges.len() - 1];
    let mut depth_cache: HashMap<i64, Option<rpeod::target::depth::DepthImage>> = HashMap::new();
    let mut lifted = 0usize;
    let mut bias = [(Vector2::<f64>::zeros(), 0usize); 2];
    let mut perp: Vec<Vec<(f64, f64)>> = vec![Vec::new(); edges.len() - 1];
    for obs in tracks.values() {
        let Some(&(t0, _, u0, v0)) = obs.iter().find(|o| o.1 == 0) else {
            continue;
        };
        let d = depth_cache
            .entry(t0)
            .or_insert_with(|| depth.load(t0, 1_000_000).ok().flatten());
        let Some(z) = d.as_ref().and_then(|d| depth_at(d, u0, v0)) else {
            continue;
        };
        let (Some(ray), Some(t_w_b0)) = (cams[0].unproject(&Vector2::new(u0, v0)), pose(t0)) else {
            continue;
        };
        let p_c = Point3::from(ray * (z / ray.z));
        let p_w = t_w_b0 * cals[0].t_b_s * p_c;
        let p_w2 = t_w_b0 * cals[0].t_b_s * Point3::from(p_c.coords * 1.001);
        lifted += 1;
        let f0 = frame_of(t0);
        for &(t, cam, u, v) in obs {
            let Some(t_w_b) = pose(t) else { continue };
            let p = (t_w_b * cals[cam as usize].t_b_s).inverse() * p_w;
            let Some(uv) = cams[cam as usize].project(&p.coords) else {
                continue;
            };
            let age = frame_of(t) - f0;
            let p2 = (t_w_b * cals[cam as usize].t_b_s).inverse() * p_w2;
            let along = cams[cam as usize]
                .project(&p2.coords)
                .map(|uv2| uv2 - uv)
                .filter(|a| a.norm() > 1e-6)
                .map(|a| a.normalize());
            if age == 0 && cam == 0 {
                continue;
            }
            let b = edges
                .windows(2)
                .position(|w| age >= w[0] && age < w[1])
                .unwrap();
            let e = uv - Vector2::new(u, v);
            errs[b][cam as usize].push(e.norm());
            if e.norm() < 1.0 {
                bias[cam as usize].0 += e;
                bias[cam as usize].1 += 1;
            }
            if let Some(a) = along {
                let pa = e.dot(&a).abs();
                perp[b].push(((e.norm_squared() - pa * pa).max(0.0).sqrt(), pa));
            }
        }
    }
    println!("tracks lifted with depth: {lifted}");
    for (c, (sum, n)) in bias.iter().enumerate() {
        let m = sum / (*n).max(1) as f64;
        println!(
            "cam{c}: mean of (projection - track) over errors < 1 px: ({:.4}, {:.4}) px",
            m.x, m.y
        );
    }
    println!("age (frames) | cam0 n, median, rms (px) | cam1 n, median, rms (px)");
    for (b, e) in errs.iter_mut().enumerate() {
        let mut line = format!("{:>4}..{:<4}", edges[b], edges[b + 1].min(9999));
        for v in e.iter_mut() {
            v.sort_by(f64::total_cmp);
            let n = v.len();
            let med = if n > 0 { v[n / 2] } else { f64::NAN };
            let rms = (v.iter().map(|x| x * x).sum::<f64>() / n.max(1) as f64).sqrt();
            line += &format!(" | {n:>7} {med:>7.3} {rms:>7.3}");
        }
        let p = &mut perp[b];
        let mut a: Vec<f64> = p.iter().map(|x| x.0).collect();
        let mut c: Vec<f64> = p.iter().map(|x| x.1).collect();
        a.sort_by(f64::total_cmp);
        c.sort_by(f64::total_cmp);
        if !a.is_empty() {
            line += &format!(
                " | median across / along the depth direction {:.3} / {:.3}",
                a[a.len() / 2],
                c[c.len() / 2]
            );
        }
        println!("{line}");
    }
    Ok(())
}
