//! The online calibration's global states in the linear system: their rows accumulated per
//! window slot and added once, the marginalisation prior's calibration block, and the
//! landmarks' elimination from them (fixed-size code for each layout).

use nalgebra::{DMatrix, DVector, SMatrix};

use crate::estimator::online_calib::{GlobalJacobian, GlobalVector, MAX_GLOBAL};
use crate::estimator::prior::{FRAME_DOF, Prior};
use crate::estimator::reprojection::ReprojectionLinearisation;

use super::state::Frame;

/// See [`Scratch::calib_rows`].
#[derive(Default)]
pub(super) struct CalibRows {
    pub(super) per_slot: Vec<GlobalPose>,
    pub(super) hgg: SMatrix<f64, MAX_GLOBAL, MAX_GLOBAL>,
    pub(super) gg: GlobalVector,
}

/// A calibration-pose coupling block (rows: the global states; columns: `[dtheta, dp]`).
pub(super) type GlobalPose = SMatrix<f64, MAX_GLOBAL, 6>;

impl CalibRows {
    pub(super) fn clear(&mut self, slots: usize) {
        self.per_slot.clear();
        self.per_slot.resize(slots, GlobalPose::zeros());
        self.hgg = SMatrix::zeros();
        self.gg = GlobalVector::zeros();
    }

    /// Adds the rows into the lower triangle of `h` and into `g` at `goff`.
    pub(super) fn add_to(
        &self,
        h: &mut DMatrix<f64>,
        g: &mut DVector<f64>,
        goff: usize,
        gdim: usize,
    ) {
        // Only the lower triangle goes in (`mirror_lower` completes `h`).
        for i in 0..gdim {
            g[goff + i] += self.gg[i];
            for k in 0..=i {
                h[(goff + i, goff + k)] += self.hgg[(i, k)];
            }
        }
        for (slot, b) in self.per_slot.iter().enumerate() {
            for c in 0..6 {
                for i in 0..gdim {
                    h[(goff + i, slot * FRAME_DOF + c)] += b[(i, c)];
                }
            }
        }
    }
}

/// The marginalisation prior's calibration rows: its global block and its coupling to the
/// frames (the lower triangle; `mirror_lower` completes it), and the gradient's global part.
pub(super) fn add_prior_calib(
    prior: &Prior,
    grad: &DVector<f64>,
    frames: &[Frame],
    h: &mut DMatrix<f64>,
    g: &mut DVector<f64>,
    goff: usize,
) {
    let (cd, pk) = (prior.calib_dim(), prior.frames.len() * FRAME_DOF);
    let mut hb = h.view_mut((goff, goff), (cd, cd));
    hb += prior.h.view((pk, pk), (cd, cd));
    let mut gb = g.rows_mut(goff, cd);
    gb += grad.rows(pk, cd);
    for (bi, &fi) in prior.frames.iter().enumerate() {
        let si = frames
            .binary_search_by_key(&fi, |f| f.seq)
            .expect("window frame");
        let mut hb = h.view_mut((goff, si * FRAME_DOF), (cd, FRAME_DOF));
        hb += prior.h.view((pk, bi * FRAME_DOF), (cd, FRAME_DOF));
    }
}

/// One visual residual's calibration terms, weighted by the robust loss's `w`, into `rows`: the global
/// block, its coupling to the anchor and observing frames' poses (`poses`: their slots; `None`
/// in the anchor frame), the gradient; and the landmark's coupling `hlg`. `jg` holds `gdim`
/// columns (1, 6 or 7: fixed-size code for each).
pub(super) fn accumulate_calib(
    rows: &mut CalibRows,
    (jg, gdim): (&GlobalJacobian, usize),
    w: f64,
    lin: &ReprojectionLinearisation,
    poses: Option<(usize, usize)>,
    hlg: &mut GlobalVector,
) {
    match gdim {
        1 => accumulate_fixed::<1>(rows, jg, w, lin, poses, hlg),
        6 => accumulate_fixed::<6>(rows, jg, w, lin, poses, hlg),
        _ => accumulate_fixed::<MAX_GLOBAL>(rows, jg, w, lin, poses, hlg),
    }
}

fn accumulate_fixed<const G: usize>(
    rows: &mut CalibRows,
    jg: &GlobalJacobian,
    w: f64,
    lin: &ReprojectionLinearisation,
    poses: Option<(usize, usize)>,
    hlg: &mut GlobalVector,
) {
    let j = jg.fixed_columns::<G>(0);
    let wjt = j.transpose() * w;
    let mut hgg = rows.hgg.fixed_view_mut::<G, G>(0, 0);
    hgg += wjt * j;
    let mut gg = rows.gg.fixed_rows_mut::<G>(0);
    gg += wjt * lin.residual;
    let mut hl = hlg.fixed_rows_mut::<G>(0);
    hl += wjt * lin.d_rho;
    if let Some((a, t)) = poses {
        let mut ra = rows.per_slot[a].fixed_rows_mut::<G>(0);
        ra += wjt * lin.d_anchor;
        let mut rt = rows.per_slot[t].fixed_rows_mut::<G>(0);
        rt += wjt * lin.d_target;
    }
}
