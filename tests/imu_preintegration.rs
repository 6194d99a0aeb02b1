//! IMU preintegration: every analytic Jacobian against finite differences, the covariance against
//! Monte Carlo, exactness on the noise-free simulator, and accuracy on real EuRoC V1_02 IMU.
//!
//! Conventions: world z-up with gravity `(0, 0, -9.81)`, body = IMU frame, right perturbations on
//! SO(3), world-frame additive on position and velocity (see `rpeod::imu`).

mod common;

use nalgebra::{SMatrix, SVector, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rpeod::dataset::{EurocSequence, ReadOptions};
use rpeod::geometry::so3;
use rpeod::imu::{
    ImuBias, ImuError, ImuNoise, ImuPropagator, NavState, Preintegration, PreintegrationParams,
};
use rpeod::types::{ImuSample, TimestampNs};

const DT_NS: i64 = 5_000_000;
const T0_NS: i64 = 1_403_715_523_912_140_000;

/// Smooth, non-trivial body rates and specific forces (a vehicle tumbling gently while
/// accelerating), as true signals without bias.
fn true_signal(t: f64) -> (Vector3<f64>, Vector3<f64>) {
    let gyro = Vector3::new(
        0.4 * (1.3 * t).sin(),
        -0.3 + 0.5 * (0.7 * t).cos(),
        0.8 * (2.1 * t + 0.3).sin(),
    );
    let accel = Vector3::new(
        1.0 + 0.5 * (3.0 * t).sin(),
        -0.4 * (2.0 * t).cos(),
        9.81 + 0.8 * (1.7 * t).sin(),
    );
    (gyro, accel)
}

/// `n` samples at 200 Hz of the true signal plus a constant bias.
fn synthetic(n: usize, bias: &ImuBias) -> Vec<ImuSample> {
    (0..n)
        .map(|k| {
            let t = k as f64 * DT_NS as f64 * 1e-9;
            let (g, a) = true_signal(t);
            ImuSample {
                t_ns: T0_NS + k as i64 * DT_NS,
                gyro: g + bias.gyro,
                accel: a + bias.accel,
            }
        })
        .collect()
}

fn some_bias() -> ImuBias {
    ImuBias::new(
        Vector3::new(0.01, -0.02, 0.015),
        Vector3::new(-0.1, 0.05, 0.2),
    )
}

fn unit(k: usize) -> Vector3<f64> {
    let mut e = Vector3::zeros();
    e[k] = 1.0;
    e
}

/// Window ends off the sample grid, so the boundary interpolation is inside every check.
fn window() -> (TimestampNs, TimestampNs) {
    (
        T0_NS + 3 * DT_NS + 1_700_000,
        T0_NS + 163 * DT_NS + 3_300_000,
    )
}

/// The angle between two rotations, precise near zero (nalgebra's goes through acos).
fn angle(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    so3::log(&(a.inverse() * b)).norm()
}

fn max_abs<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> f64 {
    m.iter().fold(0.0f64, |a, x| a.max(x.abs()))
}

#[test]
fn bias_jacobians_match_reintegration() {
    let bias = some_bias();
    let imu = synthetic(200, &bias);
    let (ti, tj) = window();
    let params = PreintegrationParams::default();
    let pre = Preintegration::new(&imu, ti, tj, bias, params).unwrap();
    let d0 = *pre.delta();
    let j = pre.bias_jacobians();
    let h = 1e-5;
    let integrate = |b: ImuBias| {
        *Preintegration::new(&imu, ti, tj, b, params)
            .unwrap()
            .delta()
    };
    for gyro in [true, false] {
        for k in 0..3 {
            let step = |s: f64| {
                let mut b = bias;
                if gyro {
                    b.gyro += unit(k) * s;
                } else {
                    b.accel += unit(k) * s;
                }
                integrate(b)
            };
            let (p, m) = (step(h), step(-h));
            let num_r = (so3::log(&(d0.rotation.inverse() * p.rotation))
                - so3::log(&(d0.rotation.inverse() * m.rotation)))
                / (2.0 * h);
            let num_v = (p.velocity - m.velocity) / (2.0 * h);
            let num_p = (p.position - m.position) / (2.0 * h);
            let (ar, av, ap): (Vector3<f64>, Vector3<f64>, Vector3<f64>) = if gyro {
                (
                    j.rot_gyro.column(k).into(),
                    j.vel_gyro.column(k).into(),
                    j.pos_gyro.column(k).into(),
                )
            } else {
                (
                    Vector3::zeros(),
                    j.vel_accel.column(k).into(),
                    j.pos_accel.column(k).into(),
                )
            };
            let tol = 1e-7;
            assert!(
                (num_r - ar).norm() < tol,
                "dR/db {gyro} {k}: {num_r} vs {ar}"
            );
            assert!(
                (num_v - av).norm() < tol,
                "dv/db {gyro} {k}: {num_v} vs {av}"
            );
            assert!(
                (num_p - ap).norm() < tol,
                "dp/db {gyro} {k}: {num_p} vs {ap}"
            );
        }
    }
    // corrected() is the first-order model: halving a bias move quarters its error.
    let gross = |scale: f64| {
        let mut moved = bias;
        moved.gyro += Vector3::new(1e-3, -2e-3, 1.5e-3) * scale;
        moved.accel += Vector3::new(-1e-2, 2e-2, 1e-2) * scale;
        let c = pre.corrected(&moved);
        let full = integrate(moved);
        let err = [
            so3::log(&(c.rotation.inverse() * full.rotation)).norm(),
            (c.velocity - full.velocity).norm(),
            (c.position - full.position).norm(),
        ];
        let change = [
            so3::log(&(d0.rotation.inverse() * full.rotation)).norm(),
            (d0.velocity - full.velocity).norm(),
            (d0.position - full.position).norm(),
        ];
        (err, change)
    };
    let (e1, c1) = gross(1.0);
    let (e2, _) = gross(0.5);
    for k in 0..3 {
        println!(
            "corrected() vs re-integration, component {k}: error {:.2e} for a change of {:.2e}",
            e1[k], c1[k]
        );
        assert!(e1[k] < 3e-3 * c1[k], "{k}: {} vs {}", e1[k], c1[k]);
        let ratio = e2[k] / e1[k];
        assert!(
            (ratio - 0.25).abs() < 0.03,
            "{k}: not second order ({ratio})"
        );
    }
}

fn state(rot: Vector3<f64>, p: Vector3<f64>, v: Vector3<f64>) -> NavState {
    NavState {
        rotation: so3::exp(&rot),
        position: p,
        velocity: v,
    }
}

#[test]
fn factor_jacobians_match_finite_differences_on_the_manifold() {
    let bias = some_bias();
    let imu = synthetic(200, &bias);
    let (ti, tj) = window();
    let pre = Preintegration::new(&imu, ti, tj, bias, PreintegrationParams::default()).unwrap();
    let si = state(
        Vector3::new(0.3, -1.1, 0.7),
        Vector3::new(1.0, 2.0, 1.5),
        Vector3::new(0.5, -0.3, 0.2),
    );
    // A state j near the prediction, off by a few percent, and a bias off the linearisation
    // point, so no term of the residual or its Jacobians vanishes.
    let mut b = bias;
    b.gyro += Vector3::new(2e-3, -1e-3, 3e-3);
    b.accel += Vector3::new(0.02, -0.03, 0.01);
    let pred = pre.predict(&si, &b);
    let sj = NavState {
        rotation: pred.rotation * so3::exp(&Vector3::new(0.02, -0.03, 0.05)),
        position: pred.position + Vector3::new(0.05, -0.02, 0.03),
        velocity: pred.velocity + Vector3::new(-0.04, 0.06, 0.01),
    };
    let (r0, jac) = pre.residual_with_jacobians(&si, &sj, &b);
    assert_eq!(r0, pre.residual(&si, &sj, &b));
    assert!(r0.norm() > 0.01);
    // The residual at the prediction is zero.
    assert!(pre.residual(&si, &pred, &b).norm() < 1e-12);

    type Perturb = dyn Fn(&mut NavState, &mut NavState, &mut ImuBias, Vector3<f64>);
    let blocks: [(&str, &SMatrix<f64, 9, 3>, Box<Perturb>); 8] = [
        (
            "rot_i",
            &jac.rot_i,
            Box::new(|i, _, _, d| i.rotation *= so3::exp(&d)),
        ),
        ("pos_i", &jac.pos_i, Box::new(|i, _, _, d| i.position += d)),
        ("vel_i", &jac.vel_i, Box::new(|i, _, _, d| i.velocity += d)),
        (
            "bias_gyro",
            &jac.bias_gyro,
            Box::new(|_, _, b, d| b.gyro += d),
        ),
        (
            "bias_accel",
            &jac.bias_accel,
            Box::new(|_, _, b, d| b.accel += d),
        ),
        (
            "rot_j",
            &jac.rot_j,
            Box::new(|_, j, _, d| j.rotation *= so3::exp(&d)),
        ),
        ("pos_j", &jac.pos_j, Box::new(|_, j, _, d| j.position += d)),
        ("vel_j", &jac.vel_j, Box::new(|_, j, _, d| j.velocity += d)),
    ];
    let h = 1e-6;
    for (name, analytic, perturb) in blocks {
        let mut num = SMatrix::<f64, 9, 3>::zeros();
        for k in 0..3 {
            let eval = |s: f64| {
                let (mut a, mut c, mut bb) = (si, sj, b);
                perturb(&mut a, &mut c, &mut bb, unit(k) * s);
                pre.residual(&a, &c, &bb)
            };
            num.set_column(k, &((eval(h) - eval(-h)) / (2.0 * h)));
        }
        let err = max_abs(&(num - analytic));
        println!("factor Jacobian {name}: max |analytic - numeric| = {err:.2e}");
        assert!(
            err < 1e-7 * max_abs(analytic).max(1.0),
            "{name}: analytic\n{analytic}\nnumeric\n{num}"
        );
    }
}

#[test]
fn covariance_matches_monte_carlo() {
    // Noise large enough that the bias random walk matters as much as the white noise over the
    // 0.5 s window (EuRoC's walk is too small to show in 0.5 s).
    let noise = ImuNoise {
        gyro_noise_density: 2e-3,
        accel_noise_density: 2e-2,
        gyro_random_walk: 5e-3,
        accel_random_walk: 5e-2,
    };
    let params = PreintegrationParams {
        noise,
        ..PreintegrationParams::default()
    };
    let bias = some_bias();
    let n = 101; // 0.5 s at 200 Hz
    let clean = synthetic(n, &bias);
    let (ti, tj) = (clean[0].t_ns, clean[n - 1].t_ns);
    let reference = Preintegration::new(&clean, ti, tj, bias, params).unwrap();
    let truth = *reference.delta();
    let p = *reference.covariance();

    let dt = DT_NS as f64 * 1e-9;
    let (sg, sa) = (
        noise.gyro_noise_density / dt.sqrt(),
        noise.accel_noise_density / dt.sqrt(),
    );
    let (wg, wa) = (
        noise.gyro_random_walk * dt.sqrt(),
        noise.accel_random_walk * dt.sqrt(),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut gauss = || -> Vector3<f64> { Vector3::from_fn(|_, _| StandardNormal.sample(&mut rng)) };
    let runs = 2000;
    let mut errors: Vec<SVector<f64, 15>> = Vec::with_capacity(runs);
    let mut noisy = clean.clone();
    for _ in 0..runs {
        let (mut bg, mut ba) = (Vector3::zeros(), Vector3::zeros());
        for (k, (s, c)) in noisy.iter_mut().zip(&clean).enumerate() {
            // Sample k reads the bias after k walk steps, so the last one's drift spans T.
            if k > 0 {
                bg += gauss() * wg;
                ba += gauss() * wa;
            }
            s.gyro = c.gyro + bg + gauss() * sg;
            s.accel = c.accel + ba + gauss() * sa;
        }
        let pre = Preintegration::new(&noisy, ti, tj, bias, params).unwrap();
        let est = pre.delta();
        let mut e = SVector::<f64, 15>::zeros();
        // x = truth - estimate, rotation on the right: dR_true = dR_est Exp(dtheta).
        e.fixed_rows_mut::<3>(0)
            .copy_from(&so3::log(&(est.rotation.inverse() * truth.rotation)));
        e.fixed_rows_mut::<3>(3)
            .copy_from(&(truth.velocity - est.velocity));
        e.fixed_rows_mut::<3>(6)
            .copy_from(&(truth.position - est.position));
        e.fixed_rows_mut::<3>(9).copy_from(&bg);
        e.fixed_rows_mut::<3>(12).copy_from(&ba);
        errors.push(e);
    }
    let mean = errors.iter().sum::<SVector<f64, 15>>() / runs as f64;
    let mut c = SMatrix::<f64, 15, 15>::zeros();
    for e in &errors {
        let d = e - mean;
        c += d * d.transpose();
    }
    c /= (runs - 1) as f64;
    let names = [
        "th_x", "th_y", "th_z", "v_x", "v_y", "v_z", "p_x", "p_y", "p_z", "bg_x", "bg_y", "bg_z",
        "ba_x", "ba_y", "ba_z",
    ];
    println!("state  sigma_propagated  sigma_monte_carlo  ratio_of_variances");
    let mut worst_diag = 0.0f64;
    for k in 0..15 {
        let ratio = c[(k, k)] / p[(k, k)];
        println!(
            "{:<6} {:>16.4e} {:>18.4e} {:>8.3}",
            names[k],
            p[(k, k)].sqrt(),
            c[(k, k)].sqrt(),
            ratio
        );
        worst_diag = worst_diag.max((ratio - 1.0).abs());
    }
    let mut worst_corr = 0.0f64;
    for r in 0..15 {
        for k in 0..15 {
            let s = (p[(r, r)] * p[(k, k)]).sqrt();
            worst_corr = worst_corr.max((c[(r, k)] - p[(r, k)]).abs() / s);
        }
    }
    println!(
        "worst variance ratio deviation {worst_diag:.3}, worst normalised covariance difference {worst_corr:.3}"
    );
    // 2000 runs: a variance estimate has a 3.2% standard error, a correlation about 2.2%.
    assert!(worst_diag < 0.12, "diagonal off by {worst_diag}");
    assert!(worst_corr < 0.1, "covariance off by {worst_corr}");
    // The mean error is zero (the noise is unbiased and the window short).
    for k in 0..15 {
        assert!(
            mean[k].abs() < 5.0 * (p[(k, k)] / runs as f64).sqrt(),
            "mean {k}"
        );
    }
}

#[test]
fn bias_updates_reintegrate_only_past_the_threshold() {
    let bias = some_bias();
    let imu = synthetic(200, &bias);
    let (ti, tj) = window();
    let params = PreintegrationParams::default();
    let mut pre = Preintegration::new(&imu, ti, tj, bias, params).unwrap();
    let mut near = bias;
    near.gyro.x += 0.5 * params.repropagate_gyro_bias;
    near.accel.z += 0.5 * params.repropagate_accel_bias;
    let before = pre.corrected(&near);
    assert!(!pre.update_bias(&near).unwrap());
    assert_eq!(pre.bias_linearisation(), &bias);
    assert_eq!(pre.corrected(&near), before);

    let mut far = bias;
    far.gyro.y += 2.0 * params.repropagate_gyro_bias;
    assert!(pre.update_bias(&far).unwrap());
    assert_eq!(pre.bias_linearisation(), &far);
    let fresh = Preintegration::new(&imu, ti, tj, far, params).unwrap();
    assert_eq!(pre.delta(), fresh.delta());
    assert_eq!(pre.bias_jacobians(), fresh.bias_jacobians());
    assert_eq!(pre.covariance(), fresh.covariance());
    let mut far_accel = far;
    far_accel.accel.x -= 2.0 * params.repropagate_accel_bias;
    assert!(pre.update_bias(&far_accel).unwrap());
    assert_eq!(pre.corrected(&far_accel), *pre.delta());
    let mut nan = bias;
    nan.gyro.z = f64::NAN;
    assert_eq!(pre.update_bias(&nan), Err(ImuError::NonFiniteBias));
    assert_eq!(pre.bias_linearisation(), &far_accel);
}

#[test]
fn bad_input_is_a_typed_error() {
    let bias = some_bias();
    let imu = synthetic(50, &bias);
    let p = PreintegrationParams::default();
    let (t0, t1) = (imu[2].t_ns + 1, imu[40].t_ns - 1);
    let mut bad = imu.clone();
    bad[10].gyro.y = f64::NAN;
    assert!(matches!(
        Preintegration::new(&bad, t0, t1, bias, p),
        Err(ImuError::NonFinite { index: 10, .. })
    ));
    let mut bad = imu.clone();
    bad[20].accel.x = f64::INFINITY;
    assert!(matches!(
        Preintegration::new(&bad, t0, t1, bias, p),
        Err(ImuError::NonFinite { index: 20, .. })
    ));
    let mut bad = imu.clone();
    bad[15].t_ns = bad[14].t_ns;
    assert!(matches!(
        Preintegration::new(&bad, t0, t1, bias, p),
        Err(ImuError::NotIncreasing { index: 15, .. })
    ));
    let mut bad = imu.clone();
    bad.swap(15, 16);
    assert!(matches!(
        Preintegration::new(&bad, t0, t1, bias, p),
        Err(ImuError::NotIncreasing { .. })
    ));
    assert!(matches!(
        Preintegration::new(&imu, t1, t0, bias, p),
        Err(ImuError::EmptyInterval { .. })
    ));
    assert!(matches!(
        Preintegration::new(&imu, t0, t0, bias, p),
        Err(ImuError::EmptyInterval { .. })
    ));
    assert!(matches!(
        Preintegration::new(&imu, imu[0].t_ns - 1, t1, bias, p),
        Err(ImuError::NotCovered { .. })
    ));
    assert!(matches!(
        Preintegration::new(&imu, t0, imu[49].t_ns + 1, bias, p),
        Err(ImuError::NotCovered { .. })
    ));
    assert!(matches!(
        Preintegration::new(&[], t0, t1, bias, p),
        Err(ImuError::NotCovered { .. })
    ));
    let mut nan_bias = bias;
    nan_bias.accel.y = f64::NAN;
    assert_eq!(
        Preintegration::new(&imu, t0, t1, nan_bias, p).err(),
        Some(ImuError::NonFiniteBias)
    );
    let mut bad_p = p;
    bad_p.noise.accel_noise_density = -1.0;
    assert!(matches!(
        Preintegration::new(&imu, t0, t1, bias, bad_p),
        Err(ImuError::InvalidParameter {
            name: "accel_noise_density",
            ..
        })
    ));
    let mut bad_p = p;
    bad_p.gravity.z = f64::NAN;
    assert!(matches!(
        Preintegration::new(&imu, t0, t1, bias, bad_p),
        Err(ImuError::InvalidParameter { .. })
    ));
    // Extreme timestamps neither overflow nor panic.
    let mut extreme = imu[..3].to_vec();
    extreme[0].t_ns = i64::MIN;
    extreme[2].t_ns = i64::MAX;
    assert!(Preintegration::new(&extreme, i64::MIN, i64::MAX, bias, p).is_ok());
    let mut prop = ImuPropagator::new(
        i64::MIN,
        NavState::from_pose(&nalgebra::Isometry3::identity(), Vector3::zeros()),
        bias,
        p.gravity,
    )
    .unwrap();
    assert!(prop.push(&extreme[0]).unwrap().is_none());
    assert!(prop.push(&extreme[2]).unwrap().is_some());
    // The whole stream may hold bad samples outside the window.
    let mut bad = imu.clone();
    bad[45].gyro.x = f64::NAN;
    assert!(Preintegration::new(&bad, t0, t1, bias, p).is_ok());
    // Exact boundaries: the window's samples start and end on the keyframe times.
    let pre = Preintegration::new(&imu, t0, t1, bias, p).unwrap();
    assert_eq!(pre.samples().first().unwrap().t_ns, t0);
    assert_eq!(pre.samples().last().unwrap().t_ns, t1);
    assert!((pre.dt_s() - (t1 - t0) as f64 * 1e-9).abs() < 1e-15);
}

#[test]
fn windows_split_off_the_sample_grid_compose() {
    let bias = some_bias();
    let imu = synthetic(200, &bias);
    let p = PreintegrationParams::default();
    let (ta, tb) = window();
    let tm = ta + 77 * DT_NS + 2_345_678;
    let whole = Preintegration::new(&imu, ta, tb, bias, p).unwrap();
    let first = Preintegration::new(&imu, ta, tm, bias, p).unwrap();
    let second = Preintegration::new(&imu, tm, tb, bias, p).unwrap();
    let si = state(
        Vector3::new(0.1, 0.2, -0.3),
        Vector3::new(1.0, -1.0, 2.0),
        Vector3::new(0.3, 0.1, -0.2),
    );
    let direct = whole.predict(&si, &bias);
    let chained = second.predict(&first.predict(&si, &bias), &bias);
    // Splitting one sample interval changes the midpoint rule by O(dt^3) there only.
    assert!((direct.position - chained.position).norm() < 1e-7);
    assert!((direct.velocity - chained.velocity).norm() < 1e-6);
    assert!(angle(&direct.rotation, &chained.rotation) < 1e-6);
    // Boundary interpolation matters: snapping the keyframe to the sample before it would
    // add up to 5 ms of motion.
    let snapped = Preintegration::new(&imu, ta - 1_700_000, tb, bias, p).unwrap();
    assert!((snapped.predict(&si, &bias).position - direct.position).norm() > 1e-4);
}

#[test]
fn propagator_tracks_preintegration_at_imu_rate() {
    let bias = some_bias();
    let imu = synthetic(200, &bias);
    let params = PreintegrationParams::default();
    let (ti, tj) = window();
    let si = state(
        Vector3::new(-0.4, 0.2, 1.3),
        Vector3::new(0.0, 1.0, 1.0),
        Vector3::new(1.0, 0.0, -0.5),
    );
    let mut prop = ImuPropagator::new(ti, si, bias, params.gravity).unwrap();
    let mut outputs = 0;
    for s in imu.iter().filter(|s| s.t_ns <= tj) {
        if let Some(out) = prop.push(s).unwrap() {
            outputs += 1;
            assert_eq!(out.t_ns, s.t_ns);
            assert!((out.angular_velocity - (s.gyro - bias.gyro)).norm() < 1e-15);
        }
    }
    assert_eq!(
        outputs,
        imu.iter().filter(|s| s.t_ns > ti && s.t_ns <= tj).count()
    );
    // Up to the last sample before t_j the propagator equals preintegration to that sample.
    let t_last = prop.t_ns();
    let pre = Preintegration::new(&imu, ti, t_last, bias, params).unwrap();
    let want = pre.predict(&si, &bias);
    let got = prop.state();
    assert!((got.position - want.position).norm() < 1e-10);
    assert!((got.velocity - want.velocity).norm() < 1e-10);
    assert!(angle(&got.rotation, &want.rotation) < 1e-9);
    // A new estimate: reset and replay the buffered samples after it.
    let t_new = imu[100].t_ns + 1_000_000;
    prop.reset(t_new, si, bias).unwrap();
    let mut last = None;
    for s in imu
        .iter()
        .filter(|s| s.t_ns > imu[99].t_ns && s.t_ns <= imu[150].t_ns)
    {
        if let Some(out) = prop.push(s).unwrap() {
            last = Some(out);
        }
    }
    let pre = Preintegration::new(&imu, t_new, imu[150].t_ns, bias, params).unwrap();
    let want = pre.predict(&si, &bias);
    assert!((last.unwrap().state.position - want.position).norm() < 1e-10);
    // Bad samples are refused without changing the state.
    let before = *prop.state();
    let mut s = imu[151];
    s.accel.x = f64::NAN;
    assert!(matches!(prop.push(&s), Err(ImuError::NonFinite { .. })));
    assert!(matches!(
        prop.push(&imu[150]),
        Err(ImuError::NotIncreasing { .. })
    ));
    assert_eq!(*prop.state(), before);
    let mut nan_bias = bias;
    nan_bias.gyro.x = f64::NAN;
    assert_eq!(
        prop.reset(t_new, si, nan_bias),
        Err(ImuError::NonFiniteBias)
    );
}

struct Errors {
    position: Vec<f64>,
    velocity: Vec<f64>,
    rotation_deg: Vec<f64>,
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(0.0, f64::max)
}

/// Preintegrates ground-truth windows of `len` ground-truth rows every `stride` rows with the
/// ground-truth biases at the window start and predicts from the ground-truth state.
fn window_errors(seq: &EurocSequence, len: usize, stride: usize) -> Errors {
    let imu = &seq.imu.as_ref().unwrap().samples;
    let gt = seq.groundtruth.as_ref().unwrap();
    let params = PreintegrationParams::from_calibration(
        &seq.imu
            .as_ref()
            .unwrap()
            .calib
            .clone()
            .unwrap_or_else(rpeod::calib::ImuCalibration::euroc_default),
    );
    let mut e = Errors {
        position: Vec::new(),
        velocity: Vec::new(),
        rotation_deg: Vec::new(),
    };
    let mut i = 0;
    while i + len < gt.len() {
        let (a, b) = (&gt[i], &gt[i + len]);
        i += stride;
        if a.t_ns < imu[0].t_ns || b.t_ns > imu[imu.len() - 1].t_ns {
            continue;
        }
        let bias = ImuBias::new(a.gyro_bias.unwrap(), a.accel_bias.unwrap());
        let pre = Preintegration::new(imu, a.t_ns, b.t_ns, bias, params).unwrap();
        let si = NavState::from_pose(&a.pose, a.velocity.unwrap());
        let pred = pre.predict(&si, &bias);
        e.position
            .push((pred.position - b.pose.translation.vector).norm());
        e.velocity
            .push((pred.velocity - b.velocity.unwrap()).norm());
        e.rotation_deg
            .push(angle(&pred.rotation, &b.pose.rotation).to_degrees());
    }
    e
}

#[test]
fn noise_free_simulator_is_reproduced_to_a_millimetre() {
    let dir = tempfile::tempdir().unwrap();
    rpeod::sim::simulate(
        dir.path(),
        &rpeod::sim::SimOptions {
            motion: rpeod::sim::MotionSource::Scenario(rpeod::sim::scenarios::Scenario::ViconFast),
            seconds: 6.0,
            noise: false,
            rate_cam_hz: 1.0,
            ..Default::default()
        },
        &|_, _| {},
    )
    .unwrap();
    let seq = EurocSequence::open(dir.path(), &ReadOptions::default()).unwrap();
    // 1 s windows (200 rows) every 0.25 s from 0.125 s: hover, ramp and full flight. No window
    // starts or ends on the ramp's ends (1 s, 4 s): the C2 blend leaves the jerk, hence the body
    // rate, discontinuous there, and the sample on the junction reads the mean of the one-sided
    // rates, which midpoint integration can only cancel inside a window (at a boundary 5 ms of
    // half the jump remain: 2.5 mm after 1 s from 4 s).
    let rows = seq.groundtruth.as_ref().unwrap().len();
    let offset = 25;
    let trimmed = EurocSequence {
        groundtruth: Some(seq.groundtruth.as_ref().unwrap()[offset..rows].to_vec()),
        ..seq
    };
    let e = window_errors(&trimmed, 200, 50);
    println!(
        "simulator vicon-fast, 1 s windows: {} windows, position max {:.3e} m, velocity max {:.3e} m/s, rotation max {:.3e} deg",
        e.position.len(),
        max(&e.position),
        max(&e.velocity),
        max(&e.rotation_deg)
    );
    assert!(e.position.len() >= 19);
    assert!(max(&e.position) < 1e-3, "position {}", max(&e.position));
    assert!(max(&e.velocity) < 2e-3, "velocity {}", max(&e.velocity));
    assert!(
        max(&e.rotation_deg) < 1e-3,
        "rotation {}",
        max(&e.rotation_deg)
    );
}

#[test]
fn real_v1_02_imu_lands_near_the_ground_truth() {
    let Some(dir) = common::shared("data/imu/V1_02_40s") else {
        return;
    };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let gt = seq.groundtruth.as_ref().unwrap();
    assert!(
        gt.iter()
            .all(|g| g.velocity.is_some() && g.gyro_bias.is_some())
    );
    // Ground truth is at 40 Hz: 4, 20 and 40 rows are 0.1, 0.5 and 1 s.
    println!("V1_02_40s real IMU, ground-truth start state and biases, g = 9.81");
    println!(
        "| window | windows | pos median [m] | pos max [m] | vel median [m/s] | vel max [m/s] | rot median [deg] | rot max [deg] |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    // (rows, stride, bound on the median position error, on the max position error,
    //  on the max velocity error, on the max rotation error)
    // Bounds: about 1.5-2x the errors of the table this test prints (`--nocapture`; the shared
    // README measured 1-6 cm on 12 one-second windows). The errors grow like T^2 as
    // ground-truth velocity and bias errors (not integration) dominate.
    for (secs, len, stride, min_windows, med_p, max_p, max_v, max_r) in [
        (0.1, 4, 4, 380, 1e-3, 3e-3, 0.04, 0.2),
        (0.5, 20, 10, 150, 0.015, 0.04, 0.15, 0.35),
        (1.0, 40, 20, 75, 0.045, 0.1, 0.25, 0.5),
    ] {
        let e = window_errors(&seq, len, stride);
        println!(
            "| {secs:.1} s | {} | {:.4} | {:.4} | {:.4} | {:.4} | {:.3} | {:.3} |",
            e.position.len(),
            median(&e.position),
            max(&e.position),
            median(&e.velocity),
            max(&e.velocity),
            median(&e.rotation_deg),
            max(&e.rotation_deg)
        );
        assert!(
            e.position.len() >= min_windows,
            "{secs} s: {}",
            e.position.len()
        );
        assert!(median(&e.position) < med_p, "{secs} s: median position");
        assert!(max(&e.position) < max_p, "{secs} s: max position");
        assert!(max(&e.velocity) < max_v, "{secs} s: max velocity");
        assert!(max(&e.rotation_deg) < max_r, "{secs} s: max rotation");
    }
}
