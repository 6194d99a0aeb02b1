//! The IMU factor between keyframes `i` and `j`: residual and analytic Jacobians.
//!
//! With `d = corrected(b)` (the first-order bias-corrected deltas), `T = t_j - t_i`, gravity `g`:
//!
//! ```text
//! r_R = Log(dR^T R_i^T R_j)
//! r_v = R_i^T (v_j - v_i - g T) - dv
//! r_p = R_i^T (p_j - p_i - v_i T - g T^2 / 2) - dp
//! ```
//!
//! stacked as `[r_R, r_v, r_p]`, the order of the first nine rows of
//! [`Preintegration::covariance`]. `b` is the bias at keyframe `i`; its random walk to `b_j` is a
//! separate factor weighted by the covariance's bias block.
//!
//! Perturbation convention of the Jacobians: `R <- R Exp(dphi)` (right, body frame) for both
//! rotations, `p <- p + dp` and `v <- v + dv` in the world frame, `b <- b + db`.

use super::preintegration::Preintegration;
use super::{ImuBias, NavState};
use crate::geometry::so3;
use nalgebra::{SMatrix, SVector, Vector3};

/// 9-vector `[r_R, r_v, r_p]`.
pub type Vector9 = SVector<f64, 9>;
/// One 9x3 Jacobian block.
pub type Matrix9x3 = SMatrix<f64, 9, 3>;

/// The residual's Jacobians, one 9x3 block per 3-dof variable.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuFactorJacobians {
    pub rot_i: Matrix9x3,
    pub pos_i: Matrix9x3,
    pub vel_i: Matrix9x3,
    pub bias_gyro: Matrix9x3,
    pub bias_accel: Matrix9x3,
    pub rot_j: Matrix9x3,
    pub pos_j: Matrix9x3,
    pub vel_j: Matrix9x3,
}

/// Free-function form of [`Preintegration::residual_with_jacobians`].
pub fn imu_residual(
    pre: &Preintegration,
    state_i: &NavState,
    state_j: &NavState,
    bias: &ImuBias,
) -> (Vector9, ImuFactorJacobians) {
    pre.residual_with_jacobians(state_i, state_j, bias)
}

/// What both the residual and its Jacobians need.
struct Parts {
    r_rot: Vector3<f64>,
    r_vel: Vector3<f64>,
    r_pos: Vector3<f64>,
    /// `R_i^T (v_j - v_i - g T)` and `R_i^T (p_j - p_i - v_i T - g T^2/2)`.
    dv_body: Vector3<f64>,
    dp_body: Vector3<f64>,
}

impl Preintegration {
    fn residual_parts(&self, si: &NavState, sj: &NavState, bias: &ImuBias) -> Parts {
        let d = self.corrected(bias);
        let t = self.dt_s();
        let g = self.params().gravity;
        let ri_inv = si.rotation.inverse();
        let dv_body = ri_inv * (sj.velocity - si.velocity - g * t);
        let dp_body = ri_inv * (sj.position - si.position - si.velocity * t - g * (0.5 * t * t));
        Parts {
            r_rot: so3::log(&(d.rotation.inverse() * ri_inv * sj.rotation)),
            r_vel: dv_body - d.velocity,
            r_pos: dp_body - d.position,
            dv_body,
            dp_body,
        }
    }

    /// The residual `[r_R, r_v, r_p]` of states `i`, `j` and the bias at `i`.
    pub fn residual(&self, state_i: &NavState, state_j: &NavState, bias: &ImuBias) -> Vector9 {
        let p = self.residual_parts(state_i, state_j, bias);
        stack(&p.r_rot, &p.r_vel, &p.r_pos)
    }

    /// The residual and its analytic Jacobians (convention in the module doc).
    pub fn residual_with_jacobians(
        &self,
        state_i: &NavState,
        state_j: &NavState,
        bias: &ImuBias,
    ) -> (Vector9, ImuFactorJacobians) {
        let p = self.residual_parts(state_i, state_j, bias);
        let t = self.dt_s();
        let j = self.bias_jacobians();
        let ri_t = state_i
            .rotation
            .to_rotation_matrix()
            .into_inner()
            .transpose();
        let rj_t = state_j
            .rotation
            .to_rotation_matrix()
            .into_inner()
            .transpose();
        let jr_inv = so3::right_jacobian_inv(&p.r_rot);
        let e_t = so3::exp(&p.r_rot)
            .to_rotation_matrix()
            .into_inner()
            .transpose();
        let dbg = bias.gyro - self.bias_linearisation().gyro;
        let jr_bias = so3::right_jacobian(&(j.rot_gyro * dbg));

        let mut jac = ImuFactorJacobians {
            rot_i: Matrix9x3::zeros(),
            pos_i: Matrix9x3::zeros(),
            vel_i: Matrix9x3::zeros(),
            bias_gyro: Matrix9x3::zeros(),
            bias_accel: Matrix9x3::zeros(),
            rot_j: Matrix9x3::zeros(),
            pos_j: Matrix9x3::zeros(),
            vel_j: Matrix9x3::zeros(),
        };
        // R_i Exp(d): R_i^T x -> Exp(-d) R_i^T x ~= R_i^T x + [R_i^T x]x d, and
        // Log(E Exp(-R_j^T R_i d)) for the rotation.
        jac.rot_i
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(-(jr_inv * rj_t * ri_t.transpose())));
        jac.rot_i
            .fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&so3::skew(&p.dv_body));
        jac.rot_i
            .fixed_view_mut::<3, 3>(6, 0)
            .copy_from(&so3::skew(&p.dp_body));
        jac.pos_i.fixed_view_mut::<3, 3>(6, 0).copy_from(&(-ri_t));
        jac.vel_i.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-ri_t));
        jac.vel_i
            .fixed_view_mut::<3, 3>(6, 0)
            .copy_from(&(-ri_t * t));
        // dR(b) = dR Exp(J db): Log(Exp(-Jr(J db) J d) E) = Log(E Exp(-E^T Jr(J db) J d)).
        jac.bias_gyro
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(-(jr_inv * e_t * jr_bias * j.rot_gyro)));
        jac.bias_gyro
            .fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(-j.vel_gyro));
        jac.bias_gyro
            .fixed_view_mut::<3, 3>(6, 0)
            .copy_from(&(-j.pos_gyro));
        jac.bias_accel
            .fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(-j.vel_accel));
        jac.bias_accel
            .fixed_view_mut::<3, 3>(6, 0)
            .copy_from(&(-j.pos_accel));
        jac.rot_j.fixed_view_mut::<3, 3>(0, 0).copy_from(&jr_inv);
        jac.pos_j.fixed_view_mut::<3, 3>(6, 0).copy_from(&ri_t);
        jac.vel_j.fixed_view_mut::<3, 3>(3, 0).copy_from(&ri_t);
        (stack(&p.r_rot, &p.r_vel, &p.r_pos), jac)
    }
}

fn stack(a: &Vector3<f64>, b: &Vector3<f64>, c: &Vector3<f64>) -> Vector9 {
    let mut r = Vector9::zeros();
    r.fixed_rows_mut::<3>(0).copy_from(a);
    r.fixed_rows_mut::<3>(3).copy_from(b);
    r.fixed_rows_mut::<3>(6).copy_from(c);
    r
}
