//! A frame of the window: its 15-dof state, the IMU factor that joins it to the previous frame,
//! and the per-frame quantities every stage reads off it (rotations, linearisation points,
//! the factor's information).

use nalgebra::{Matrix3, UnitQuaternion};

use crate::estimator::prior::{LinPoint, Matrix15};
use crate::imu::{ImuBias, NavState, Preintegration};
use crate::types::TimestampNs;

#[derive(Debug, Clone)]
pub(super) struct Frame {
    pub(super) seq: u64,
    pub(super) t_ns: TimestampNs,
    pub(super) state: NavState,
    pub(super) bias: ImuBias,
    /// From the previous frame in the window to this one (`None` for the first frame).
    pub(super) preint: Option<Preintegration>,
    /// Inverse of `preint`'s covariance, cached.
    pub(super) info: Matrix15,
    /// The time offset this frame's time was shifted by (`t_ns` = stamp + this, on the IMU's
    /// clock), ns: its observations are moved by `td - td_ns` (`online_calib`).
    pub(super) td_ns: i64,
    /// With first-estimate Jacobians: the state its factors are linearised at, fixed when the
    /// frame entered a marginalisation prior (the prior's `x0` for it).
    pub(super) fej: Option<LinPoint>,
    /// Taken at rest before the first motion since a start at rest: a zero-velocity factor
    /// holds its velocity (`assemble`, [`super::ZUPT_SIGMA_V`]).
    pub(super) still: bool,
}

impl Frame {
    /// [`Frame::td_ns`] in seconds.
    pub(super) fn td(&self) -> f64 {
        self.td_ns as f64 * 1e-9
    }

    pub(super) fn lin_point(&self) -> LinPoint {
        LinPoint {
            state: self.state,
            bias: self.bias,
        }
    }

    /// Where the factors' Jacobians by this frame are evaluated.
    pub(super) fn jacobian_point(&self) -> LinPoint {
        self.fej.unwrap_or_else(|| self.lin_point())
    }

    /// The state part of [`Frame::jacobian_point`].
    pub(super) fn jacobian_state(&self) -> &NavState {
        self.fej.as_ref().map_or(&self.state, |l| &l.state)
    }
}

/// [`transposed_rotations`] at the frames' Jacobian points ([`Frame::jacobian_point`]).
pub(super) fn jacobian_rotations(frames: &[Frame], out: &mut Vec<Matrix3<f64>>) {
    rotations_of(frames, Frame::jacobian_state, out);
}

/// `R_w_b^T` of every frame, in window order (the visual factors' per-frame rotations).
pub(super) fn transposed_rotations(frames: &[Frame], out: &mut Vec<Matrix3<f64>>) {
    rotations_of(frames, |f| &f.state, out);
}

fn rotations_of(
    frames: &[Frame],
    state: impl Fn(&Frame) -> &NavState,
    out: &mut Vec<Matrix3<f64>>,
) {
    out.clear();
    out.extend(frames.iter().map(|f| {
        state(f)
            .rotation
            .to_rotation_matrix()
            .into_inner()
            .transpose()
    }));
}

/// The linearisation point of window frame `seq`, for the prior (which holds only window frames).
pub(super) fn prior_lin_point(frames: &[Frame], seq: u64) -> LinPoint {
    let s = frames
        .binary_search_by_key(&seq, |f| f.seq)
        .expect("the prior only holds window frames");
    frames[s].lin_point()
}

/// The newest frame's rotation.
pub(super) fn frame_rotation(frames: &[Frame]) -> UnitQuaternion<f64> {
    frames.last().expect("non-empty window").state.rotation
}

/// Inverse of a preintegration's 15x15 covariance (symmetrised; a tiny ridge keeps it
/// invertible when a bias random walk is configured as 0).
pub(super) fn information(pre: &Preintegration) -> Matrix15 {
    let c = pre.covariance();
    let sym = (c + c.transpose()) * 0.5 + Matrix15::identity() * 1e-15;
    match sym.cholesky() {
        Some(ch) => ch.inverse(),
        None => Matrix15::identity(),
    }
}
