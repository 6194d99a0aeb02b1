//! Named scenarios: a room, a flight through it, and the image effects that go with it.

use nalgebra::Vector3;

use super::motion::{Lissajous, Wave};

/// The two world sizes of EuRoC: the Vicon room and the machine hall.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Room {
    /// About 8 x 8 x 4 m.
    Vicon,
    /// About 20 x 20 x 10 m.
    Hall,
}

/// A named scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Scenario {
    /// Vicon room, slow smooth flight (~0.7 m/s).
    ViconEasy,
    /// Vicon room, fast aggressive flight (~2 m/s, large yaw rates).
    ViconFast,
    /// Machine hall, moderate flight (~1.2 m/s).
    HallEasy,
    /// Machine hall, fast flight with motion blur, read noise, vignetting and exposure changes.
    HallHard,
}

impl Scenario {
    pub fn name(&self) -> &'static str {
        match self {
            Scenario::ViconEasy => "vicon-easy",
            Scenario::ViconFast => "vicon-fast",
            Scenario::HallEasy => "hall-easy",
            Scenario::HallHard => "hall-hard",
        }
    }

    pub fn room(&self) -> Room {
        match self {
            Scenario::ViconEasy | Scenario::ViconFast => Room::Vicon,
            Scenario::HallEasy | Scenario::HallHard => Room::Hall,
        }
    }

    /// Image effects are reserved for the hard scenario (as in EuRoC's "difficult" sequences).
    pub fn hard(&self) -> bool {
        matches!(self, Scenario::HallHard)
    }

    /// The flight, centred in the room (world origin = room centre on the floor).
    pub fn motion(&self, duration_s: f64) -> Lissajous {
        let w = |amp: [f64; 3], freq: [f64; 3], phase: [f64; 3]| Wave {
            amp: Vector3::from(amp),
            freq: Vector3::from(freq),
            phase: Vector3::from(phase),
        };
        let (centre, waves, yaw_amp, yaw_freq) = match self {
            Scenario::ViconEasy => (
                [0.0, 0.0, 1.4],
                vec![w([1.8, 1.4, 0.35], [0.31, 0.43, 0.57], [0.0, 0.0, 0.0])],
                0.7,
                0.21,
            ),
            Scenario::ViconFast => (
                [0.0, 0.0, 1.5],
                vec![
                    w([2.0, 1.6, 0.45], [0.75, 0.95, 1.2], [0.0, 0.0, 0.0]),
                    w([0.3, 0.3, 0.1], [2.1, 1.7, 2.5], [0.5, 1.0, 0.2]),
                ],
                1.1,
                0.55,
            ),
            Scenario::HallEasy => (
                [0.0, 0.0, 3.0],
                vec![w([5.0, 4.0, 1.2], [0.19, 0.25, 0.31], [0.0, 0.0, 0.0])],
                0.9,
                0.15,
            ),
            Scenario::HallHard => (
                [0.0, 0.0, 3.5],
                vec![
                    w([5.5, 4.5, 1.6], [0.42, 0.5, 0.6], [0.0, 0.0, 0.0]),
                    w([0.6, 0.6, 0.3], [1.3, 1.1, 1.7], [0.3, 0.8, 0.1]),
                ],
                1.3,
                0.45,
            ),
        };
        Lissajous {
            centre: Vector3::from(centre),
            waves,
            yaw_mean: 0.0,
            yaw_amp,
            yaw_freq,
            rest_s: 1.0,
            ramp_s: 3.0,
            duration_s,
        }
    }
}
