//! On-manifold IMU preintegration between two keyframes (Forster et al., "On-Manifold
//! Preintegration for Real-Time Visual-Inertial Odometry", T-RO 2017; discretised like
//! VINS-Mono's midpoint integrator).
//!
//! Between keyframes `i` and `j` the readings are integrated once, in the body frame of `i`, with
//! the bias held at a linearisation point `b_lin`:
//!
//! ```text
//! dR_ij = prod Exp((w_k + w_k+1)/2 - b_g) dt)                 rotation: midpoint rate, exact Exp
//! dv_ij = sum (A_k + A_k+1)/2 dt,  A_k = dR_ik (a_k - b_a)    velocity: trapezoid
//! dp_ij = sum dv_ik dt + (2 A_k + A_k+1)/6 dt^2               position: exact for linear A(t)
//! ```
//!
//! so that, with gravity `g` in the world frame and `T = t_j - t_i`,
//! `R_j = R_i dR`, `v_j = v_i + g T + R_i dv`, `p_j = p_i + v_i T + g T^2/2 + R_i dp`
//! ([`Preintegration::predict`]). The position rule integrates a linearly varying acceleration
//! exactly, which is what the noise-free simulator's 1 mm-per-second check needs.
//!
//! The error state is `x = [dtheta, dv, dp, dbg, dba]` (15), with `dR_true = dR Exp(dtheta)`
//! (right perturbation), the others additive, and `dbg`, `dba` the bias drift since `t_i`. Each
//! sample interval is linearised exactly for the discrete rules above, `x+ = F x + G w`, with the
//! white noise of the interval's mean reading (variance `sigma^2 / dt`, the discretisation of a
//! continuous density `sigma` in 1/sqrt(Hz)) and the bias random walk (variance `sigma^2 dt`).
//! The bias columns of the accumulated `F` are the bias-correction Jacobians `d(dR, dv, dp) /
//! d(b_g, b_a)`, so [`Preintegration::corrected`] is the exact first-order model of
//! re-integration.

use super::window;
use super::{ImuBias, ImuError, NavState, PreintegrationParams};
use crate::geometry::so3;
use crate::types::{ImuSample, TimestampNs};
use nalgebra::{Matrix3, SMatrix, UnitQuaternion, Vector3};

/// 15x15 covariance of `[dtheta, dv, dp, dbg, dba]`.
pub type Matrix15 = SMatrix<f64, 15, 15>;

/// The preintegrated motion in the body frame of keyframe `i`: `dR = R_i^T R_j` and the velocity
/// and position increments without gravity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreintegratedDelta {
    pub rotation: UnitQuaternion<f64>,
    pub velocity: Vector3<f64>,
    pub position: Vector3<f64>,
}

impl PreintegratedDelta {
    fn identity() -> Self {
        PreintegratedDelta {
            rotation: UnitQuaternion::identity(),
            velocity: Vector3::zeros(),
            position: Vector3::zeros(),
        }
    }
}

/// First-order sensitivities of the preintegrated motion to the bias, at the linearisation point.
/// `dR(b) ~= dR Exp(rot_gyro db_g)`, `dv(b) ~= dv + vel_gyro db_g + vel_accel db_a`, and
/// likewise for the position (the rotation does not depend on the accelerometer bias).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BiasJacobians {
    pub rot_gyro: Matrix3<f64>,
    pub vel_gyro: Matrix3<f64>,
    pub vel_accel: Matrix3<f64>,
    pub pos_gyro: Matrix3<f64>,
    pub pos_accel: Matrix3<f64>,
}

impl BiasJacobians {
    fn zero() -> Self {
        let z = Matrix3::zeros();
        BiasJacobians {
            rot_gyro: z,
            vel_gyro: z,
            vel_accel: z,
            pos_gyro: z,
            pos_accel: z,
        }
    }
}

/// The preintegrated IMU measurement between keyframes `i` and `j`, with its covariance, bias
/// Jacobians and the samples it came from (kept for re-integration).
#[derive(Debug, Clone)]
pub struct Preintegration {
    params: PreintegrationParams,
    t_i_ns: TimestampNs,
    t_j_ns: TimestampNs,
    dt_s: f64,
    bias_lin: ImuBias,
    delta: PreintegratedDelta,
    jacobians: BiasJacobians,
    covariance: Matrix15,
    samples: Vec<ImuSample>,
}

impl Preintegration {
    /// Preintegrates `imu` over `[t_i, t_j]` with the bias linearised at `bias`. `imu` may be a
    /// whole stream: it must hold a sample at or before `t_i` and one at or after `t_j`; the
    /// window's ends are interpolated to the keyframe times. Refuses an empty interval, missing
    /// coverage, non-finite readings or bias, non-increasing timestamps and invalid parameters.
    pub fn new(
        imu: &[ImuSample],
        t_i_ns: TimestampNs,
        t_j_ns: TimestampNs,
        bias: ImuBias,
        params: PreintegrationParams,
    ) -> Result<Self, ImuError> {
        Self::with_buffer(Vec::new(), imu, t_i_ns, t_j_ns, bias, params)
    }

    /// [`Preintegration::new`] keeping its samples in `samples` (cleared first), so that a
    /// caller recycling [`Preintegration::into_buffer`] allocates nothing once warmed up.
    pub fn with_buffer(
        mut samples: Vec<ImuSample>,
        imu: &[ImuSample],
        t_i_ns: TimestampNs,
        t_j_ns: TimestampNs,
        bias: ImuBias,
        params: PreintegrationParams,
    ) -> Result<Self, ImuError> {
        params.validate()?;
        if !bias.is_finite() {
            return Err(ImuError::NonFiniteBias);
        }
        samples.clear();
        window::select(imu, t_i_ns, t_j_ns, &mut samples)?;
        let mut pre = Preintegration {
            params,
            t_i_ns,
            t_j_ns,
            dt_s: window::span_s(t_i_ns, t_j_ns),
            bias_lin: bias,
            delta: PreintegratedDelta::identity(),
            jacobians: BiasJacobians::zero(),
            covariance: Matrix15::zeros(),
            samples,
        };
        pre.integrate();
        Ok(pre)
    }

    /// The sample buffer, for reuse by [`Preintegration::with_buffer`].
    pub fn into_buffer(self) -> Vec<ImuSample> {
        self.samples
    }

    pub fn t_i_ns(&self) -> TimestampNs {
        self.t_i_ns
    }

    pub fn t_j_ns(&self) -> TimestampNs {
        self.t_j_ns
    }

    /// `t_j - t_i` in seconds.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    pub fn params(&self) -> &PreintegrationParams {
        &self.params
    }

    /// The bias the deltas were integrated with.
    pub fn bias_linearisation(&self) -> &ImuBias {
        &self.bias_lin
    }

    /// The preintegrated motion at the linearisation bias.
    pub fn delta(&self) -> &PreintegratedDelta {
        &self.delta
    }

    pub fn bias_jacobians(&self) -> &BiasJacobians {
        &self.jacobians
    }

    /// Covariance of `[dtheta, dv, dp, dbg, dba]` (rad, m/s, m, rad/s, m/s^2): the top-left 9x9
    /// block weights [`Preintegration::residual`], the bottom-right 6x6 block (`sigma_w^2 T`) the
    /// bias random-walk factor `b_j - b_i`; the off-diagonal blocks are what the in-interval bias
    /// drift couples between them.
    pub fn covariance(&self) -> &Matrix15 {
        &self.covariance
    }

    /// The window's samples, first and last at exactly `t_i` and `t_j`.
    pub fn samples(&self) -> &[ImuSample] {
        &self.samples
    }

    /// The deltas for another bias estimate, by the first-order bias Jacobians (no
    /// re-integration; see [`Preintegration::update_bias`] for large moves).
    pub fn corrected(&self, bias: &ImuBias) -> PreintegratedDelta {
        let dbg = bias.gyro - self.bias_lin.gyro;
        let dba = bias.accel - self.bias_lin.accel;
        let j = &self.jacobians;
        PreintegratedDelta {
            rotation: self.delta.rotation * so3::exp(&(j.rot_gyro * dbg)),
            velocity: self.delta.velocity + j.vel_gyro * dbg + j.vel_accel * dba,
            position: self.delta.position + j.pos_gyro * dbg + j.pos_accel * dba,
        }
    }

    /// Moves the linearisation point to `bias` and re-integrates the stored samples when the
    /// estimate is farther than the thresholds in [`PreintegrationParams`]; returns whether it
    /// re-integrated. Nearer estimates keep the old point, and [`Preintegration::corrected`]
    /// covers them.
    pub fn update_bias(&mut self, bias: &ImuBias) -> Result<bool, ImuError> {
        if !bias.is_finite() {
            return Err(ImuError::NonFiniteBias);
        }
        let far = (bias.gyro - self.bias_lin.gyro).norm() > self.params.repropagate_gyro_bias
            || (bias.accel - self.bias_lin.accel).norm() > self.params.repropagate_accel_bias;
        if far {
            self.repropagate(bias)?;
        }
        Ok(far)
    }

    /// Re-integrates the stored samples with the linearisation point at `bias`.
    pub fn repropagate(&mut self, bias: &ImuBias) -> Result<(), ImuError> {
        if !bias.is_finite() {
            return Err(ImuError::NonFiniteBias);
        }
        self.bias_lin = *bias;
        self.integrate();
        Ok(())
    }

    /// The state at `t_j` from the state at `t_i` and the bias estimate (first-order corrected).
    pub fn predict(&self, state_i: &NavState, bias: &ImuBias) -> NavState {
        let d = self.corrected(bias);
        let t = self.dt_s;
        let g = self.params.gravity;
        NavState {
            rotation: state_i.rotation * d.rotation,
            velocity: state_i.velocity + g * t + state_i.rotation * d.velocity,
            position: state_i.position
                + state_i.velocity * t
                + g * (0.5 * t * t)
                + state_i.rotation * d.position,
        }
    }

    /// Integrates `self.samples` from scratch at `self.bias_lin`.
    fn integrate(&mut self) {
        self.delta = PreintegratedDelta::identity();
        self.jacobians = BiasJacobians::zero();
        self.covariance = Matrix15::zeros();
        let q = noise_diagonal(&self.params);
        for k in 1..self.samples.len() {
            let (a, b) = (self.samples[k - 1], self.samples[k]);
            self.step(&a, &b, &q);
        }
    }

    /// One sample interval: nominal deltas, bias Jacobians and covariance. No allocation.
    fn step(&mut self, a: &ImuSample, b: &ImuSample, q: &[f64; 4]) {
        let dt = window::span_s(a.t_ns, b.t_ns);
        let (c0, c1) = (dt * dt / 3.0, dt * dt / 6.0);
        let bias = &self.bias_lin;
        let w = (a.gyro + b.gyro) * 0.5 - bias.gyro;
        let f0 = a.accel - bias.accel;
        let f1 = b.accel - bias.accel;
        let phi = w * dt;
        let dr_k = so3::exp(&phi);
        let r0 = self.delta.rotation.to_rotation_matrix().into_inner();
        let r1q = UnitQuaternion::new_normalize((self.delta.rotation * dr_k).into_inner());
        let r1 = r1q.to_rotation_matrix().into_inner();
        let acc0 = r0 * f0;
        let acc1 = r1 * f1;

        // Linearisation (see the module doc): dtheta+ = dR_k^T dtheta - M dbg + M n_g;
        // dA0 = a0 dtheta - R0 dba + R0 n_a; dA1 = a1 dtheta+ - R1 dba + R1 n_a.
        let drk_t = dr_k.to_rotation_matrix().into_inner().transpose();
        let m = so3::right_jacobian(&phi) * dt;
        let a0 = -(r0 * so3::skew(&f0));
        let a1 = -(r1 * so3::skew(&f1));
        let a1_drk = a1 * drk_t;
        let a1_m = a1 * m;
        let r01 = r0 + r1;
        let f_vt = (a0 + a1_drk) * (0.5 * dt);
        let f_vbg = a1_m * (-0.5 * dt);
        let f_vba = r01 * (-0.5 * dt);
        let f_pt = a0 * c0 + a1_drk * c1;
        let f_pbg = a1_m * (-c1);
        let f_pba = -(r0 * c0 + r1 * c1);

        // Bias Jacobians: the bias columns of the accumulated transition (old values on the right).
        let j = self.jacobians;
        self.jacobians = BiasJacobians {
            pos_gyro: j.pos_gyro + j.vel_gyro * dt + f_pt * j.rot_gyro + f_pbg,
            pos_accel: j.pos_accel + j.vel_accel * dt + f_pba,
            vel_gyro: j.vel_gyro + f_vt * j.rot_gyro + f_vbg,
            vel_accel: j.vel_accel + f_vba,
            rot_gyro: drk_t * j.rot_gyro - m,
        };

        // Covariance: P+ = F P F^T + G Q G^T.
        let i3 = Matrix3::identity();
        let mut f = Matrix15::identity();
        f.fixed_view_mut::<3, 3>(0, 0).copy_from(&drk_t);
        f.fixed_view_mut::<3, 3>(0, 9).copy_from(&(-m));
        f.fixed_view_mut::<3, 3>(3, 0).copy_from(&f_vt);
        f.fixed_view_mut::<3, 3>(3, 9).copy_from(&f_vbg);
        f.fixed_view_mut::<3, 3>(3, 12).copy_from(&f_vba);
        f.fixed_view_mut::<3, 3>(6, 0).copy_from(&f_pt);
        f.fixed_view_mut::<3, 3>(6, 3).copy_from(&(i3 * dt));
        f.fixed_view_mut::<3, 3>(6, 9).copy_from(&f_pbg);
        f.fixed_view_mut::<3, 3>(6, 12).copy_from(&f_pba);
        let mut g = SMatrix::<f64, 15, 12>::zeros();
        g.fixed_view_mut::<3, 3>(0, 0).copy_from(&m);
        g.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(a1_m * (0.5 * dt)));
        g.fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(r01 * (0.5 * dt)));
        g.fixed_view_mut::<3, 3>(6, 0).copy_from(&(a1_m * c1));
        g.fixed_view_mut::<3, 3>(6, 3)
            .copy_from(&(r0 * c0 + r1 * c1));
        g.fixed_view_mut::<3, 3>(9, 6).copy_from(&i3);
        g.fixed_view_mut::<3, 3>(12, 9).copy_from(&i3);
        let mut gq = g;
        for (block, var) in [q[0] / dt, q[1] / dt, q[2] * dt, q[3] * dt]
            .into_iter()
            .enumerate()
        {
            for c in 3 * block..3 * block + 3 {
                gq.column_mut(c).scale_mut(var);
            }
        }
        self.covariance = f * self.covariance * f.transpose() + gq * g.transpose();
        // Keep it exactly symmetric: round-off would otherwise break Cholesky downstream.
        self.covariance = (self.covariance + self.covariance.transpose()) * 0.5;

        // Nominal deltas (position first: it uses the old velocity).
        self.delta.position += self.delta.velocity * dt + acc0 * c0 + acc1 * c1;
        self.delta.velocity += (acc0 + acc1) * (0.5 * dt);
        self.delta.rotation = r1q;
    }
}

/// The continuous densities squared: gyro noise, accel noise, gyro walk, accel walk.
fn noise_diagonal(p: &PreintegrationParams) -> [f64; 4] {
    let n = &p.noise;
    [
        n.gyro_noise_density.powi(2),
        n.accel_noise_density.powi(2),
        n.gyro_random_walk.powi(2),
        n.accel_random_walk.powi(2),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A level vehicle at rest reads `-g` rotated into the body: `(0, 0, 9.81)` plus the bias.
    #[test]
    fn a_vehicle_at_rest_stays_at_rest() {
        let bias = ImuBias::new(
            Vector3::new(1e-3, -2e-3, 3e-3),
            Vector3::new(0.1, -0.2, 0.05),
        );
        let imu: Vec<_> = (0..101)
            .map(|k| ImuSample {
                t_ns: k * 10_000_000,
                gyro: bias.gyro,
                accel: Vector3::new(0.0, 0.0, crate::types::GRAVITY) + bias.accel,
            })
            .collect();
        let params = PreintegrationParams::default();
        let pre = Preintegration::new(&imu, 5_000_000, 995_000_000, bias, params).unwrap();
        let still = NavState {
            rotation: UnitQuaternion::identity(),
            position: Vector3::new(1.0, 2.0, 3.0),
            velocity: Vector3::zeros(),
        };
        let next = pre.predict(&still, &bias);
        assert!((next.position - still.position).norm() < 1e-12);
        assert!(next.velocity.norm() < 1e-12);
        assert!(so3::log(&next.rotation).norm() < 1e-15);
        // The covariance is symmetric, positive definite, and grows like the densities say:
        // the rotation variance is sigma_g^2 T plus the bias walk's sigma_bg^2 T^3 / 3, the
        // bias variances sigma_b^2 T.
        let p = pre.covariance();
        assert_eq!(*p, p.transpose());
        assert!(p.cholesky().is_some());
        let t = pre.dt_s();
        let n = &params.noise;
        let want = n.gyro_noise_density.powi(2) * t + n.gyro_random_walk.powi(2) * t.powi(3) / 3.0;
        assert!(
            (p[(0, 0)] / want - 1.0).abs() < 1e-3,
            "{} vs {want}",
            p[(0, 0)]
        );
        assert!((p[(9, 9)] / (n.gyro_random_walk.powi(2) * t) - 1.0).abs() < 1e-9);
        assert!((p[(12, 12)] / (n.accel_random_walk.powi(2) * t) - 1.0).abs() < 1e-9);
    }
}
