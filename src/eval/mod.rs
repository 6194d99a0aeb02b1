//! Trajectory evaluation that reproduces evo and rpg_trajectory_evaluation to the last digits:
//! nearest-timestamp association, SE(3)/Sim(3) Umeyama and 4-DoF position+yaw alignment,
//! absolute trajectory error (ATE), rotation error and relative pose error (RPE).

pub mod align;
pub mod associate;
pub mod config;
pub mod consistency;
pub mod metrics;
pub mod plot;

use nalgebra::Isometry3;
use serde::Serialize;

pub use align::{AlignMode, Alignment};
pub use associate::associate;
pub use config::EvalConfig;
pub use metrics::{RpeReport, RpeUnit, Stats};

use crate::dataset::Trajectory;
use crate::types::TimestampNs;

/// Why an evaluation could not be done.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(
        "no timestamps of the estimate and the ground truth are within {max_diff_s} s of each other \
         (estimate {est_start:.3}..{est_end:.3} s, ground truth {gt_start:.3}..{gt_end:.3} s); \
         check the time offset or the files"
    )]
    NoPairs {
        max_diff_s: f64,
        est_start: f64,
        est_end: f64,
        gt_start: f64,
        gt_end: f64,
    },
    #[error("{0} is empty")]
    Empty(&'static str),
    #[error("alignment `{mode}` needs at least {needed} matched poses, got {got}")]
    TooFewPairs {
        mode: AlignMode,
        needed: usize,
        got: usize,
    },
    #[error("alignment `{0}` is degenerate: the matched positions do not span enough directions")]
    Degenerate(AlignMode),
}

/// How to compare.
#[derive(Debug, Clone, Copy)]
pub struct EvalOptions {
    pub align: AlignMode,
    /// Maximum timestamp difference for a pair, ns (evo's `--t_max_diff`, default 0.01 s).
    pub max_diff_ns: TimestampNs,
    /// Added to the estimate's timestamps before association, ns (evo's `--t_offset`).
    pub offset_ns: TimestampNs,
    /// Relative pose error over this delta, if wanted.
    pub rpe: Option<(f64, RpeUnit)>,
    /// Pick RPE pairs (delta in metres) along the ground truth instead of the estimate.
    pub rpe_pairs_from_gt: bool,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            align: AlignMode::Se3,
            max_diff_ns: 10_000_000,
            offset_ns: 0,
            rpe: None,
            rpe_pairs_from_gt: false,
        }
    }
}

/// The numbers (what `rpeod eval --json` prints). Metres and degrees.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub pairs: usize,
    pub align: AlignMode,
    pub scale: f64,
    pub ate_rmse_m: f64,
    pub ate_mean_m: f64,
    pub ate_median_m: f64,
    pub ate_std_m: f64,
    pub ate_min_m: f64,
    pub ate_max_m: f64,
    pub rot_rmse_deg: f64,
    pub rot_mean_deg: f64,
    pub rot_max_deg: f64,
    pub rpe: Option<RpeReport>,
    /// The applied alignment `T_gt_est`: rotation as (w, x, y, z), translation in metres.
    pub align_rotation_wxyz: [f64; 4],
    pub align_translation_m: [f64; 3],
    pub gt_poses: usize,
    pub est_poses: usize,
    pub max_diff_s: f64,
    pub offset_s: f64,
    /// Time covered by the matched pairs, seconds.
    pub matched_span_s: f64,
}

/// The report plus the matched, aligned poses (for plots).
#[derive(Debug, Clone)]
pub struct Evaluation {
    pub report: EvalReport,
    pub stamps_ns: Vec<TimestampNs>,
    pub gt: Vec<Isometry3<f64>>,
    pub est_aligned: Vec<Isometry3<f64>>,
    pub ate_errors_m: Vec<f64>,
}

/// Associates, aligns and measures `est` against `gt`.
pub fn evaluate(
    gt: &Trajectory,
    est: &Trajectory,
    opts: &EvalOptions,
) -> Result<Evaluation, EvalError> {
    if gt.is_empty() {
        return Err(EvalError::Empty("the ground truth"));
    }
    if est.is_empty() {
        return Err(EvalError::Empty("the estimate"));
    }
    let pairs = associate(
        &gt.stamps_ns,
        &est.stamps_ns,
        opts.max_diff_ns,
        opts.offset_ns,
    );
    if pairs.is_empty() {
        let s = |t: TimestampNs| t as f64 * 1e-9;
        return Err(EvalError::NoPairs {
            max_diff_s: opts.max_diff_ns as f64 * 1e-9,
            est_start: s(est.stamps_ns[0] + opts.offset_ns),
            est_end: s(*est.stamps_ns.last().unwrap() + opts.offset_ns),
            gt_start: s(gt.stamps_ns[0]),
            gt_end: s(*gt.stamps_ns.last().unwrap()),
        });
    }
    let gt_poses: Vec<_> = pairs.iter().map(|&(g, _)| gt.poses[g]).collect();
    let est_poses: Vec<_> = pairs.iter().map(|&(_, e)| est.poses[e]).collect();
    let stamps_ns: Vec<_> = pairs.iter().map(|&(g, _)| gt.stamps_ns[g]).collect();

    let alignment = Alignment::estimate(opts.align, &gt_poses, &est_poses)?;
    let est_aligned: Vec<_> = est_poses.iter().map(|p| alignment.apply(p)).collect();

    let ate_errors_m: Vec<f64> = gt_poses
        .iter()
        .zip(&est_aligned)
        .map(|(g, e)| (g.translation.vector - e.translation.vector).norm())
        .collect();
    let rot_errors_deg: Vec<f64> = gt_poses
        .iter()
        .zip(&est_aligned)
        .map(|(g, e)| metrics::rotation_angle_deg(&(g.rotation.inverse() * e.rotation)))
        .collect();
    let ate = Stats::of(&ate_errors_m);
    let rot = Stats::of(&rot_errors_deg);
    let rpe = opts.rpe.map(|(delta, unit)| {
        metrics::rpe(&gt_poses, &est_aligned, delta, unit, opts.rpe_pairs_from_gt)
    });
    let q = alignment.rotation.quaternion();
    let t = alignment.translation;
    let report = EvalReport {
        pairs: pairs.len(),
        align: opts.align,
        scale: alignment.scale,
        ate_rmse_m: ate.rmse,
        ate_mean_m: ate.mean,
        ate_median_m: ate.median,
        ate_std_m: ate.std,
        ate_min_m: ate.min,
        ate_max_m: ate.max,
        rot_rmse_deg: rot.rmse,
        rot_mean_deg: rot.mean,
        rot_max_deg: rot.max,
        rpe,
        align_rotation_wxyz: [q.w, q.i, q.j, q.k],
        align_translation_m: [t.x, t.y, t.z],
        gt_poses: gt.len(),
        est_poses: est.len(),
        max_diff_s: opts.max_diff_ns as f64 * 1e-9,
        offset_s: opts.offset_ns as f64 * 1e-9,
        matched_span_s: (stamps_ns[stamps_ns.len() - 1] - stamps_ns[0]) as f64 * 1e-9,
    };
    Ok(Evaluation {
        report,
        stamps_ns,
        gt: gt_poses,
        est_aligned,
        ate_errors_m,
    })
}
