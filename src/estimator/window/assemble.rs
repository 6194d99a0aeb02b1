//! Linearisation: the prior, the IMU factors and the visual factors at the current estimate,
//! accumulated into the block lower triangle of the pose system plus one 1x1 block per
//! landmark (Basalt's linearisation step); and the cost alone, for an accept/reject test.

use nalgebra::{DMatrix, DVector, Matrix3, Matrix6, Vector2, Vector3, Vector6};

use crate::estimator::cholesky::DenseCholesky;
use crate::estimator::online_calib::{CalibState, GlobalVector, add_priors};
use crate::estimator::prior::{FRAME_DOF, Matrix15, Vector15, ensure, ensure_len};
use crate::estimator::reprojection::{AnchoredCalib, AnchoredPoint, CameraExtrinsics, Matrix2x6};
use crate::imu::{ImuBias, NavState};
use crate::types::ImuSample;

use super::global_rows::{CalibRows, accumulate_calib, add_prior_calib};
use super::landmarks::{bearing_at_stamp, obs_at_stamp};
use super::refit::RefitPoint;
use super::robust::residual_scale;
use super::state::{Frame, jacobian_rotations, prior_lin_point, transposed_rotations};
use super::{SlidingWindow, ZUPT_SIGMA_V};

/// Per-landmark Schur data of one linearisation.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct LandmarkBlock {
    pub(super) landmark: usize,
    pub(super) hll: f64,
    pub(super) gl: f64,
    pub(super) start: usize,
    pub(super) len: usize,
}

/// Reused buffers of the linear algebra.
#[derive(Default)]
pub(super) struct Scratch {
    pub(super) h: DMatrix<f64>,
    pub(super) g: DVector<f64>,
    pub(super) hs: DMatrix<f64>,
    pub(super) gs: DVector<f64>,
    pub(super) blocks: Vec<LandmarkBlock>,
    pub(super) hpl: Vec<(usize, Vector6<f64>)>,
    /// One landmark's pose-landmark columns by window slot, and the slots it touched.
    pub(super) per_slot: Vec<[f64; 6]>,
    pub(super) touched: Vec<usize>,
    /// Window slot of a frame by `seq - frames[0].seq` (`u8::MAX`: not in the window).
    pub(super) slot_of: Vec<u8>,
    pub(super) rot_t: Vec<Matrix3<f64>>,
    /// With fixed linearisation points: the current rotations (`rot_t` then holds those of the
    /// Jacobians), and which slots have one.
    pub(super) rot_t_now: Vec<Matrix3<f64>>,
    pub(super) fixed: Vec<bool>,
    pub(super) delta: Vec<f64>,
    pub(super) chol: DenseCholesky,
    /// The kept observations' residual norms of the last outlier pass (whitened).
    pub(super) residual_norms: Vec<f64>,
    /// The newest frame's observations of estimated landmarks in the last outlier pass: each
    /// residual (on the residual's scale) and the observation's image velocity, 1/s.
    pub(super) newest_motion: Vec<(Vector2<f64>, Vector2<f64>)>,
    pub(super) shifts: Vec<f64>,
    /// The tracks' image speeds of the newest frame (`calibration::median_flow_px_s`).
    pub(super) flows: Vec<f64>,
    /// The newest frame's observations of landmarks anchored before it, for `refit`.
    pub(super) newest_points: Vec<RefitPoint>,
    pub(super) dx: DVector<f64>,
    /// The prior's `H dx`, then its gradient `g0 + H dx`.
    pub(super) prior_hdx: DVector<f64>,
    pub(super) backup_frames: Vec<(NavState, ImuBias)>,
    pub(super) backup_rho: Vec<f64>,
    pub(super) merged: Vec<ImuSample>,
    /// Landmark-to-calibration couplings, one per entry of `blocks` (empty without online
    /// calibration), and the calibration before a step.
    pub(super) hlg: Vec<GlobalVector>,
    pub(super) backup_calib: Option<CalibState>,
    /// The calibration rows while they are accumulated (contiguous, added to `h` / `hs` once):
    /// per slot the coupling with its `[dtheta, dp]`, the global block and gradient.
    pub(super) calib_rows: CalibRows,
}

pub(super) enum Selection {
    All,
    /// The factors that touch the oldest frame: the prior, its IMU factor, and the landmarks
    /// anchored in it.
    Oldest,
}

impl SlidingWindow {
    /// Linearises the selected factors at the current estimate into `scratch` (pose system and
    /// landmark blocks) and returns the cost.
    pub(super) fn linearise(&mut self, sel: Selection) -> f64 {
        let n = self.frames.len();
        let (gdim, td) = (self.layout.dim(), self.td_shift());
        let goff = n * FRAME_DOF;
        let dim = n * FRAME_DOF + gdim;
        let scale = residual_scale(&self.params, &self.rig);
        let (loss, delta) = self.loss();
        let sc = &mut self.scratch;
        ensure(&mut sc.h, dim, dim);
        // Every factor adds into the block lower triangle only (blocks (i, j), i >= j): the
        // rest of `h` is never read (see `schur`).
        let h = sc.h.as_mut_slice();
        for r in block_lower(dim) {
            h[r].fill(0.0);
        }
        ensure_len(&mut sc.g, dim);
        sc.g.fill(0.0);
        sc.blocks.clear();
        sc.hpl.clear();
        sc.hlg.clear();
        if gdim > 0 {
            sc.calib_rows.clear(n);
        }
        sc.per_slot.clear();
        sc.per_slot.resize(n, [0.0; 6]);
        sc.touched.clear();
        let first_seq = self.frames[0].seq;
        let span = (self.frames[n - 1].seq - first_seq) as usize + 1;
        let mut slots = std::mem::take(&mut sc.slot_of);
        slots.clear();
        slots.resize(span, u8::MAX);
        for (i, f) in self.frames.iter().enumerate() {
            slots[(f.seq - first_seq) as usize] = i as u8;
        }
        let slot_of = |seq: u64| -> Option<usize> {
            let i = seq.checked_sub(first_seq)? as usize;
            slots.get(i).filter(|&&s| s != u8::MAX).map(|&s| s as usize)
        };
        let mut cost = 0.0;

        // Prior.
        if let Some(prior) = &self.prior {
            let frames = &self.frames;
            let lookup = |seq: u64| prior_lin_point(frames, seq);
            prior.difference(lookup, &mut sc.dx);
            prior.calib_difference(&self.calib, &mut sc.dx);
            ensure_len(&mut sc.prior_hdx, sc.dx.len());
            sc.prior_hdx.gemv(1.0, &prior.h, &sc.dx, 0.0);
            cost += 2.0 * (prior.g0.dot(&sc.dx) + 0.5 * sc.dx.dot(&sc.prior_hdx));
            sc.prior_hdx += &prior.g0;
            let grad = &sc.prior_hdx;
            for (bi, &fi) in prior.frames.iter().enumerate() {
                let si = frames
                    .binary_search_by_key(&fi, |f| f.seq)
                    .expect("window frame");
                for (bj, &fj) in prior.frames.iter().enumerate() {
                    let sj = frames
                        .binary_search_by_key(&fj, |f| f.seq)
                        .expect("window frame");
                    if sj > si {
                        continue;
                    }
                    let mut dst =
                        sc.h.view_mut((si * FRAME_DOF, sj * FRAME_DOF), (FRAME_DOF, FRAME_DOF));
                    dst += prior
                        .h
                        .view((bi * FRAME_DOF, bj * FRAME_DOF), (FRAME_DOF, FRAME_DOF));
                }
                let mut gdst = sc.g.rows_mut(si * FRAME_DOF, FRAME_DOF);
                gdst += grad.rows(bi * FRAME_DOF, FRAME_DOF);
            }
            if prior.calib.is_some() {
                add_prior_calib(prior, grad, frames, &mut sc.h, &mut sc.g, goff);
            }
        }
        if gdim > 0 && matches!(sel, Selection::All) {
            cost += add_priors(
                (&self.layout, self.td_hold, self.ext_hold),
                &self.calib,
                &self.calib_cfg,
                &self.params,
                &mut sc.h,
                &mut sc.g,
                goff,
            );
        }

        // IMU factors.
        let imu_range = match sel {
            Selection::All => 1..n,
            Selection::Oldest => 1..n.min(2),
        };
        for j in imu_range {
            let (fi, fj) = (&self.frames[j - 1], &self.frames[j]);
            let pre = fj
                .preint
                .as_ref()
                .expect("every frame but the first has one");
            let (r9, jac) = if fi.fej.is_some() || fj.fej.is_some() {
                let (li, lj) = (fi.jacobian_point(), fj.jacobian_point());
                let (_, jac) = pre.residual_with_jacobians(&li.state, &lj.state, &li.bias);
                (pre.residual(&fi.state, &fj.state, &fi.bias), jac)
            } else {
                pre.residual_with_jacobians(&fi.state, &fj.state, &fi.bias)
            };
            let r = imu_residual(&r9, fi, fj);
            let mut ji = Matrix15::zeros();
            let mut jj = Matrix15::zeros();
            ji.fixed_view_mut::<9, 3>(0, 0).copy_from(&jac.rot_i);
            ji.fixed_view_mut::<9, 3>(0, 3).copy_from(&jac.pos_i);
            ji.fixed_view_mut::<9, 3>(0, 6).copy_from(&jac.vel_i);
            ji.fixed_view_mut::<9, 3>(0, 9).copy_from(&jac.bias_gyro);
            ji.fixed_view_mut::<9, 3>(0, 12).copy_from(&jac.bias_accel);
            jj.fixed_view_mut::<9, 3>(0, 0).copy_from(&jac.rot_j);
            jj.fixed_view_mut::<9, 3>(0, 3).copy_from(&jac.pos_j);
            jj.fixed_view_mut::<9, 3>(0, 6).copy_from(&jac.vel_j);
            for d in 9..15 {
                ji[(d, d)] = -1.0;
                jj[(d, d)] = 1.0;
            }
            let w = &fj.info;
            cost += r.dot(&(w * r));
            let wji = w * ji;
            let wjj = w * jj;
            let (oi, oj) = ((j - 1) * FRAME_DOF, j * FRAME_DOF);
            let mut b = sc.h.fixed_view_mut::<15, 15>(oi, oi);
            b += ji.transpose() * wji;
            let mut b = sc.h.fixed_view_mut::<15, 15>(oj, oi);
            b += jj.transpose() * wji;
            let mut b = sc.h.fixed_view_mut::<15, 15>(oj, oj);
            b += jj.transpose() * wjj;
            let mut gb = sc.g.fixed_rows_mut::<15>(oi);
            gb += wji.transpose() * r;
            let mut gb = sc.g.fixed_rows_mut::<15>(oj);
            gb += wjj.transpose() * r;
        }

        // Zero-velocity factors (frames at rest before the first motion, see `push_frame`).
        let zupt_info = 1.0 / (ZUPT_SIGMA_V * ZUPT_SIGMA_V);
        let zupt_range = match sel {
            Selection::All => 0..n,
            Selection::Oldest => 0..n.min(1),
        };
        for i in zupt_range {
            let f = &self.frames[i];
            if !f.still {
                continue;
            }
            let v = f.state.velocity;
            cost += zupt_info * v.norm_squared();
            let o = i * FRAME_DOF + 6;
            for d in 0..3 {
                sc.h[(o + d, o + d)] += zupt_info;
                sc.g[o + d] += zupt_info * v[d];
            }
        }

        // Visual factors. Only the lower triangle of the pose-pose blocks is accumulated (the
        // Cholesky reads no more; `schur` completes the matrix when the marginalisation needs
        // it). The anchor's blocks are summed per landmark and added once.
        // With fixed linearisation points, `rot_t` and the positions below are the Jacobians'
        // and the residuals are recomputed at the current states where they differ.
        jacobian_rotations(&self.frames, &mut sc.rot_t);
        sc.fixed.clear();
        sc.fixed.extend(self.frames.iter().map(|f| f.fej.is_some()));
        let any_fixed = sc.fixed.contains(&true);
        if any_fixed {
            transposed_rotations(&self.frames, &mut sc.rot_t_now);
        }
        let jac_pos = |slot: usize| &self.frames[slot].jacobian_state().position;
        let cam0 = CameraExtrinsics::new(&self.rig.t_b_c0);
        let cam1 = CameraExtrinsics::new(&self.rig.t_b_c(1));
        // cam1 from cam0 (identity for cam0), for the extrinsic columns.
        let r_ck_c0 = [
            Matrix3::identity(),
            self.t_c0_c1.map_or(Matrix3::identity(), |t| {
                t.rotation.to_rotation_matrix().into_inner().transpose()
            }),
        ];
        let oldest = self.frames[0].seq;
        let h = sc.h.as_mut_slice();
        let g = sc.g.as_mut_slice();
        for (k, l) in self.landmarks.iter().enumerate() {
            if !l.ready() {
                continue;
            }
            if matches!(sel, Selection::Oldest) && l.anchor != oldest {
                continue;
            }
            let Some(a) = slot_of(l.anchor) else {
                continue;
            };
            let fa = &self.frames[a];
            let ra = sc.rot_t[a].transpose();
            let bearing = bearing_at_stamp(l, td.map(|t| t - fa.td()));
            let point = AnchoredPoint::new(&bearing, l.rho, &ra, jac_pos(a), &cam0);
            let point_now = if sc.fixed[a] {
                let ra_now = sc.rot_t_now[a].transpose();
                AnchoredPoint::new(&bearing, l.rho, &ra_now, &fa.state.position, &cam0)
            } else {
                point
            };
            let calib =
                (gdim > 0).then(|| AnchoredCalib::new(&bearing, &l.bearing_vel, l.rho, &ra, &cam0));
            let mut hlg = GlobalVector::zeros();
            let oa = a * FRAME_DOF;
            let mut hll = 0.0;
            let mut gl = 0.0;
            let mut touched = false;
            // The anchor's Jacobian is `M G` with `M` (2x3) the position part and
            // `G = [-R_a [P_ba]x, I]` the same for every observation: its pose-pose block,
            // gradient and pose-landmark column are `G^T S G`, `G^T u`, `G^T q` of the sums
            // `S = sum M^T M`, `u = sum M^T r`, `q = sum M^T j_rho`, formed once per landmark.
            let mut s_mm = Matrix3::zeros();
            let mut u = Vector3::zeros();
            let mut q = Vector3::zeros();
            let mut anchor_seen = false;
            for o in &l.obs {
                let Some(j) = slot_of(o.frame) else {
                    continue;
                };
                let target = (j != a).then(|| (&sc.rot_t[j], jac_pos(j)));
                let cam = if o.cam == 0 { &cam0 } else { &cam1 };
                let xy = obs_at_stamp(o, td.map(|t| t - self.frames[j].td()));
                let mut lin = point.observe(&xy, target, cam, scale);
                if lin.depth <= 1e-3 || !lin.residual.iter().all(|x| x.is_finite()) {
                    continue;
                }
                if sc.fixed[a] || sc.fixed[j] {
                    let now = (j != a).then(|| (&sc.rot_t_now[j], &self.frames[j].state.position));
                    let Some(r) = point_now.residual(&xy, now, cam, scale) else {
                        continue;
                    };
                    lin.residual = r;
                }
                let sq = lin.residual.norm_squared();
                cost += loss.cost(sq, delta);
                let w = loss.weight(sq, delta);
                // Whitened by the robust weight: J' = sqrt(w) J, r' = sqrt(w) r.
                let sw = w.sqrt();
                let r = [lin.residual.x * sw, lin.residual.y * sw];
                let jr = [lin.d_rho.x * sw, lin.d_rho.y * sw];
                hll += jr[0] * jr[0] + jr[1] * jr[1];
                gl += jr[0] * r[0] + jr[1] * r[1];
                touched = true;
                if let Some(c) = &calib {
                    let rc = &r_ck_c0[usize::from(o.cam == 1)];
                    let ext = self.layout.extrinsics;
                    let (d_td, d_ext) =
                        c.observe(&point, &o.vel, target, cam, &cam0, rc, ext, scale);
                    let jg = self.layout.pack(&d_td, &d_ext);
                    let poses = target.map(|_| (a, j));
                    let rows = &mut sc.calib_rows;
                    accumulate_calib(rows, (&jg, gdim), w, &lin, poses, &mut hlg);
                }
                if target.is_none() {
                    continue;
                }
                anchor_seen = true;
                let ja = whitened_rows(&lin.d_anchor, sw);
                let jt = whitened_rows(&lin.d_target, sw);
                let ot = j * FRAME_DOF;
                let v = &mut sc.per_slot[j];
                if !sc.touched.contains(&j) {
                    sc.touched.push(j);
                }
                for c in 0..6 {
                    v[c] += jt[0][c] * jr[0] + jt[1][c] * jr[1];
                    g[ot + c] += jt[0][c] * r[0] + jt[1][c] * r[1];
                }
                for c in 0..3 {
                    let (m0, m1) = (ja[0][3 + c], ja[1][3 + c]);
                    u[c] += m0 * r[0] + m1 * r[1];
                    q[c] += m0 * jr[0] + m1 * jr[1];
                    for rr in 0..3 {
                        s_mm[(rr, c)] += ja[0][3 + rr] * m0 + ja[1][3 + rr] * m1;
                    }
                }
                add_outer(h, dim, ot, ot, &jt, &jt);
                if oa > ot {
                    add_outer(h, dim, oa, ot, &ja, &jt);
                } else {
                    add_outer(h, dim, ot, oa, &jt, &ja);
                }
            }
            if !touched {
                continue;
            }
            if anchor_seen {
                let k_t = point.ra_skew().transpose();
                let sk = s_mm * point.ra_skew();
                // G^T S G = [[K^T S K, -K^T S], [-S K, S]] with K = R_a [P_ba]x.
                let mut haa = Matrix6::zeros();
                haa.fixed_view_mut::<3, 3>(0, 0).copy_from(&(k_t * sk));
                haa.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-sk));
                haa.fixed_view_mut::<3, 3>(0, 3)
                    .copy_from(&(-sk.transpose()));
                haa.fixed_view_mut::<3, 3>(3, 3).copy_from(&s_mm);
                let (ku, kq) = (k_t * u, k_t * q);
                for c in 0..6 {
                    g[oa + c] += if c < 3 { -ku[c] } else { u[c - 3] };
                    let col = &mut h[(oa + c) * dim + oa..(oa + c) * dim + oa + 6];
                    for (x, y) in col.iter_mut().zip(haa.column(c).iter()) {
                        *x += y;
                    }
                }
                sc.per_slot[a] = [-kq[0], -kq[1], -kq[2], q[0], q[1], q[2]];
                sc.touched.push(a);
            }
            // Slot order is not needed: `schur` writes every pair into the lower triangle.
            let start = sc.hpl.len();
            for &slot in &sc.touched {
                let v = std::mem::replace(&mut sc.per_slot[slot], [0.0; 6]);
                sc.hpl.push((slot, Vector6::from(v)));
            }
            sc.touched.clear();
            sc.blocks.push(LandmarkBlock {
                landmark: k,
                hll,
                gl,
                start,
                len: sc.hpl.len() - start,
            });
            if gdim > 0 {
                sc.hlg.push(hlg);
            }
        }
        if gdim > 0 {
            sc.calib_rows.add_to(&mut sc.h, &mut sc.g, goff, gdim);
        }
        sc.slot_of = slots;
        cost
    }

    /// The cost `linearise(Selection::All)` would return, without the linear system: for the
    /// last iteration's accept/reject test, whose system nobody solves.
    pub(super) fn cost(&mut self) -> f64 {
        debug_assert_eq!(
            self.layout.dim(),
            0,
            "the calibration priors are not costed here"
        );
        let td = self.td_shift();
        let scale = residual_scale(&self.params, &self.rig);
        let (loss, delta) = self.loss();
        let mut cost = 0.0;
        if let Some(prior) = &self.prior {
            let frames = &self.frames;
            let lookup = |seq: u64| prior_lin_point(frames, seq);
            prior.difference(lookup, &mut self.scratch.dx);
            cost += 2.0 * prior.energy(&self.scratch.dx);
        }
        for j in 1..self.frames.len() {
            let (fi, fj) = (&self.frames[j - 1], &self.frames[j]);
            let pre = fj
                .preint
                .as_ref()
                .expect("every frame but the first has one");
            let r = imu_residual(&pre.residual(&fi.state, &fj.state, &fi.bias), fi, fj);
            cost += r.dot(&(fj.info * r));
        }
        let zupt_info = 1.0 / (ZUPT_SIGMA_V * ZUPT_SIGMA_V);
        cost += self
            .frames
            .iter()
            .filter(|f| f.still)
            .map(|f| zupt_info * f.state.velocity.norm_squared())
            .sum::<f64>();
        let rot_t = &mut self.scratch.rot_t;
        transposed_rotations(&self.frames, rot_t);
        let cam0 = CameraExtrinsics::new(&self.rig.t_b_c0);
        let cam1 = CameraExtrinsics::new(&self.rig.t_b_c(1));
        for l in &self.landmarks {
            if !l.ready() {
                continue;
            }
            let Ok(a) = self.frames.binary_search_by_key(&l.anchor, |f| f.seq) else {
                continue;
            };
            let ra = rot_t[a].transpose();
            let fa = &self.frames[a];
            let bearing = bearing_at_stamp(l, td.map(|t| t - fa.td()));
            let point = AnchoredPoint::new(&bearing, l.rho, &ra, &fa.state.position, &cam0);
            for o in &l.obs {
                let Ok(j) = self.frames.binary_search_by_key(&o.frame, |f| f.seq) else {
                    continue;
                };
                let target = (j != a).then(|| (&rot_t[j], &self.frames[j].state.position));
                let cam = if o.cam == 0 { &cam0 } else { &cam1 };
                let xy = obs_at_stamp(o, td.map(|t| t - self.frames[j].td()));
                let Some(r) = point.residual(&xy, target, cam, scale) else {
                    continue;
                };
                cost += loss.cost(r.norm_squared(), delta);
            }
        }
        cost
    }
}

/// The IMU factor's 15-vector: the preintegration residual `r9` and the bias random walks.
fn imu_residual(r9: &nalgebra::SVector<f64, 9>, fi: &Frame, fj: &Frame) -> Vector15 {
    let mut r = Vector15::zeros();
    r.fixed_rows_mut::<9>(0).copy_from(r9);
    r.fixed_rows_mut::<3>(9)
        .copy_from(&(fj.bias.gyro - fi.bias.gyro));
    r.fixed_rows_mut::<3>(12)
        .copy_from(&(fj.bias.accel - fi.bias.accel));
    r
}

/// The part of a column-major `dim x dim` system the factors write and the solver reads: per
/// column, from the top of its diagonal block down (the block lower triangle).
pub(super) fn block_lower(dim: usize) -> impl Iterator<Item = std::ops::Range<usize>> {
    (0..dim).map(move |j| j * dim + j / FRAME_DOF * FRAME_DOF..(j + 1) * dim)
}

/// The rows of a 2x6 Jacobian scaled by `s`.
#[inline(always)]
fn whitened_rows(j: &Matrix2x6, s: f64) -> [[f64; 6]; 2] {
    let mut out = [[0.0; 6]; 2];
    for c in 0..6 {
        out[0][c] = j[(0, c)] * s;
        out[1][c] = j[(1, c)] * s;
    }
    out
}

/// `H[row.., col..] += a^T b` for 2x6 `a` (rows) and `b` (columns) into the column-major `h`
/// of side `dim`.
#[inline(always)]
fn add_outer(
    h: &mut [f64],
    dim: usize,
    row: usize,
    col: usize,
    a: &[[f64; 6]; 2],
    b: &[[f64; 6]; 2],
) {
    for c in 0..6 {
        let dst = &mut h[(col + c) * dim + row..(col + c) * dim + row + 6];
        let (b0, b1) = (b[0][c], b[1][c]);
        for r in 0..6 {
            dst[r] += a[0][r] * b0 + a[1][r] * b1;
        }
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    use crate::estimator::reprojection::RobustLoss;
    use crate::estimator::window::fixture::{fixed_window, perturb, window, window_with};
    use crate::estimator::window::solve::mirror_lower;

    #[test]
    fn cost_alone_equals_the_linearisation_cost() {
        let mut w = window();
        let full = w.linearise(Selection::All);
        let alone = w.cost();
        assert!(full > 0.0);
        assert!((full - alone).abs() <= 1e-12 * full, "{full} vs {alone}");
    }

    /// The assembled gradient (`g`, and each landmark's `gl`) is half the derivative of the cost,
    /// by central differences over every frame's rotation, position and velocity and every
    /// landmark's inverse depth: this checks the accumulation of all factors into the system.
    #[test]
    fn assembled_gradient_matches_central_differences_of_the_cost() {
        for loss in [RobustLoss::Huber, RobustLoss::Cauchy] {
            gradient_matches_central_differences(loss);
        }
    }

    fn gradient_matches_central_differences(loss: RobustLoss) {
        let window = || window_with(loss);
        let mut w = window();
        assert_eq!(w.loss().0, loss, "the fixture must exercise {loss:?}");
        w.linearise(Selection::All);
        let g = w.scratch.g.clone();
        let h = 1e-6;
        for slot in 0..w.frames.len() {
            for dof in 0..9 {
                let mut wp = window();
                perturb(&mut wp, slot, dof, h);
                let mut wm = window();
                perturb(&mut wm, slot, dof, -h);
                let fd = (wp.cost() - wm.cost()) / (2.0 * h) * 0.5;
                let an = g[slot * FRAME_DOF + dof];
                assert!(
                    (fd - an).abs() <= 1e-4 * an.abs().max(1.0),
                    "frame {slot} dof {dof}: analytic {an} vs numeric {fd}"
                );
            }
        }
        let blocks = w.scratch.blocks.clone();
        assert!(blocks.len() >= 30);
        for b in blocks {
            let mut wp = window();
            wp.landmarks[b.landmark].rho += h;
            let mut wm = window();
            wm.landmarks[b.landmark].rho -= h;
            let fd = (wp.cost() - wm.cost()) / (2.0 * h) * 0.5;
            assert!(
                (fd - b.gl).abs() <= 1e-4 * b.gl.abs().max(1.0),
                "landmark {}: analytic {} vs numeric {fd}",
                b.landmark,
                b.gl
            );
        }
    }

    /// Every visual residual, whitened by the robust loss's weights `w` (computed here when empty), in
    /// the order `linearise` visits them.
    fn visual_residuals(w: &SlidingWindow, weights: &mut Vec<f64>) -> Vec<Vector2<f64>> {
        let scale = residual_scale(&w.params, &w.rig);
        let (cam0, cam1) = (
            CameraExtrinsics::new(&w.rig.t_b_c0),
            CameraExtrinsics::new(&w.rig.t_b_c(1)),
        );
        let rot_t: Vec<Matrix3<f64>> = w
            .frames
            .iter()
            .map(|f| {
                f.state
                    .rotation
                    .to_rotation_matrix()
                    .into_inner()
                    .transpose()
            })
            .collect();
        let fill = weights.is_empty();
        let mut out = vec![];
        for l in &w.landmarks {
            let a = w.slot(l.anchor).unwrap();
            let ra = rot_t[a].transpose();
            let point =
                AnchoredPoint::new(&l.bearing, l.rho, &ra, &w.frames[a].state.position, &cam0);
            for o in &l.obs {
                let j = w.slot(o.frame).unwrap();
                let target = (j != a).then(|| (&rot_t[j], &w.frames[j].state.position));
                let cam = if o.cam == 0 { &cam0 } else { &cam1 };
                let r = point.residual(&o.xy, target, cam, scale).unwrap();
                if fill {
                    let (loss, delta) = w.loss();
                    weights.push(loss.weight(r.norm_squared(), delta));
                }
                out.push(r * weights[out.len()].sqrt());
            }
        }
        out
    }

    /// The visual part of the assembled system (the pose-pose blocks, each landmark's
    /// pose-landmark columns and `hll`) equals `J^T W J` with `J` from central differences of
    /// the whitened residuals.
    #[test]
    fn assembled_visual_system_matches_numeric_jacobians() {
        for loss in [RobustLoss::Huber, RobustLoss::Cauchy] {
            visual_system_matches_numeric_jacobians(loss);
        }
    }

    fn visual_system_matches_numeric_jacobians(loss: RobustLoss) {
        let window = || window_with(loss);
        let mut w = window();
        w.linearise(Selection::All);
        let h_all = w.scratch.h.clone();
        let blocks = w.scratch.blocks.clone();
        let hpl = w.scratch.hpl.clone();
        let mut no_vis = window();
        no_vis.landmarks.clear();
        no_vis.linearise(Selection::All);
        let mut weights = vec![];
        visual_residuals(&w, &mut weights);
        let h = 1e-6;
        let n = w.frames.len();
        // Numeric Jacobian columns: pose dofs (slot, 0..6), then each landmark's rho.
        let mut cols: Vec<Vec<Vector2<f64>>> = vec![];
        for slot in 0..n {
            for dof in 0..6 {
                let (mut wp, mut wm) = (window(), window());
                perturb(&mut wp, slot, dof, h);
                perturb(&mut wm, slot, dof, -h);
                let (rp, rm) = (
                    visual_residuals(&wp, &mut weights),
                    visual_residuals(&wm, &mut weights),
                );
                cols.push(
                    rp.iter()
                        .zip(&rm)
                        .map(|(p, m)| (p - m) / (2.0 * h))
                        .collect(),
                );
            }
        }
        let dot = |a: &[Vector2<f64>], b: &[Vector2<f64>]| -> f64 {
            a.iter().zip(b).map(|(x, y)| x.dot(y)).sum()
        };
        // Relative to the visual blocks' own size (the IMU's information is far larger).
        let scale = (0..6 * n)
            .map(|p| dot(&cols[p], &cols[p]))
            .fold(0.0, f64::max);
        for p in 0..6 * n {
            for q in 0..=p {
                let (sp, dp, sq, dq) = (p / 6, p % 6, q / 6, q % 6);
                let (r, c) = (sp * FRAME_DOF + dp, sq * FRAME_DOF + dq);
                let an = h_all[(r, c)] - no_vis.scratch.h[(r, c)];
                let fd = dot(&cols[p], &cols[q]);
                assert!(
                    (an - fd).abs() <= 1e-5 * scale,
                    "H[{r},{c}]: analytic {an} vs numeric {fd}"
                );
            }
        }
        for b in &blocks {
            let (mut wp, mut wm) = (window(), window());
            wp.landmarks[b.landmark].rho += h;
            wm.landmarks[b.landmark].rho -= h;
            let (rp, rm) = (
                visual_residuals(&wp, &mut weights),
                visual_residuals(&wm, &mut weights),
            );
            let jr: Vec<Vector2<f64>> = rp
                .iter()
                .zip(&rm)
                .map(|(p, m)| (p - m) / (2.0 * h))
                .collect();
            let hll = dot(&jr, &jr);
            assert!(
                (b.hll - hll).abs() <= 1e-5 * hll.max(1.0),
                "hll {} vs {hll}",
                b.hll
            );
            for &(slot, v) in &hpl[b.start..b.start + b.len] {
                for d in 0..6 {
                    let fd = dot(&cols[slot * 6 + d], &jr);
                    assert!(
                        (v[d] - fd).abs() <= 1e-5 * hll.max(1.0).max(fd.abs()),
                        "landmark {} slot {slot} dof {d}: {} vs {fd}",
                        b.landmark,
                        v[d]
                    );
                }
            }
        }
    }

    /// Fixed points: the Jacobians (hence the information) stay those of the fixed states while
    /// the residuals, cost and gradient follow the current ones.
    #[test]
    fn fixed_linearisation_points_keep_the_jacobians_and_move_the_residuals() {
        let (mut a, _) = fixed_window(false);
        let (mut b, dx) = fixed_window(true);
        let ca = a.linearise(Selection::All);
        let cb = b.linearise(Selection::All);
        assert!(
            (cb - b.cost()).abs() <= 1e-12 * cb,
            "cost at the current states"
        );
        assert!(
            (cb - ca).abs() > 1e-6 * ca,
            "the cost must move: {ca} vs {cb}"
        );
        let (sa, sb) = (&mut a.scratch, &mut b.scratch);
        mirror_lower(&mut sa.h);
        mirror_lower(&mut sb.h);
        let scale = sa.h.amax();
        assert!(
            (&sa.h - &sb.h).amax() <= 1e-9 * scale,
            "information differs by {:e} (of {scale:e})",
            (&sa.h - &sb.h).amax()
        );
        assert_eq!(sa.blocks.len(), sb.blocks.len());
        for (ba, bb) in sa.blocks.iter().zip(&sb.blocks) {
            assert!((ba.hll - bb.hll).abs() <= 1e-9 * ba.hll);
        }
        for ((ka, va), (kb, vb)) in sa.hpl.iter().zip(&sb.hpl) {
            assert_eq!(ka, kb);
            assert!((va - vb).amax() <= 1e-9 * va.amax().max(1e-12));
        }
        // The gradient moves by the information times the step, to first order: poses...
        let want = &sa.g + &sa.h * &dx;
        let moved = (&want - &sa.g).norm();
        assert!(moved > 1e-6 * sa.g.norm(), "a step the test can see");
        let err = (&sb.g - &want).norm();
        assert!(
            err <= 1e-2 * moved,
            "pose gradient off by {err:e} of {moved:e}"
        );
        // ... and landmarks (their coupling with the moved poses).
        for (ba, bb) in sa.blocks.iter().zip(&sb.blocks) {
            let mut want = ba.gl;
            for (slot, v) in &sa.hpl[ba.start..ba.start + ba.len] {
                want += v.dot(&dx.fixed_rows::<6>(slot * FRAME_DOF));
            }
            let step = (want - ba.gl).abs();
            assert!((bb.gl - want).abs() <= 1e-2 * step + 1e-9 * ba.gl.abs());
        }
    }
}
