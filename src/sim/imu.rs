//! Synthetic IMU from exact motion: specific force `R_w_b^T (a - g)` and body rate, plus the
//! continuous-time noise model of `imu0/sensor.yaml`, discretised at the sample period `dt`:
//! white noise sigma_d = sigma_c / sqrt(dt), bias random walk step sigma_c * sqrt(dt).

use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::motion::MotionState;
use crate::calib::ImuCalibration;
use crate::types::GRAVITY;

/// Generates one IMU sample per call, carrying the bias random walk.
pub struct ImuSynth {
    rng: ChaCha8Rng,
    noise: Option<ImuCalibration>,
    pub gyro_bias: Vector3<f64>,
    pub accel_bias: Vector3<f64>,
    dt: f64,
}

fn gaussian3(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    Vector3::new(
        StandardNormal.sample(rng),
        StandardNormal.sample(rng),
        StandardNormal.sample(rng),
    )
}

impl ImuSynth {
    /// `noise = None` gives exact, bias-free readings. With noise, the initial biases are drawn
    /// at the scale of a consumer MEMS IMU after turn-on (gyro 0.01 rad/s, accel 0.05 m/s^2).
    pub fn new(seed: u64, rate_hz: f64, noise: Option<ImuCalibration>) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1a2b_3c4d);
        let (gyro_bias, accel_bias) = if noise.is_some() {
            (gaussian3(&mut rng) * 0.01, gaussian3(&mut rng) * 0.05)
        } else {
            (Vector3::zeros(), Vector3::zeros())
        };
        ImuSynth {
            rng,
            noise,
            gyro_bias,
            accel_bias,
            dt: 1.0 / rate_hz,
        }
    }

    /// The exact (noise-free) specific force and body rate of a motion state.
    pub fn ideal(s: &MotionState) -> (Vector3<f64>, Vector3<f64>) {
        let g = Vector3::new(0.0, 0.0, -GRAVITY);
        (
            s.omega_body,
            s.pose.rotation.inverse() * (s.acceleration - g),
        )
    }

    /// The reading at a state: returns (gyro, accel) and then advances the bias walk by one period.
    pub fn measure(&mut self, s: &MotionState) -> (Vector3<f64>, Vector3<f64>) {
        let (w, f) = Self::ideal(s);
        let Some(n) = &self.noise else {
            return (w, f);
        };
        let sq = self.dt.sqrt();
        let gyro = w + self.gyro_bias + gaussian3(&mut self.rng) * (n.gyro_noise_density / sq);
        let accel = f + self.accel_bias + gaussian3(&mut self.rng) * (n.accel_noise_density / sq);
        self.gyro_bias += gaussian3(&mut self.rng) * (n.gyro_random_walk * sq);
        self.accel_bias += gaussian3(&mut self.rng) * (n.accel_random_walk * sq);
        (gyro, accel)
    }
}
