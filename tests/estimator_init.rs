//! Static initialisation on the real, still V1_01_micro recording.

mod common;

use rpeod::dataset::{EurocSequence, ReadOptions};
use rpeod::estimator::static_init::{StillnessParams, static_init, tilt_error_deg};
use rpeod::types::ImuSample;

#[test]
fn static_init_on_real_still_imu() {
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let imu = &seq.imu.as_ref().unwrap().samples;
    let gt = seq.groundtruth.as_ref().unwrap();
    // The first second of ground truth; the vehicle is still there.
    let (t0, t1) = (gt[0].t_ns, gt[0].t_ns + 1_000_000_000);
    let window: Vec<ImuSample> = imu
        .iter()
        .filter(|s| s.t_ns >= t0 && s.t_ns <= t1)
        .copied()
        .collect();
    let init = static_init(&window, &StillnessParams::default()).unwrap();
    let (bg, ba) = (gt[0].gyro_bias.unwrap(), gt[0].accel_bias.unwrap());
    let tilt = tilt_error_deg(&init.rotation, &gt[0].pose.rotation);
    // With the ground-truth accelerometer bias removed first, the tilt is what rest can give.
    let corrected: Vec<ImuSample> = window
        .iter()
        .map(|s| ImuSample {
            accel: s.accel - ba,
            ..*s
        })
        .collect();
    let tilt_corr = tilt_error_deg(
        &static_init(&corrected, &StillnessParams::default())
            .unwrap()
            .rotation,
        &gt[0].pose.rotation,
    );
    let bg_err = (init.gyro_bias - bg).norm();
    println!(
        "V1_01 static init over {} samples: gyro bias error {bg_err:.5} rad/s; tilt error {tilt:.3} deg \
         ({tilt_corr:.3} deg with the ground-truth accelerometer bias removed); |a| - g = {:.4} m/s^2",
        init.samples,
        init.mean_accel.norm() - rpeod::types::GRAVITY
    );
    assert!(bg_err < 1.5e-3, "gyro bias error {bg_err}");
    // The tilt error is the accelerometer bias across gravity (0.55 m/s^2 on y here): rest alone
    // cannot separate the two, the window optimiser must.
    let predicted = (ba.y.hypot(ba.z) / 9.81).atan().to_degrees();
    assert!(
        (tilt - predicted).abs() < 1.0,
        "tilt {tilt} vs bias-predicted {predicted}"
    );
    assert!(tilt_corr < 0.7, "tilt with bias removed {tilt_corr}");
    // Motion is refused: the last second of ground truth has the vehicle starting to move.
    let last = gt[gt.len() - 1].t_ns;
    let moving: Vec<ImuSample> = imu
        .iter()
        .filter(|s| s.t_ns > last && s.t_ns <= last + 3_000_000_000)
        .copied()
        .collect();
    assert!(static_init(&moving, &StillnessParams::default()).is_err());
}
