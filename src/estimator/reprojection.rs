//! The visual factor: a landmark in inverse depth, anchored in the cam0 frame of its first
//! observation, seen by camera `k` of frame `j`.
//!
//! ```text
//! P_ca = f_a / rho                      (f_a = (x_a, y_a, 1): the anchor's normalised bearing)
//! P_w  = R_a (R_bc0 P_ca + t_bc0) + p_a
//! P_ck = R_bck^T (R_j^T (P_w - p_j) - t_bck)
//! r    = s * (P_ck.xy / P_ck.z - (x, y))
//! ```
//!
//! The residual lives on the normalised image plane, scaled by `s = focal / sigma_px` so that a
//! unit residual is one standard deviation of the pixel noise: the front end hands undistorted
//! normalised coordinates, so the estimator never touches the distortion model.
//!
//! Perturbations as everywhere in the estimator: `R <- R Exp(dtheta)` (body frame, right),
//! `p <- p + dp` (world), `rho <- rho + drho`. The pose blocks are 2x6 `[dtheta, dp]`.
//! When the observing frame is the anchor (`j == a`, a stereo observation by cam1), the poses
//! cancel and only `rho` moves the residual.

use nalgebra::{Isometry3, Matrix2x3, SMatrix, UnitQuaternion, Vector2, Vector3};

use crate::geometry::so3::skew;

pub type Matrix2x6 = SMatrix<f64, 2, 6>;

/// The residual and its Jacobians.
#[derive(Debug, Clone, Copy)]
pub struct ReprojectionLinearisation {
    pub residual: Vector2<f64>,
    /// w.r.t. the anchor frame's `[dtheta, dp]` (zero when the anchor observes itself).
    pub d_anchor: Matrix2x6,
    /// w.r.t. the observing frame's `[dtheta, dp]`.
    pub d_target: Matrix2x6,
    /// w.r.t. the inverse depth.
    pub d_rho: Vector2<f64>,
    /// Depth of the point in the observing camera, m (the residual is meaningless if <= 0).
    pub depth: f64,
}

/// The body poses, as rotation + position (the window's representation).
#[derive(Debug, Clone, Copy)]
pub struct BodyPose<'a> {
    pub rotation: &'a UnitQuaternion<f64>,
    pub position: &'a Vector3<f64>,
}

/// Where a landmark's point is in the observing camera, or `None` when the geometry is
/// degenerate (behind the anchor, non-finite).
pub fn point_in_camera(
    bearing: &Vector3<f64>,
    rho: f64,
    anchor: BodyPose<'_>,
    target: Option<BodyPose<'_>>,
    t_b_c0: &Isometry3<f64>,
    t_b_ck: &Isometry3<f64>,
) -> Vector3<f64> {
    let p_ba = t_b_c0 * nalgebra::Point3::from(bearing / rho);
    let p_bj = match target {
        Some(t) => {
            let p_w = anchor.rotation * p_ba.coords + anchor.position;
            t.rotation.inverse() * (p_w - t.position)
        }
        None => p_ba.coords,
    };
    t_b_ck
        .inverse_transform_point(&nalgebra::Point3::from(p_bj))
        .coords
}

/// Linearises one observation `(x, y)` (normalised, camera `k`). `target = None` means the
/// observing frame is the anchor. `scale` is `focal / sigma_px`.
#[allow(clippy::too_many_arguments)]
pub fn linearise(
    obs: &Vector2<f64>,
    bearing: &Vector3<f64>,
    rho: f64,
    anchor: BodyPose<'_>,
    target: Option<BodyPose<'_>>,
    t_b_c0: &Isometry3<f64>,
    t_b_ck: &Isometry3<f64>,
    scale: f64,
) -> ReprojectionLinearisation {
    let r_bc0 = t_b_c0.rotation.to_rotation_matrix().into_inner();
    let r_bck = t_b_ck.rotation.to_rotation_matrix().into_inner();
    let p_ba = r_bc0 * (bearing / rho) + t_b_c0.translation.vector;
    // d P_ba / d rho
    let dpba_drho = r_bc0 * (-bearing / (rho * rho));
    let (p_bj, d_anchor_b, d_target_b, dpbj_drho) = match target {
        Some(t) => {
            let ra = anchor.rotation.to_rotation_matrix().into_inner();
            let rj_t = t.rotation.to_rotation_matrix().into_inner().transpose();
            let p_w = ra * p_ba + anchor.position;
            let p_bj = rj_t * (p_w - t.position);
            // d P_bj / d[theta_a, p_a] = R_j^T [-R_a [P_ba]x, I]
            let mut da = SMatrix::<f64, 3, 6>::zeros();
            da.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&(-rj_t * ra * skew(&p_ba)));
            da.fixed_view_mut::<3, 3>(0, 3).copy_from(&rj_t);
            // d P_bj / d[theta_j, p_j] = [[P_bj]x, -R_j^T]
            let mut dj = SMatrix::<f64, 3, 6>::zeros();
            dj.fixed_view_mut::<3, 3>(0, 0).copy_from(&skew(&p_bj));
            dj.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-rj_t));
            (p_bj, da, dj, rj_t * ra * dpba_drho)
        }
        None => (
            p_ba,
            SMatrix::<f64, 3, 6>::zeros(),
            SMatrix::<f64, 3, 6>::zeros(),
            dpba_drho,
        ),
    };
    let r_ckb = r_bck.transpose();
    let p_c = r_ckb * (p_bj - t_b_ck.translation.vector);
    let z = p_c.z;
    let iz = 1.0 / z;
    let residual = scale * Vector2::new(p_c.x * iz - obs.x, p_c.y * iz - obs.y);
    let d_proj =
        scale * Matrix2x3::new(iz, 0.0, -p_c.x * iz * iz, 0.0, iz, -p_c.y * iz * iz) * r_ckb;
    ReprojectionLinearisation {
        residual,
        d_anchor: d_proj * d_anchor_b,
        d_target: d_proj * d_target_b,
        d_rho: d_proj * dpbj_drho,
        depth: z,
    }
}

/// The observation-independent part of a landmark's linearisation, computed once per landmark
/// per iteration: the window's hot loop then costs a handful of 2x3 products per observation.
#[derive(Debug, Clone, Copy)]
pub struct AnchoredPoint {
    /// The point in the anchor body frame and in the world.
    p_ba: Vector3<f64>,
    p_w: Vector3<f64>,
    dpba_drho: Vector3<f64>,
    dpw_drho: Vector3<f64>,
    /// `R_a [P_ba]x` (minus the world point's derivative by the anchor rotation).
    ra_skew: nalgebra::Matrix3<f64>,
}

/// A camera of the rig as the hot loop wants it: `R_ck_b` and `t_b_ck`.
#[derive(Debug, Clone, Copy)]
pub struct CameraExtrinsics {
    pub r_c_b: nalgebra::Matrix3<f64>,
    pub t_b_c: Vector3<f64>,
}

impl CameraExtrinsics {
    pub fn new(t_b_c: &Isometry3<f64>) -> Self {
        CameraExtrinsics {
            r_c_b: t_b_c.rotation.to_rotation_matrix().into_inner().transpose(),
            t_b_c: t_b_c.translation.vector,
        }
    }
}

impl AnchoredPoint {
    /// The point in the world frame.
    pub fn world(&self) -> Vector3<f64> {
        self.p_w
    }

    /// `r_wa` is the anchor's `R_w_b` as a matrix, `cam0` the anchor camera.
    pub fn new(
        bearing: &Vector3<f64>,
        rho: f64,
        r_wa: &nalgebra::Matrix3<f64>,
        p_a: &Vector3<f64>,
        cam0: &CameraExtrinsics,
    ) -> Self {
        let r_bc0 = cam0.r_c_b.transpose();
        let p_ba = r_bc0 * (bearing / rho) + cam0.t_b_c;
        let dpba_drho = r_bc0 * (-bearing / (rho * rho));
        AnchoredPoint {
            p_ba,
            p_w: r_wa * p_ba + p_a,
            dpba_drho,
            dpw_drho: r_wa * dpba_drho,
            ra_skew: r_wa * skew(&p_ba),
        }
    }

    /// The residual alone (`None` when the point is not in front of the camera or the result
    /// is not finite), exactly as [`AnchoredPoint::observe`] computes it.
    #[inline]
    pub fn residual(
        &self,
        obs: &Vector2<f64>,
        target: Option<(&nalgebra::Matrix3<f64>, &Vector3<f64>)>,
        cam: &CameraExtrinsics,
        scale: f64,
    ) -> Option<Vector2<f64>> {
        let p_bj = match target {
            Some((rjt, pj)) => rjt * (self.p_w - pj),
            None => self.p_ba,
        };
        let p_c = cam.r_c_b * (p_bj - cam.t_b_c);
        let iz = 1.0 / p_c.z;
        let (x, y) = (p_c.x * iz, p_c.y * iz);
        let residual = scale * Vector2::new(x - obs.x, y - obs.y);
        (p_c.z > 1e-3 && residual.iter().all(|v| v.is_finite())).then_some(residual)
    }

    /// `R_a [P_ba]x`: the anchor's Jacobian is `M [-R_a [P_ba]x, I]` with `M` its position
    /// part, the same matrix for every observation of the landmark.
    pub fn ra_skew(&self) -> &nalgebra::Matrix3<f64> {
        &self.ra_skew
    }

    /// [`linearise`] for one observation: `target = Some((R_j^T, p_j))`, or `None` for the
    /// anchor frame itself.
    #[inline]
    pub fn observe(
        &self,
        obs: &Vector2<f64>,
        target: Option<(&nalgebra::Matrix3<f64>, &Vector3<f64>)>,
        cam: &CameraExtrinsics,
        scale: f64,
    ) -> ReprojectionLinearisation {
        let (p_bj, dpbj_drho) = match target {
            Some((rjt, pj)) => (rjt * (self.p_w - pj), rjt * self.dpw_drho),
            None => (self.p_ba, self.dpba_drho),
        };
        let p_c = cam.r_c_b * (p_bj - cam.t_b_c);
        let iz = 1.0 / p_c.z;
        let (x, y) = (p_c.x * iz, p_c.y * iz);
        let residual = scale * Vector2::new(x - obs.x, y - obs.y);
        let d_proj = Matrix2x3::new(iz, 0.0, -x * iz, 0.0, iz, -y * iz) * scale;
        let dc = d_proj * cam.r_c_b;
        let mut d_anchor = Matrix2x6::zeros();
        let mut d_target = Matrix2x6::zeros();
        if let Some((rjt, _)) = target {
            let m = dc * rjt;
            d_target
                .fixed_view_mut::<2, 3>(0, 0)
                .copy_from(&(dc * skew(&p_bj)));
            d_target.fixed_view_mut::<2, 3>(0, 3).copy_from(&(-m));
            d_anchor
                .fixed_view_mut::<2, 3>(0, 0)
                .copy_from(&(-m * self.ra_skew));
            d_anchor.fixed_view_mut::<2, 3>(0, 3).copy_from(&m);
        }
        ReprojectionLinearisation {
            residual,
            d_anchor,
            d_target,
            d_rho: dc * dpbj_drho,
            depth: p_c.z,
        }
    }
}

/// The online calibration's columns of one residual (see `estimator::online_calib`).
#[derive(Debug, Clone, Copy)]
pub struct CalibLinearisation {
    /// The factor at the shifted observation and bearing, Jacobians as [`linearise`].
    pub base: ReprojectionLinearisation,
    /// w.r.t. the time offset `td`, s.
    pub d_td: Vector2<f64>,
    /// w.r.t. cam0's extrinsics `[dtheta, dt]` (`R_b_c0 Exp(dtheta)`, `t_b_c0 + dt`; camera `k`
    /// rigidly attached to cam0). Zero when the anchor observes itself: the point's path from
    /// cam0 to camera `k` of the same frame never leaves the rig.
    pub d_extrinsic: Matrix2x6,
}

/// Where an observation was at its frame's time, given the time offset: `xy - dtd * v` (`v` the
/// image velocity on the normalised plane, 1/s; `dtd = td - td_k`, the offset not yet in the
/// frame's time `stamp + td_k`, with `t_imu = t_cam + td`).
pub fn shift_to_stamp(xy: &Vector2<f64>, velocity: &Vector2<f64>, dtd: f64) -> Vector2<f64> {
    xy - velocity * dtd
}

/// The reference form of the calibrated factor: [`linearise`] at the observation `obs` (velocity
/// `obs_vel`) and the anchor's bearing `anchor_xy` (velocity `anchor_vel`) moved by `td` less
/// their frames' shifts `td_frames = (observing, anchor)`, camera `k` at
/// `T_b_ck = T_b_c0 T_c0_ck`, with the `td` and extrinsic columns.
#[allow(clippy::too_many_arguments)]
pub fn linearise_calibrated(
    obs: &Vector2<f64>,
    obs_vel: &Vector2<f64>,
    anchor_xy: &Vector2<f64>,
    anchor_vel: &Vector2<f64>,
    td: f64,
    td_frames: (f64, f64),
    rho: f64,
    anchor: BodyPose<'_>,
    target: Option<BodyPose<'_>>,
    t_b_c0: &Isometry3<f64>,
    t_c0_ck: &Isometry3<f64>,
    scale: f64,
) -> CalibLinearisation {
    let xy = shift_to_stamp(obs, obs_vel, td - td_frames.0);
    let a = shift_to_stamp(anchor_xy, anchor_vel, td - td_frames.1);
    let bearing = Vector3::new(a.x, a.y, 1.0);
    let t_b_ck = t_b_c0 * t_c0_ck;
    let base = linearise(&xy, &bearing, rho, anchor, target, t_b_c0, &t_b_ck, scale);
    let r_bc0 = t_b_c0.rotation.to_rotation_matrix().into_inner();
    let r_ckc0 = t_c0_ck
        .rotation
        .to_rotation_matrix()
        .into_inner()
        .transpose();
    let p_ca = bearing / rho;
    // P_bj = M P_ba + c with M = R_j^T R_a (identity in the anchor frame).
    let m = match target {
        Some(t) => {
            t.rotation.to_rotation_matrix().into_inner().transpose()
                * anchor.rotation.to_rotation_matrix().into_inner()
        }
        None => nalgebra::Matrix3::identity(),
    };
    let p_bj = point_in_camera(
        &bearing,
        rho,
        anchor,
        target,
        t_b_c0,
        &Isometry3::identity(),
    );
    // Q: the point in cam0 of the observing frame; P_ck = T_ck_c0 Q.
    let q = r_bc0.transpose() * (p_bj - t_b_c0.translation.vector);
    let p_c = t_c0_ck
        .inverse_transform_point(&nalgebra::Point3::from(q))
        .coords;
    let iz = 1.0 / p_c.z;
    let d_proj =
        scale * Matrix2x3::new(iz, 0.0, -p_c.x * iz * iz, 0.0, iz, -p_c.y * iz * iz) * r_ckc0;
    let mrot = r_bc0.transpose() * m * r_bc0;
    let dq_dtd = mrot * Vector3::new(-anchor_vel.x / rho, -anchor_vel.y / rho, 0.0);
    let d_td = d_proj * dq_dtd + obs_vel * scale;
    let mut dq = SMatrix::<f64, 3, 6>::zeros();
    dq.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(skew(&q) - mrot * skew(&p_ca)));
    dq.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(r_bc0.transpose() * (m - nalgebra::Matrix3::identity())));
    CalibLinearisation {
        base,
        d_td,
        d_extrinsic: d_proj * dq,
    }
}

/// The online calibration's part of a landmark's precomputation ([`AnchoredPoint`] built at the
/// shifted bearing), for [`AnchoredCalib::observe`].
#[derive(Debug, Clone, Copy)]
pub struct AnchoredCalib {
    /// `d P_ba / d td` and `d P_w / d td` (the anchor bearing's shift).
    dpba_dtd: Vector3<f64>,
    dpw_dtd: Vector3<f64>,
    /// `d P_w / d dtheta = -R_a R_b_c0 [P_ca]x` and `d P_w / d dt = R_a`.
    dpw_dth: nalgebra::Matrix3<f64>,
    r_wa: nalgebra::Matrix3<f64>,
}

impl AnchoredCalib {
    /// `bearing` is the shifted anchor bearing the [`AnchoredPoint`] was built with, `velocity`
    /// its image velocity.
    pub fn new(
        bearing: &Vector3<f64>,
        velocity: &Vector2<f64>,
        rho: f64,
        r_wa: &nalgebra::Matrix3<f64>,
        cam0: &CameraExtrinsics,
    ) -> Self {
        let r_bc0 = cam0.r_c_b.transpose();
        let dpba_dtd = r_bc0 * Vector3::new(-velocity.x / rho, -velocity.y / rho, 0.0);
        AnchoredCalib {
            dpba_dtd,
            dpw_dtd: r_wa * dpba_dtd,
            dpw_dth: -(r_wa * r_bc0 * skew(&(bearing / rho))),
            r_wa: *r_wa,
        }
    }

    /// The `td` column and (with `extrinsics`, else zeros) the extrinsic columns of
    /// [`AnchoredPoint::observe`]'s residual (`obs_vel`: the observation's image velocity;
    /// `r_ck_c0`: the rotation from cam0 to camera `k`).
    #[allow(clippy::too_many_arguments)]
    pub fn observe(
        &self,
        point: &AnchoredPoint,
        obs_vel: &Vector2<f64>,
        target: Option<(&nalgebra::Matrix3<f64>, &Vector3<f64>)>,
        cam: &CameraExtrinsics,
        cam0: &CameraExtrinsics,
        r_ck_c0: &nalgebra::Matrix3<f64>,
        extrinsics: bool,
        scale: f64,
    ) -> (Vector2<f64>, Matrix2x6) {
        let (p_bj, dpbj_dtd) = match target {
            Some((rjt, pj)) => (rjt * (point.p_w - pj), rjt * self.dpw_dtd),
            None => (point.p_ba, self.dpba_dtd),
        };
        let p_c = cam.r_c_b * (p_bj - cam.t_b_c);
        let iz = 1.0 / p_c.z;
        let (x, y) = (p_c.x * iz, p_c.y * iz);
        let d_proj = Matrix2x3::new(iz, 0.0, -x * iz, 0.0, iz, -y * iz) * scale;
        let dc = d_proj * cam.r_c_b;
        let d_td = dc * dpbj_dtd + obs_vel * scale;
        let mut d_ext = Matrix2x6::zeros();
        if let Some((rjt, _)) = target.filter(|_| extrinsics) {
            let q = cam0.r_c_b * (p_bj - cam0.t_b_c);
            d_ext
                .fixed_view_mut::<2, 3>(0, 0)
                .copy_from(&(d_proj * r_ck_c0 * skew(&q) + dc * rjt * self.dpw_dth));
            d_ext
                .fixed_view_mut::<2, 3>(0, 3)
                .copy_from(&(dc * (rjt * self.r_wa - nalgebra::Matrix3::identity())));
        }
        (d_td, d_ext)
    }
}

/// The robust loss of the reprojection factors (`[estimator] robust_loss`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RobustLoss {
    /// Cauchy with stereo, Huber with `--mono` (see [`super::EstimatorParams::loss`]).
    Auto,
    /// Quadratic inside `huber_delta`, linear outside: every observation keeps some pull.
    Huber,
    /// `c^2 ln(1 + s / c^2)` with `c = cauchy_scale`: the pull of a residual falls off beyond
    /// `c`, so a track that has slid a few pixels off its landmark stops bending the poses
    /// long before the outlier gate drops it.
    Cauchy,
}

impl RobustLoss {
    /// The loss of a squared whitened norm, scaled so that it equals `squared` near zero.
    pub fn cost(self, squared: f64, scale: f64) -> f64 {
        match self {
            RobustLoss::Huber | RobustLoss::Auto => huber_cost(squared, scale),
            RobustLoss::Cauchy => {
                let c2 = scale * scale;
                c2 * (squared / c2).ln_1p()
            }
        }
    }

    /// The iteratively-reweighted least-squares weight of a squared norm: the derivative of
    /// [`RobustLoss::cost`] by `squared`.
    pub fn weight(self, squared: f64, scale: f64) -> f64 {
        match self {
            RobustLoss::Huber | RobustLoss::Auto => huber_weight(squared.sqrt(), scale),
            RobustLoss::Cauchy => 1.0 / (1.0 + squared / (scale * scale)),
        }
    }
}

/// Huber weight for a whitened residual of norm `norm` (`delta` in the same units): the
/// weight that turns least squares into Huber's loss by iterative reweighting.
pub fn huber_weight(norm: f64, delta: f64) -> f64 {
    if norm <= delta { 1.0 } else { delta / norm }
}

/// Huber's loss of a squared norm (`2 rho(s)`, so that it equals `s` inside `delta`).
pub fn huber_cost(squared: f64, delta: f64) -> f64 {
    if squared <= delta * delta {
        squared
    } else {
        2.0 * delta * squared.sqrt() - delta * delta
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::so3;
    use nalgebra::{Translation3, Vector6};

    fn extrinsics() -> (Isometry3<f64>, Isometry3<f64>) {
        let c0 = Isometry3::from_parts(
            Translation3::new(0.02, -0.06, 0.01),
            UnitQuaternion::from_euler_angles(-1.55, 0.02, -1.58),
        );
        let c1 = Isometry3::from_parts(
            Translation3::new(0.01, 0.05, 0.0),
            UnitQuaternion::from_euler_angles(-1.56, 0.01, -1.57),
        );
        (c0, c1)
    }

    /// Anchor rotation and position, observing rotation and position, the anchor bearing.
    type Poses = (
        UnitQuaternion<f64>,
        Vector3<f64>,
        UnitQuaternion<f64>,
        Vector3<f64>,
        Vector3<f64>,
    );

    fn poses() -> Poses {
        (
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.7),
            Vector3::new(1.0, 2.0, 1.5),
            UnitQuaternion::from_euler_angles(0.05, -0.1, 0.9),
            Vector3::new(1.3, 2.2, 1.4),
            Vector3::new(0.1, -0.05, 1.0),
        )
    }

    fn perturb(
        q: &UnitQuaternion<f64>,
        p: &Vector3<f64>,
        d: &Vector6<f64>,
    ) -> (UnitQuaternion<f64>, Vector3<f64>) {
        (
            q * so3::exp(&Vector3::new(d[0], d[1], d[2])),
            p + Vector3::new(d[3], d[4], d[5]),
        )
    }

    #[test]
    fn jacobians_match_central_differences() {
        let (c0, c1) = extrinsics();
        let (qa, pa, qj, pj, bearing) = poses();
        let rho = 0.25;
        let obs = Vector2::new(0.02, 0.03);
        let s = 300.0;
        for (target, tk) in [(true, c0), (true, c1), (false, c1)] {
            let f = |qa: &UnitQuaternion<f64>,
                     pa: &Vector3<f64>,
                     qj: &UnitQuaternion<f64>,
                     pj: &Vector3<f64>,
                     rho: f64| {
                let a = BodyPose {
                    rotation: qa,
                    position: pa,
                };
                let t = BodyPose {
                    rotation: qj,
                    position: pj,
                };
                linearise(&obs, &bearing, rho, a, target.then_some(t), &c0, &tk, s)
            };
            let lin = f(&qa, &pa, &qj, &pj, rho);
            assert!(lin.depth > 0.0);
            let h = 1e-6;
            let mut num_a = Matrix2x6::zeros();
            let mut num_j = Matrix2x6::zeros();
            for k in 0..6 {
                let mut d = Vector6::zeros();
                d[k] = h;
                let (qp, pp) = perturb(&qa, &pa, &d);
                let (qm, pm) = perturb(&qa, &pa, &(-d));
                num_a.set_column(
                    k,
                    &((f(&qp, &pp, &qj, &pj, rho).residual - f(&qm, &pm, &qj, &pj, rho).residual)
                        / (2.0 * h)),
                );
                let (qp, pp) = perturb(&qj, &pj, &d);
                let (qm, pm) = perturb(&qj, &pj, &(-d));
                num_j.set_column(
                    k,
                    &((f(&qa, &pa, &qp, &pp, rho).residual - f(&qa, &pa, &qm, &pm, rho).residual)
                        / (2.0 * h)),
                );
            }
            let num_rho = (f(&qa, &pa, &qj, &pj, rho + h).residual
                - f(&qa, &pa, &qj, &pj, rho - h).residual)
                / (2.0 * h);
            let tol = 1e-5 * s;
            assert!(
                (num_a - lin.d_anchor).abs().max() < tol,
                "anchor {num_a} vs {}",
                lin.d_anchor
            );
            assert!(
                (num_j - lin.d_target).abs().max() < tol,
                "target {num_j} vs {}",
                lin.d_target
            );
            assert!(
                (num_rho - lin.d_rho).abs().max() < tol,
                "rho {num_rho} vs {}",
                lin.d_rho
            );
            if !target {
                assert_eq!(lin.d_anchor, Matrix2x6::zeros());
            }
        }
    }

    #[test]
    fn precomputed_path_equals_the_reference() {
        let (c0, c1) = extrinsics();
        let (qa, pa, qj, pj, bearing) = poses();
        let obs = Vector2::new(0.02, 0.03);
        let e0 = CameraExtrinsics::new(&c0);
        let ra = qa.to_rotation_matrix().into_inner();
        let rjt = qj.to_rotation_matrix().into_inner().transpose();
        let ap = AnchoredPoint::new(&bearing, 0.3, &ra, &pa, &e0);
        for (target, tk) in [(true, c0), (true, c1), (false, c1)] {
            let a = BodyPose {
                rotation: &qa,
                position: &pa,
            };
            let t = BodyPose {
                rotation: &qj,
                position: &pj,
            };
            let reference = linearise(&obs, &bearing, 0.3, a, target.then_some(t), &c0, &tk, 250.0);
            let fast = ap.observe(
                &obs,
                target.then_some((&rjt, &pj)),
                &CameraExtrinsics::new(&tk),
                250.0,
            );
            assert!((reference.residual - fast.residual).abs().max() < 1e-9);
            assert!((reference.d_anchor - fast.d_anchor).abs().max() < 1e-9);
            assert!((reference.d_target - fast.d_target).abs().max() < 1e-9);
            assert!((reference.d_rho - fast.d_rho).abs().max() < 1e-9);
            assert!((reference.depth - fast.depth).abs() < 1e-12);
        }
    }

    /// `T_c0_c1` of the test rig.
    fn c0_c1() -> Isometry3<f64> {
        let (c0, c1) = extrinsics();
        c0.inverse() * c1
    }

    #[test]
    fn calibration_columns_match_central_differences() {
        let (c0, _) = extrinsics();
        let (qa, pa, qj, pj, bearing) = poses();
        let (obs, obs_vel) = (Vector2::new(0.02, 0.03), Vector2::new(0.4, -0.7));
        let (anchor_xy, anchor_vel) = (bearing.xy(), Vector2::new(-0.3, 0.5));
        let (rho, td, s) = (0.25, 0.012, 300.0);
        let frames_td = (0.004, -0.002);
        let a = BodyPose {
            rotation: &qa,
            position: &pa,
        };
        let t = BodyPose {
            rotation: &qj,
            position: &pj,
        };
        for (target, t_c0_ck) in [
            (true, Isometry3::identity()),
            (true, c0_c1()),
            (false, c0_c1()),
        ] {
            let f = |td: f64, t_b_c0: &Isometry3<f64>| {
                linearise_calibrated(
                    &obs,
                    &obs_vel,
                    &anchor_xy,
                    &anchor_vel,
                    td,
                    frames_td,
                    rho,
                    a,
                    target.then_some(t),
                    t_b_c0,
                    &t_c0_ck,
                    s,
                )
            };
            let lin = f(td, &c0);
            assert!(lin.base.depth > 0.0);
            let h = 1e-6;
            let num_td = (f(td + h, &c0).base.residual - f(td - h, &c0).base.residual) / (2.0 * h);
            let mut num_ext = Matrix2x6::zeros();
            for k in 0..6 {
                let mut d = Vector6::zeros();
                d[k] = h;
                let perturbed = |d: &Vector6<f64>| {
                    let (q, p) = perturb(&c0.rotation, &c0.translation.vector, d);
                    Isometry3::from_parts(p.into(), q)
                };
                num_ext.set_column(
                    k,
                    &((f(td, &perturbed(&d)).base.residual
                        - f(td, &perturbed(&(-d))).base.residual)
                        / (2.0 * h)),
                );
            }
            let tol = 1e-5 * s;
            assert!(
                (num_td - lin.d_td).abs().max() < tol,
                "td {num_td} vs {}",
                lin.d_td
            );
            assert!(
                (num_ext - lin.d_extrinsic).abs().max() < tol,
                "extrinsic {num_ext} vs {}",
                lin.d_extrinsic
            );
            if !target {
                // The stereo pair of the anchor frame does not see the rig's mounting.
                assert!(lin.d_extrinsic.abs().max() < 1e-9);
            }
            // The td column is not trivially zero, nor (with a target) the extrinsic one.
            assert!(lin.d_td.norm() > 1.0);
            if target {
                assert!(lin.d_extrinsic.norm() > 1.0);
            }
            // With the frames already shifted by td the calibrated factor is the plain one.
            let plain = linearise(
                &obs,
                &bearing,
                rho,
                a,
                target.then_some(t),
                &c0,
                &(c0 * t_c0_ck),
                s,
            );
            let at_zero = linearise_calibrated(
                &obs,
                &obs_vel,
                &anchor_xy,
                &anchor_vel,
                0.01,
                (0.01, 0.01),
                rho,
                a,
                target.then_some(t),
                &c0,
                &t_c0_ck,
                s,
            )
            .base;
            assert!((plain.residual - at_zero.residual).abs().max() < 1e-12);
        }
    }

    #[test]
    fn precomputed_calibration_columns_equal_the_reference() {
        let (c0, _) = extrinsics();
        let (qa, pa, qj, pj, bearing) = poses();
        let (obs, obs_vel) = (Vector2::new(0.02, 0.03), Vector2::new(0.4, -0.7));
        let (anchor_xy, anchor_vel) = (bearing.xy(), Vector2::new(-0.3, 0.5));
        let (rho, td, s) = (0.3, -0.008, 250.0);
        let frames_td = (0.001, -0.003);
        let e0 = CameraExtrinsics::new(&c0);
        let ra = qa.to_rotation_matrix().into_inner();
        let rjt = qj.to_rotation_matrix().into_inner().transpose();
        let shifted = shift_to_stamp(&anchor_xy, &anchor_vel, td - frames_td.1);
        let b = Vector3::new(shifted.x, shifted.y, 1.0);
        let ap = AnchoredPoint::new(&b, rho, &ra, &pa, &e0);
        let ac = AnchoredCalib::new(&b, &anchor_vel, rho, &ra, &e0);
        for (target, t_c0_ck) in [
            (true, Isometry3::identity()),
            (true, c0_c1()),
            (false, c0_c1()),
        ] {
            let a = BodyPose {
                rotation: &qa,
                position: &pa,
            };
            let t = BodyPose {
                rotation: &qj,
                position: &pj,
            };
            let reference = linearise_calibrated(
                &obs,
                &obs_vel,
                &anchor_xy,
                &anchor_vel,
                td,
                frames_td,
                rho,
                a,
                target.then_some(t),
                &c0,
                &t_c0_ck,
                s,
            );
            let cam = CameraExtrinsics::new(&(c0 * t_c0_ck));
            let r_ck_c0 = t_c0_ck
                .rotation
                .to_rotation_matrix()
                .into_inner()
                .transpose();
            let tgt = target.then_some((&rjt, &pj));
            let xy = shift_to_stamp(&obs, &obs_vel, td - frames_td.0);
            let fast = ap.observe(&xy, tgt, &cam, s);
            let (d_td, d_ext) = ac.observe(&ap, &obs_vel, tgt, &cam, &e0, &r_ck_c0, true, s);
            let (td_only, zero) = ac.observe(&ap, &obs_vel, tgt, &cam, &e0, &r_ck_c0, false, s);
            assert_eq!((td_only, zero), (d_td, Matrix2x6::zeros()));
            assert!((reference.base.residual - fast.residual).abs().max() < 1e-9);
            assert!((reference.base.d_target - fast.d_target).abs().max() < 1e-9);
            assert!((reference.d_td - d_td).abs().max() < 1e-9);
            assert!((reference.d_extrinsic - d_ext).abs().max() < 1e-9);
        }
    }

    #[test]
    fn exact_observation_has_zero_residual() {
        let (c0, c1) = extrinsics();
        let (qa, pa, qj, pj, bearing) = poses();
        let a = BodyPose {
            rotation: &qa,
            position: &pa,
        };
        let t = BodyPose {
            rotation: &qj,
            position: &pj,
        };
        let pc = point_in_camera(&bearing, 0.25, a, Some(t), &c0, &c1);
        let obs = Vector2::new(pc.x / pc.z, pc.y / pc.z);
        let lin = linearise(&obs, &bearing, 0.25, a, Some(t), &c0, &c1, 100.0);
        assert!(lin.residual.norm() < 1e-9);
        // The anchor seen by its own cam0 reprojects onto its bearing.
        let own = point_in_camera(&bearing, 0.25, a, None, &c0, &c0);
        assert!((own / own.z - bearing).norm() < 1e-12);
    }

    #[test]
    fn robust_weights_are_the_derivatives_of_their_costs() {
        for loss in [RobustLoss::Huber, RobustLoss::Cauchy] {
            for s in [0.01, 0.5, 3.0, 40.0] {
                let h = 1e-6 * s;
                let fd = (loss.cost(s + h, 1.5) - loss.cost(s - h, 1.5)) / (2.0 * h);
                let w = loss.weight(s, 1.5);
                assert!(
                    (fd - w).abs() < 1e-6 * w.max(1.0),
                    "{loss:?} s={s}: {fd} vs {w}"
                );
            }
            assert!((loss.cost(1e-8, 1.5) - 1e-8).abs() < 1e-14);
        }
        // Cauchy's pull (weight times residual) falls beyond the scale; Huber's stays.
        let pull = |l: RobustLoss, r: f64| l.weight(r * r, 1.0) * r;
        assert!(pull(RobustLoss::Cauchy, 4.0) < pull(RobustLoss::Cauchy, 1.0));
        assert_eq!(pull(RobustLoss::Huber, 4.0), pull(RobustLoss::Huber, 1.0));
    }

    #[test]
    fn huber_is_continuous_and_quadratic_inside() {
        assert_eq!(huber_cost(0.25, 1.0), 0.25);
        assert!((huber_cost(1.0 + 1e-9, 1.0) - 1.0).abs() < 1e-8);
        assert!(huber_cost(100.0, 1.0) < 100.0);
        assert_eq!(huber_weight(0.5, 1.0), 1.0);
        assert_eq!(huber_weight(4.0, 1.0), 0.25);
    }
}
