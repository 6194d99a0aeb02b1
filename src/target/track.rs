//! A constant-velocity Kalman filter for the target in the world frame.
//!
//! State `[p, v]` (m, m/s, world z-up); the velocity is driven by white acceleration noise of
//! density `accel_noise` (the discrete `Q` of the continuous white-noise-acceleration model).
//! Measurements are positions with isotropic `measurement_sigma_m`. A measurement whose
//! Mahalanobis distance exceeds `gate_sigma` is rejected (a wrong detection must not drag the
//! track); after `lost_after_s` without an accepted one the track is lost and the next
//! measurement starts a new one.

use nalgebra::{Matrix3, Matrix6, SMatrix, Vector3, Vector6};

use crate::types::TimestampNs;

/// Tuning (see `[target]` in `config.toml`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackParams {
    pub measurement_sigma_m: f64,
    pub accel_noise: f64,
    pub gate_sigma: f64,
    pub lost_after_s: f64,
}

impl TrackParams {
    pub fn from_config(c: &super::TargetConfig) -> Self {
        TrackParams {
            measurement_sigma_m: c.measurement_sigma_m,
            accel_noise: c.accel_noise,
            gate_sigma: c.gate_sigma,
            lost_after_s: c.lost_after_s,
        }
    }
}

/// Initial velocity standard deviation of a new track, m/s.
const INITIAL_SPEED_SIGMA: f64 = 1.0;

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UpdateOutcome {
    /// Started a new track (first measurement, or the old one was lost).
    Started,
    Accepted,
    /// Outside the gate: ignored.
    Rejected,
    /// Older than the filter's time: ignored.
    Stale,
}

/// The tracked target.
#[derive(Debug, Clone)]
pub struct TargetTrack {
    params: TrackParams,
    x: Vector6<f64>,
    p: Matrix6<f64>,
    t_ns: TimestampNs,
    last_update_ns: TimestampNs,
    alive: bool,
    pub updates: u64,
    pub rejected: u64,
}

fn dt_s(a: TimestampNs, b: TimestampNs) -> f64 {
    (b - a) as f64 * 1e-9
}

impl TargetTrack {
    pub fn new(params: TrackParams) -> Self {
        TargetTrack {
            params,
            x: Vector6::zeros(),
            p: Matrix6::identity(),
            t_ns: 0,
            last_update_ns: 0,
            alive: false,
            updates: 0,
            rejected: 0,
        }
    }

    /// Whether a track exists and was updated within `lost_after_s` of `now_ns`.
    pub fn is_tracking(&self, now_ns: TimestampNs) -> bool {
        self.alive && dt_s(self.last_update_ns, now_ns) <= self.params.lost_after_s
    }

    /// Moves the state to `t_ns` (no-op for an earlier time).
    pub fn predict(&mut self, t_ns: TimestampNs) {
        let dt = dt_s(self.t_ns, t_ns);
        if !self.alive || dt <= 0.0 {
            return;
        }
        let mut f = Matrix6::identity();
        f.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(Matrix3::identity() * dt));
        let q = self.params.accel_noise.powi(2);
        let (q11, q12, q22) = (q * dt.powi(3) / 3.0, q * dt.powi(2) / 2.0, q * dt);
        let mut qm = Matrix6::zeros();
        for i in 0..3 {
            qm[(i, i)] = q11;
            qm[(i, i + 3)] = q12;
            qm[(i + 3, i)] = q12;
            qm[(i + 3, i + 3)] = q22;
        }
        self.x = f * self.x;
        self.p = f * self.p * f.transpose() + qm;
        self.t_ns = t_ns;
    }

    /// Takes a localised position measured at `t_ns`.
    pub fn update(&mut self, t_ns: TimestampNs, z: &Vector3<f64>) -> UpdateOutcome {
        if !z.iter().all(|v| v.is_finite()) {
            self.rejected += 1;
            return UpdateOutcome::Rejected;
        }
        let r = self.params.measurement_sigma_m.powi(2);
        if !self.is_tracking(t_ns) {
            self.x = Vector6::new(z.x, z.y, z.z, 0.0, 0.0, 0.0);
            self.p = Matrix6::from_diagonal(&Vector6::new(
                r,
                r,
                r,
                INITIAL_SPEED_SIGMA.powi(2),
                INITIAL_SPEED_SIGMA.powi(2),
                INITIAL_SPEED_SIGMA.powi(2),
            ));
            self.t_ns = t_ns;
            self.last_update_ns = t_ns;
            self.alive = true;
            self.updates += 1;
            return UpdateOutcome::Started;
        }
        if t_ns < self.t_ns {
            return UpdateOutcome::Stale;
        }
        self.predict(t_ns);
        let h = SMatrix::<f64, 3, 6>::from_fn(|i, j| if i == j { 1.0 } else { 0.0 });
        let y = z - self.x.fixed_rows::<3>(0);
        let s = self.p.fixed_view::<3, 3>(0, 0) + Matrix3::identity() * r;
        let Some(s_inv) = s.try_inverse() else {
            self.rejected += 1;
            return UpdateOutcome::Rejected;
        };
        let d2 = (y.transpose() * s_inv * y)[(0, 0)];
        if d2 > self.params.gate_sigma.powi(2) {
            self.rejected += 1;
            return UpdateOutcome::Rejected;
        }
        let k = self.p * h.transpose() * s_inv;
        self.x += k * y;
        let i_kh = Matrix6::identity() - k * h;
        // Joseph form keeps P symmetric positive definite.
        self.p = i_kh * self.p * i_kh.transpose() + k * (Matrix3::identity() * r) * k.transpose();
        self.last_update_ns = t_ns;
        self.updates += 1;
        UpdateOutcome::Accepted
    }

    /// Position and velocity predicted to `t_ns` (without changing the filter), while tracking.
    pub fn state_at(&self, t_ns: TimestampNs) -> Option<(Vector3<f64>, Vector3<f64>)> {
        if !self.is_tracking(t_ns) {
            return None;
        }
        let dt = dt_s(self.t_ns, t_ns).max(0.0);
        let p = self.x.fixed_rows::<3>(0) + self.x.fixed_rows::<3>(3) * dt;
        Some((p, self.x.fixed_rows::<3>(3).into()))
    }

    /// Position standard deviations (m) at the filter's time.
    pub fn position_sigma(&self) -> Vector3<f64> {
        Vector3::new(self.p[(0, 0)], self.p[(1, 1)], self.p[(2, 2)]).map(f64::sqrt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn params() -> TrackParams {
        TrackParams {
            measurement_sigma_m: 0.1,
            accel_noise: 0.1,
            gate_sigma: 4.0,
            lost_after_s: 1.0,
        }
    }

    #[test]
    fn tracks_a_walking_target_and_rejects_outliers() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let n = Normal::new(0.0, 0.1).unwrap();
        let mut t = TargetTrack::new(params());
        let v = Vector3::new(0.4, -0.2, 0.0);
        let p0 = Vector3::new(1.0, 2.0, 0.6);
        let step = 100_000_000; // 10 Hz
        for k in 0..100i64 {
            let ts = k * step;
            let truth = p0 + v * (ts as f64 * 1e-9);
            let z = truth + Vector3::from_fn(|_, _| n.sample(&mut rng));
            let out = t.update(ts, &z);
            assert_ne!(out, UpdateOutcome::Rejected, "k = {k}");
            if k == 50 {
                // A wrong detection 3 m away.
                assert_eq!(
                    t.update(ts + 1, &(truth + Vector3::x() * 3.0)),
                    UpdateOutcome::Rejected
                );
            }
        }
        let ts = 99 * step;
        let (p, vel) = t.state_at(ts).unwrap();
        let truth = p0 + v * (ts as f64 * 1e-9);
        assert!((p - truth).norm() < 0.1, "{p} vs {truth}");
        assert!((vel - v).norm() < 0.15, "{vel}");
        // Prediction ahead follows the velocity.
        let (p2, _) = t.state_at(ts + 500_000_000).unwrap();
        assert!((p2 - (truth + v * 0.5)).norm() < 0.2);
        assert_eq!(t.rejected, 1);
    }

    #[test]
    fn lost_after_the_timeout_then_restarts() {
        let mut t = TargetTrack::new(params());
        assert!(t.state_at(0).is_none());
        assert_eq!(
            t.update(0, &Vector3::new(1.0, 1.0, 0.0)),
            UpdateOutcome::Started
        );
        assert!(t.is_tracking(900_000_000));
        assert!(!t.is_tracking(1_100_000_000));
        assert!(t.state_at(1_100_000_000).is_none());
        // Far away but the old track is lost: a new one starts there.
        assert_eq!(
            t.update(2_000_000_000, &Vector3::new(9.0, 1.0, 0.0)),
            UpdateOutcome::Started
        );
        assert!((t.state_at(2_000_000_000).unwrap().0.x - 9.0).abs() < 1e-12);
        assert_eq!(
            t.update(2_100_000_000, &Vector3::new(f64::NAN, 0.0, 0.0)),
            UpdateOutcome::Rejected
        );
        assert_eq!(
            t.update(1_000, &Vector3::new(9.0, 1.0, 0.0)),
            UpdateOutcome::Stale
        );
    }
}
