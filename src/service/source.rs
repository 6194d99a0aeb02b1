//! Where the pipeline's sensor data comes from. The ingest thread only knows [`Source`]: a
//! live camera + IMU (V4L2 and MAVLink `HIGHRES_IMU`, say) is another implementation, and the
//! pipeline does not change.

use crate::dataset::{EurocSequence, Event, Player, PlayerOptions};

/// A sensor source that pushes events in time order (IMU before a frame of the same time) at
/// their real pace, until it ends or `sink` returns false (stop).
pub trait Source: Send {
    /// Delivers events until the end of the source or until `sink` returns false. Problems
    /// with single items (an undecodable image) are logged and skipped.
    fn run(self: Box<Self>, sink: &mut dyn FnMut(Event) -> bool);
    /// For logs.
    fn describe(&self) -> String;
}

/// Replay of an EuRoC ASL folder at `speed` x wall clock (the stand-in for live sensors).
pub struct EurocReplay {
    pub seq: EurocSequence,
    pub speed: f64,
    /// Deliver cam1 with cam0 (stereo pairs).
    pub stereo: bool,
}

impl Source for EurocReplay {
    fn run(self: Box<Self>, sink: &mut dyn FnMut(Event) -> bool) {
        let player = Player::new(
            &self.seq,
            PlayerOptions {
                speed: self.speed,
                stereo: self.stereo,
                load_images: true,
            },
        );
        for ev in player {
            match ev {
                Ok(ev) => {
                    if !sink(ev) {
                        return;
                    }
                }
                Err(e) => tracing::warn!("skipped a frame: {e}"),
            }
        }
    }

    fn describe(&self) -> String {
        format!(
            "EuRoC replay of {} at {}x",
            self.seq.root.display(),
            self.speed
        )
    }
}
