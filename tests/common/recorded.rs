//! A sequence's front-end output, recorded once so that estimator runs can replay identical
//! features and IMU (`benches/estimator`, `tests/estimator_alloc`): what they then measure is the
//! estimator's own work. Included by `#[path]` (the bench is not a test binary).

use rpeod::dataset::EurocSequence;
use rpeod::dataset::player::{Event, Player, PlayerOptions};
use rpeod::estimator::Rig;
use rpeod::frontend::{Tracker, TrackerParams};
use rpeod::measurement::FrameFeatures;
use rpeod::types::ImuSample;

/// One input of the estimator, in the order the sequence delivers them.
pub enum Recorded {
    Imu(ImuSample),
    Frame(FrameFeatures),
}

/// The recorded inputs, whether the front end ran in stereo (cam1 and stereo pairs present),
/// and the rig it tracked with.
pub struct Recording {
    pub inputs: Vec<Recorded>,
    pub stereo: bool,
    pub rig: Rig,
}

impl Recording {
    pub fn frames(&self) -> usize {
        self.inputs
            .iter()
            .filter(|r| matches!(r, Recorded::Frame(_)))
            .count()
    }
}

/// Runs the default front end over `seq` (images decoded, no real-time pacing).
pub fn record_frontend(seq: &EurocSequence) -> Recording {
    let cam0 = &seq.cam0.as_ref().expect("the sequence has cam0").calib;
    let cam1 = seq.cam1.as_ref().map(|c| &c.calib);
    let stereo = cam1.is_some() && !seq.stereo_pairs.is_empty();
    let cam1 = cam1.filter(|_| stereo);
    let params = TrackerParams {
        stereo,
        ..TrackerParams::default()
    };
    let mut tracker = Tracker::new(params, cam0, cam1);
    let player = Player::new(
        seq,
        PlayerOptions {
            speed: 0.0,
            stereo,
            load_images: true,
        },
    );
    let mut inputs = Vec::new();
    let mut ff = FrameFeatures::default();
    for ev in player {
        match ev.expect("sequence event") {
            Event::Imu(s) => inputs.push(Recorded::Imu(s)),
            Event::Frame(f) => {
                let right = f.cam1.as_ref().map(|i| i.as_raw().as_slice());
                tracker
                    .process(f.t_ns, f.cam0.as_raw(), right, &mut ff)
                    .expect("front end");
                inputs.push(Recorded::Frame(ff.clone()));
            }
        }
    }
    Recording {
        inputs,
        stereo,
        rig: Rig::from_calibration(cam0, cam1),
    }
}
