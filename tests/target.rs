//! Target localisation on simulated data with known geometry: a box around the target's
//! projection plus the simulator's depth0 lands on the target's ground truth, and so does the
//! stereo fallback (the front end's stereo matches inside the box) used without depth0.

mod common;

use nalgebra::{Point3, Vector3};
use rpeod::dataset::euroc::load_image;
use rpeod::frontend::{Tracker, TrackerParams};
use rpeod::geometry::Camera;
use rpeod::measurement::FrameFeatures;
use rpeod::sim::SimOptions;
use rpeod::target::{
    BoxPx, DepthStream, StereoDepths, localise, median_depth, median_stereo_depth,
};

#[test]
fn depth_and_pose_put_the_box_on_the_target() {
    let Some((dir, seq)) = common::simulated_flight(SimOptions {
        seconds: 3.0,
        rate_cam_hz: 4.0,
        target: true,
        depth: true,
        ..SimOptions::default()
    }) else {
        return;
    };
    let calib = &seq.cam0.as_ref().unwrap().calib;
    let camera = Camera::from_calibration(calib);
    let gt = seq.groundtruth.as_ref().unwrap();
    let depth = DepthStream::open(dir.path()).unwrap().expect("depth0");
    let target: Vec<(i64, Vector3<f64>)> =
        std::fs::read_to_string(dir.path().join("mav0/target0/data.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| {
                let (t, rest) = l.split_once(',').unwrap();
                let f: Vec<f64> = rest.split(',').map(|x| x.parse().unwrap()).collect();
                (t.parse().unwrap(), Vector3::new(f[0], f[1], f[2]))
            })
            .collect();
    let cam1 = &seq.cam1.as_ref().unwrap().calib;
    let t_c0_c1 = calib.t_b_s.inverse() * cam1.t_b_s;
    let mut stereo_checked = 0;
    let mut checked = 0;
    for (t, p_w) in &target {
        let t_w_b = gt.iter().find(|s| s.t_ns == *t).unwrap().pose;
        let p_c = (t_w_b * calib.t_b_s).inverse() * Point3::from(*p_w);
        let Some(uv) = camera.project(&p_c.coords) else {
            continue;
        };
        if !camera.in_image(&uv, 30.0) {
            continue;
        }
        // A box of the billboard's apparent size (1.2 m) around its centre.
        let half = 0.5 * 1.2 * calib.intrinsics.fx / p_c.z;
        let b = BoxPx {
            x1: uv.x - 0.4 * half,
            y1: uv.y - half,
            x2: uv.x + 0.4 * half,
            y2: uv.y + half,
        };
        let img = depth.load(*t, 0).unwrap().expect("a depth image per frame");
        let z = median_depth(&img, &b, 0.3, 0.2, 30.0).expect("valid depth on the target");
        let p = localise(&camera, &b, z, &t_w_b, &calib.t_b_s).unwrap();
        let err = (p - p_w).norm();
        println!(
            "t {t}: range {z:.3} m (true {:.3}), error {err:.3} m",
            p_c.z
        );
        assert!(err < 0.02, "localised {err:.3} m from the target");
        checked += 1;

        // Without depth: a tracker's stereo matches on this frame pair.
        let pair = seq
            .stereo_pairs
            .iter()
            .find(|p| seq.cam0.as_ref().unwrap().frames[p.left].t_ns == *t)
            .expect("a stereo pair at the target's time");
        let left = load_image(
            &seq.cam0.as_ref().unwrap().frames[pair.left].path,
            Some(calib),
        )
        .unwrap();
        let right = load_image(
            &seq.cam1.as_ref().unwrap().frames[pair.right].path,
            Some(cam1),
        )
        .unwrap();
        let mut tracker = Tracker::new(TrackerParams::default(), calib, Some(cam1));
        let mut ff = FrameFeatures::default();
        tracker
            .process(*t, left.as_raw(), Some(right.as_raw().as_slice()), &mut ff)
            .unwrap();
        let mut points = Vec::new();
        StereoDepths::default().compute(&ff, &t_c0_c1, &mut points);
        if let Some(zs) = median_stereo_depth(&points, &b, 0.6, 0.2, 30.0, 2) {
            println!("    stereo range {zs:.3} m from {} points", points.len());
            assert!((zs - p_c.z).abs() < 0.1, "stereo range {zs} vs {}", p_c.z);
            stereo_checked += 1;
        }
    }
    assert!(
        checked >= 3,
        "the target should be in view in the first frames"
    );
    assert!(
        stereo_checked >= 2,
        "stereo ranged the target {stereo_checked} times"
    );
}
