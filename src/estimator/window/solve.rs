//! Levenberg-Marquardt on the assembled system: the landmarks eliminated by Schur complement
//! (their blocks are 1x1), the reduced system solved by dense Cholesky, the depths
//! back-substituted; and the newest frame's marginal covariance from the undamped system.

use std::time::Instant;

use nalgebra::{DMatrix, Vector3};

use crate::estimator::online_calib::MAX_GLOBAL;
use crate::estimator::prior::{FRAME_DOF, ensure, ensure_len};
use crate::geometry::so3;

use super::SlidingWindow;
use super::assemble::{Scratch, Selection, block_lower};
use super::state::information;

impl SlidingWindow {
    /// Eliminates the landmarks (damped by `lambda`) into `scratch.hs`, `scratch.gs`. Only the
    /// lower triangle of `hs` is valid unless `full` (the marginalisation reads both).
    pub(super) fn schur(&mut self, lambda: f64, full: bool) {
        let gdim = self.layout.dim();
        let sc = &mut self.scratch;
        let dim = sc.h.nrows();
        ensure(&mut sc.hs, dim, dim);
        let (h, hs) = (sc.h.as_slice(), sc.hs.as_mut_slice());
        for r in block_lower(dim) {
            hs[r.clone()].copy_from_slice(&h[r]);
        }
        ensure_len(&mut sc.gs, dim);
        sc.gs.copy_from(&sc.g);
        if lambda > 0.0 {
            for i in 0..dim {
                let d = sc.hs[(i, i)];
                sc.hs[(i, i)] = d + lambda * d.max(1e-6);
            }
        }
        let hs = sc.hs.as_mut_slice();
        let gs = sc.gs.as_mut_slice();
        for b in &sc.blocks {
            let hll = b.hll * (1.0 + lambda) + 1e-9;
            let inv = 1.0 / hll;
            let entries = &sc.hpl[b.start..b.start + b.len];
            // Each pair once, written into the lower triangle: block (max, min) gets
            // v_max v_min^T / hll.
            for (i1, &(s1, v1)) in entries.iter().enumerate() {
                let o1 = s1 * FRAME_DOF;
                let v1s = v1 * inv;
                for r in 0..6 {
                    gs[o1 + r] -= v1s[r] * b.gl;
                }
                for &(s2, v2) in &entries[..=i1] {
                    let (row, col, vr, vc) = if s1 >= s2 {
                        (o1, s2 * FRAME_DOF, v1s, v2)
                    } else {
                        (s2 * FRAME_DOF, o1, v2 * inv, v1)
                    };
                    for c in 0..6 {
                        let dst = &mut hs[(col + c) * dim + row..(col + c) * dim + row + 6];
                        let vcc = vc[c];
                        for r in 0..6 {
                            dst[r] -= vr[r] * vcc;
                        }
                    }
                }
            }
        }
        if !sc.hlg.is_empty() {
            schur_calib(sc, lambda, gdim);
        }
        if full {
            mirror_lower(&mut sc.hs);
        }
    }

    pub(super) fn backup(&mut self) {
        let sc = &mut self.scratch;
        sc.backup_frames.clear();
        sc.backup_frames
            .extend(self.frames.iter().map(|f| (f.state, f.bias)));
        sc.backup_rho.clear();
        sc.backup_rho.extend(self.landmarks.iter().map(|l| l.rho));
        if self.layout.dim() > 0 {
            sc.backup_calib = Some(self.calib);
        }
    }

    pub(super) fn restore(&mut self) {
        for (f, (s, b)) in self.frames.iter_mut().zip(&self.scratch.backup_frames) {
            f.state = *s;
            f.bias = *b;
        }
        for (l, r) in self.landmarks.iter_mut().zip(&self.scratch.backup_rho) {
            l.rho = *r;
        }
        if let Some(c) = self.scratch.backup_calib {
            self.set_calib(c);
        }
    }

    /// Solves the damped system and applies the step; false if the system is singular.
    pub(super) fn step(&mut self, lambda: f64) -> Option<f64> {
        self.schur(lambda, false);
        let sc = &mut self.scratch;
        let dim = sc.hs.nrows();
        if sc.chol.factor(&sc.hs, dim).is_err() {
            return None;
        }
        sc.delta.clear();
        sc.delta.extend(sc.gs.iter().map(|g| -g));
        sc.chol.solve_in_place(&mut sc.delta);
        let mut norm = 0.0;
        for (k, f) in self.frames.iter_mut().enumerate() {
            let d = &sc.delta[k * FRAME_DOF..(k + 1) * FRAME_DOF];
            norm += d.iter().map(|x| x * x).sum::<f64>();
            f.state.rotation *= so3::exp(&Vector3::new(d[0], d[1], d[2]));
            f.state.position += Vector3::new(d[3], d[4], d[5]);
            f.state.velocity += Vector3::new(d[6], d[7], d[8]);
            f.bias.gyro += Vector3::new(d[9], d[10], d[11]);
            f.bias.accel += Vector3::new(d[12], d[13], d[14]);
        }
        let (gdim, goff) = (self.layout.dim(), self.frames.len() * FRAME_DOF);
        for (bi, b) in sc.blocks.iter().enumerate() {
            let hll = b.hll * (1.0 + lambda) + 1e-9;
            let mut rhs = b.gl;
            for &(s, v) in &sc.hpl[b.start..b.start + b.len] {
                let d = &sc.delta[s * FRAME_DOF..s * FRAME_DOF + 6];
                rhs += v.iter().zip(d).map(|(a, b)| a * b).sum::<f64>();
            }
            if let Some(c) = sc.hlg.get(bi) {
                let d = &sc.delta[goff..goff + gdim];
                rhs += c.iter().zip(d).map(|(a, b)| a * b).sum::<f64>();
            }
            let l = &mut self.landmarks[b.landmark];
            let new = l.rho - rhs / hll;
            // Keep depths positive: a point pushed behind the camera is re-triangulated.
            l.rho = if new > 1e-4 { new } else { f64::NAN };
        }
        if gdim > 0 {
            let mut c = self.calib;
            c.retract(&self.layout, &self.scratch.delta[goff..goff + gdim]);
            self.set_calib(c);
        }
        Some(norm.sqrt())
    }

    /// Levenberg-Marquardt within the iteration and time budget; returns iterations run.
    pub(super) fn optimise(&mut self) -> usize {
        for k in 1..self.frames.len() {
            let bias = self.frames[k - 1].bias;
            let f = &mut self.frames[k];
            if let Some(pre) = f.preint.as_mut()
                && pre.update_bias(&bias).unwrap_or(false)
            {
                f.info = information(pre);
            }
        }
        let start = Instant::now();
        let mut lambda = 1e-4;
        let mut cost = self.linearise(Selection::All);
        let mut iterations = 0;
        let max_iterations = self.params.iterations();
        while iterations < max_iterations {
            iterations += 1;
            // The last iteration only needs the new cost: nothing solves its system (with
            // online calibration the full linearisation also costs its priors).
            let last = iterations == max_iterations && self.layout.dim() == 0;
            self.backup();
            let Some(norm) = self.step(lambda) else {
                self.restore();
                lambda *= 10.0;
                continue;
            };
            let new_cost = if last {
                self.cost()
            } else {
                self.linearise(Selection::All)
            };
            if new_cost.is_finite() && new_cost <= cost {
                let gain = (cost - new_cost) / cost.max(1e-12);
                cost = new_cost;
                lambda = (lambda / 3.0).max(1e-8);
                if norm < 1e-6 || gain < 1e-4 {
                    break;
                }
            } else {
                self.restore();
                lambda *= 10.0;
                if lambda > 1e6 {
                    break;
                }
                if !last {
                    cost = self.linearise(Selection::All);
                }
            }
            if self.params.max_solve_ms > 0.0
                && start.elapsed().as_secs_f64() * 1e3 > self.params.max_solve_ms
            {
                break;
            }
        }
        iterations
    }

    /// Marginal variances of the newest frame's rotation, position and velocity, from the
    /// last linearisation's system re-factored undamped (it was linearised at most one step
    /// before the final estimate). Never from the solve's damped factorisation: LM adds
    /// `lambda * H_ii` to every diagonal entry, and a frame's position entries (1e9-5e10, from
    /// its 50 ms IMU factors) dwarf the window's information along its rigid translation
    /// (1/sigma^2, about 4e3 after a minute's drift): even `lambda = 1e-5` added about a
    /// thousand times the information the window held along it. Reusing it made the
    /// position sigma sent to PX4 stay near 1 mm while the drift grew to cm, the position NEES
    /// far above its expected value (BENCHMARKS.md, covariance consistency).
    pub(super) fn newest_covariance(&mut self) {
        self.schur(0.0, false);
        let sc = &mut self.scratch;
        let dim = sc.hs.nrows();
        if sc.chol.factor(&sc.hs, dim).is_err() {
            self.newest_cov = [f64::NAN; 9];
            return;
        }
        // The newest frame is followed by the calibration states when there are any.
        let k = FRAME_DOF + self.layout.dim();
        let diag: [f64; FRAME_DOF + MAX_GLOBAL] = self.scratch.chol.trailing_inverse_diagonal(k);
        self.newest_cov.copy_from_slice(&diag[..9]);
    }
}

/// Copies the lower triangle onto the upper one.
pub(super) fn mirror_lower(m: &mut DMatrix<f64>) {
    let n = m.nrows();
    let s = m.as_mut_slice();
    for j in 0..n {
        for i in (j + 1)..n {
            s[i * n + j] = s[j * n + i];
        }
    }
}
/// The landmarks' elimination from the calibration rows of `scratch.hs`, `scratch.gs` (damped as
/// in `schur`): `H_gg -= hlg hlg^T / hll`, `H_gp -= hlg hpl^T / hll`, `g_g -= hlg gl / hll`.
pub(super) fn schur_calib(sc: &mut Scratch, lambda: f64, gdim: usize) {
    let goff = sc.hs.nrows() - gdim;
    sc.calib_rows.clear(goff / FRAME_DOF);
    match gdim {
        1 => schur_calib_fixed::<1>(sc, lambda),
        6 => schur_calib_fixed::<6>(sc, lambda),
        _ => schur_calib_fixed::<MAX_GLOBAL>(sc, lambda),
    }
    sc.calib_rows.add_to(&mut sc.hs, &mut sc.gs, goff, gdim);
}

fn schur_calib_fixed<const G: usize>(sc: &mut Scratch, lambda: f64) {
    let rows = &mut sc.calib_rows;
    for (b, c) in sc.blocks.iter().zip(&sc.hlg) {
        let c = c.fixed_rows::<G>(0);
        let cs = c * (-1.0 / (b.hll * (1.0 + lambda) + 1e-9));
        let mut hgg = rows.hgg.fixed_view_mut::<G, G>(0, 0);
        hgg += cs * c.transpose();
        let mut gg = rows.gg.fixed_rows_mut::<G>(0);
        gg += cs * b.gl;
        for &(slot, v) in &sc.hpl[b.start..b.start + b.len] {
            let mut r = rows.per_slot[slot].fixed_rows_mut::<G>(0);
            r += cs * v.transpose();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DVector;

    use crate::estimator::window::fixture::window;

    /// The last linearisation's whole system, frames then one inverse depth per landmark
    /// block, undamped: `(H, -g)`.
    fn full_system(w: &SlidingWindow) -> (DMatrix<f64>, DVector<f64>) {
        let sc = &w.scratch;
        let np = sc.h.nrows();
        let nl = sc.blocks.len();
        let n = np + nl;
        let mut full = DMatrix::zeros(n, n);
        for r in block_lower(np) {
            for idx in r {
                let (i, j) = (idx % np, idx / np);
                full[(i, j)] = sc.h.as_slice()[idx];
                full[(j, i)] = sc.h.as_slice()[idx];
            }
        }
        let mut rhs = DVector::zeros(n);
        rhs.rows_mut(0, np).copy_from(&(-&sc.g));
        for (k, b) in sc.blocks.iter().enumerate() {
            full[(np + k, np + k)] = b.hll + 1e-9;
            rhs[np + k] = -b.gl;
            for &(s, v) in &sc.hpl[b.start..b.start + b.len] {
                for d in 0..6 {
                    full[(s * FRAME_DOF + d, np + k)] = v[d];
                    full[(np + k, s * FRAME_DOF + d)] = v[d];
                }
            }
        }
        (full, rhs)
    }

    /// The Schur-reduced solve equals the solve of the full system (poses and inverse depths)
    /// assembled densely from the same blocks (to 1e-5: the small window is poorly conditioned,
    /// the two factorisations round differently; an algebra error is off by order one).
    #[test]
    fn schur_step_equals_the_full_solve() {
        let mut w = window();
        w.linearise(Selection::All);
        let (full, rhs) = full_system(&w);
        let sc = &w.scratch;
        let np = sc.h.nrows();
        let x = full.cholesky().expect("positive definite").solve(&rhs);
        let rho0: Vec<f64> = sc
            .blocks
            .iter()
            .map(|b| w.landmarks[b.landmark].rho)
            .collect();
        let blocks = sc.blocks.clone();
        let before: Vec<Vector3<f64>> = w.frames.iter().map(|f| f.state.position).collect();
        w.step(0.0).expect("solvable");
        for (k, f) in w.frames.iter().enumerate() {
            let dp = f.state.position - before[k];
            let want = x.fixed_rows::<3>(k * FRAME_DOF + 3);
            assert!(
                (dp - want).norm() < 1e-5 * want.norm().max(1e-3),
                "frame {k}: {dp} vs {want}"
            );
        }
        for (k, b) in blocks.iter().enumerate() {
            let drho = w.landmarks[b.landmark].rho - rho0[k];
            assert!(
                (drho - x[np + k]).abs() < 1e-5 * x[np + k].abs().max(1e-3),
                "landmark {k}"
            );
        }
    }

    /// The covariance sent to PX4 is the newest frame's block of the undamped `H^-1`, whatever
    /// damping the last step was solved with (the damped factorisation, reused, kept the
    /// position sigma near 1 mm in flights that drifted by cm).
    #[test]
    fn newest_covariance_is_the_undamped_marginal() {
        let mut w = window();
        w.linearise(Selection::All);
        let (full, _) = full_system(&w);
        let cov = full.cholesky().expect("positive definite").inverse();
        let o = (w.frames.len() - 1) * FRAME_DOF;
        for lambda in [1e-4, 1e-2] {
            w.backup();
            w.step(lambda).expect("solvable");
            w.newest_covariance();
            for i in 0..9 {
                let want = cov[(o + i, o + i)];
                let got = w.newest_cov[i];
                assert!(
                    (got - want).abs() < 1e-5 * want,
                    "lambda {lambda}, component {i}: {got:e} vs {want:e}"
                );
            }
            w.restore();
        }
    }
}
