//! IMU-rate state propagation for the flight controller's output.
//!
//! The estimator publishes a state at keyframe rate and with latency; the controller needs pose
//! and velocity at IMU rate, now. [`ImuPropagator`] dead-reckons from the latest estimate with
//! the same discrete rules as preintegration (midpoint rate on SO(3), trapezoid velocity,
//! position exact for linear acceleration), directly in the world frame, so propagating a window
//! lands where [`super::Preintegration::predict`] does.
//!
//! Use: [`ImuPropagator::reset`] with each new estimate (state at `t`, bias), then replay the
//! buffered samples after `t` and keep pushing new ones; each sample later than the state returns
//! the propagated state at that sample's time. The state's own time is usually between two
//! samples: the first step starts from the reading interpolated to it.

use super::window::{check_sample, interpolate, span_s};
use super::{ImuBias, ImuError, NavState};
use crate::geometry::so3;
use crate::types::{ImuSample, TimestampNs};
use nalgebra::{UnitQuaternion, Vector3};

/// One propagated output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PropagatedState {
    pub t_ns: TimestampNs,
    pub state: NavState,
    /// Bias-corrected body rate, rad/s (body frame).
    pub angular_velocity: Vector3<f64>,
}

/// Dead-reckons a [`NavState`] forward through IMU samples.
#[derive(Debug, Clone)]
pub struct ImuPropagator {
    gravity: Vector3<f64>,
    bias: ImuBias,
    t_ns: TimestampNs,
    state: NavState,
    last: Option<ImuSample>,
    pushed: usize,
}

impl ImuPropagator {
    /// Starts from `state` at `t_ns` with `bias`; `gravity` in the world frame (usually
    /// `(0, 0, -GRAVITY)`).
    pub fn new(
        t_ns: TimestampNs,
        state: NavState,
        bias: ImuBias,
        gravity: Vector3<f64>,
    ) -> Result<Self, ImuError> {
        if !bias.is_finite() {
            return Err(ImuError::NonFiniteBias);
        }
        if let Some(value) = gravity.iter().copied().find(|x| !x.is_finite()) {
            return Err(ImuError::InvalidParameter {
                name: "gravity",
                value,
                why: "must be finite",
            });
        }
        Ok(ImuPropagator {
            gravity,
            bias,
            t_ns,
            state,
            last: None,
            pushed: 0,
        })
    }

    /// Restarts from a new estimate. The last pushed sample is kept when it is not later than
    /// `t_ns`, so the next step interpolates from it; replay the samples after `t_ns`.
    pub fn reset(
        &mut self,
        t_ns: TimestampNs,
        state: NavState,
        bias: ImuBias,
    ) -> Result<(), ImuError> {
        if !bias.is_finite() {
            return Err(ImuError::NonFiniteBias);
        }
        self.t_ns = t_ns;
        self.state = state;
        self.bias = bias;
        if self.last.is_some_and(|l| l.t_ns > t_ns) {
            self.last = None;
        }
        Ok(())
    }

    pub fn t_ns(&self) -> TimestampNs {
        self.t_ns
    }

    pub fn state(&self) -> &NavState {
        &self.state
    }

    /// Feeds one sample. Samples must be finite and strictly increasing across pushes (since the
    /// last [`ImuPropagator::reset`] that dropped the previous sample). A sample not later than
    /// the state's time only serves to interpolate the next step and returns `None`.
    pub fn push(&mut self, s: &ImuSample) -> Result<Option<PropagatedState>, ImuError> {
        check_sample(self.pushed, s, self.last.map(|l| l.t_ns))?;
        self.pushed += 1;
        if s.t_ns <= self.t_ns {
            self.last = Some(*s);
            return Ok(None);
        }
        // Start of the step at the state's time: interpolated, or held from `s` if nothing
        // earlier is known.
        let a = match &self.last {
            Some(l) => interpolate(l, s, self.t_ns),
            None => ImuSample {
                t_ns: self.t_ns,
                ..*s
            },
        };
        let dt = span_s(self.t_ns, s.t_ns);
        let (bg, ba, g) = (self.bias.gyro, self.bias.accel, self.gravity);
        let r0 = self.state.rotation;
        let r1 = r0 * so3::exp(&(((a.gyro + s.gyro) * 0.5 - bg) * dt));
        let acc0 = r0 * (a.accel - ba) + g;
        let acc1 = r1 * (s.accel - ba) + g;
        let st = &mut self.state;
        st.position += st.velocity * dt + acc0 * (dt * dt / 3.0) + acc1 * (dt * dt / 6.0);
        st.velocity += (acc0 + acc1) * (0.5 * dt);
        st.rotation = UnitQuaternion::new_normalize(r1.into_inner());
        self.t_ns = s.t_ns;
        self.last = Some(*s);
        Ok(Some(PropagatedState {
            t_ns: s.t_ns,
            state: *st,
            angular_velocity: s.gyro - bg,
        }))
    }
}
