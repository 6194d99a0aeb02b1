//! The robust loss's scale follows the tracks' noise (`[estimator] adaptive_robust_scale`): a
//! simulated flight's front-end output is recorded once, white noise of 1 px is added to every
//! observation (three times what the fixed Cauchy scale of 0.7 px was tuned on), and the same
//! noisy features are replayed with the scale fixed and adaptive. With it fixed, most residuals
//! sit in the loss's flat tail and stop constraining the poses. Hall-hard, where that shows in
//! 15 s; on 15 s of vicon-easy the two differ much less (`BENCHMARKS.md`, robust scale).

mod common;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rpeod::dataset::{EurocSequence, Trajectory};
use rpeod::estimator::EstimatorParams;
use rpeod::eval::{AlignMode, EvalOptions, evaluate};
use rpeod::sim::scenarios::Scenario;
use rpeod::sim::{MotionSource, SimOptions};
use rpeod::vio::{VioCore, imu_params};

#[path = "common/recorded.rs"]
mod recorded;
use recorded::{Recorded, Recording, record_frontend};

/// Replays `rec` and returns the ATE (SE(3)-aligned) and the median measured noise, px.
fn replay(seq: &EurocSequence, rec: &Recording, adaptive: bool) -> (f64, f64) {
    let params = EstimatorParams {
        max_solve_ms: 0.0,
        adaptive_robust_scale: adaptive,
        ..EstimatorParams::default()
    };
    let mut core = VioCore::new(params, rec.rig, imu_params(seq));
    let mut traj = Trajectory::default();
    let mut sigmas = Vec::new();
    for r in &rec.inputs {
        let out = match r {
            Recorded::Imu(s) => core.push_imu(s).unwrap().0,
            Recorded::Frame(f) => core.push_frame(f).unwrap(),
        };
        if let Some(o) = out {
            traj.push(o.t_ns, o.state.pose());
            let s = core.estimator().timing().residual_sigma_px;
            if s.is_finite() {
                sigmas.push(s);
            }
        }
    }
    assert_eq!(core.estimator().resets(), 0);
    assert!(traj.len() * 2 > rec.frames(), "{} estimates", traj.len());
    let opts = EvalOptions {
        align: AlignMode::Se3,
        ..EvalOptions::default()
    };
    let ate = evaluate(&seq.groundtruth_trajectory(), &traj, &opts)
        .unwrap()
        .report
        .ate_rmse_m;
    sigmas.sort_by(f64::total_cmp);
    (ate, sigmas[sigmas.len() / 2])
}

#[test]
fn noisy_tracks_keep_their_pull_with_the_adaptive_scale() {
    let Some((_dir, seq)) = common::simulated_flight(SimOptions {
        motion: MotionSource::Scenario(Scenario::HallHard),
        seconds: 15.0,
        ..SimOptions::default()
    }) else {
        return;
    };
    let mut rec = record_frontend(&seq);
    assert!(rec.stereo);
    let (clean_ate, clean_sigma) = replay(&seq, &rec, true);
    let noise = Normal::new(0.0, 1.0).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let f = rec.rig.focal_px;
    for r in &mut rec.inputs {
        if let Recorded::Frame(ff) = r {
            for o in &mut ff.obs {
                let (du, dv) = (noise.sample(&mut rng), noise.sample(&mut rng));
                o.u += du as f32;
                o.v += dv as f32;
                o.x += du / f;
                o.y += dv / f;
            }
        }
    }
    let (fixed_ate, _) = replay(&seq, &rec, false);
    let (adaptive_ate, sigma) = replay(&seq, &rec, true);
    eprintln!(
        "15 s hall-hard stereo: clean ATE {:.2} cm (noise {clean_sigma:.3} px); with 1 px \
         added: fixed scale {:.2} cm, adaptive {:.2} cm (noise {sigma:.3} px)",
        clean_ate * 100.0,
        fixed_ate * 100.0,
        adaptive_ate * 100.0
    );
    // The clean tracks never engage the rule, and the measurement sees the added noise (post-fit
    // residuals read somewhat below the truth).
    assert!(clean_sigma < 0.25, "clean tracks: {clean_sigma} px");
    assert!((0.7..1.2).contains(&sigma), "1 px added: {sigma} px");
    assert!(
        adaptive_ate < 0.7 * fixed_ate,
        "adaptive {adaptive_ate} m vs fixed {fixed_ate} m"
    );
}
