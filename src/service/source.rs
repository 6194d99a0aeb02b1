//! Where the pipeline's sensor data comes from. The ingest thread only knows [`Source`]: the
//! live cameras ([`LiveCameras`], `crate::camera`) deliver [`Event::Frame`]s stamped on our
//! clock just as the replays do ([`EurocReplay`] on the recording's clock,
//! [`super::looped::LoopedReplay`] looped and/or frames-only live on ours), and the pipeline
//! does not change. The IMU comes either from the same source (the
//! EuRoC replay) or, with `[source] imu = "mavlink"`, from the autopilot link
//! (`link::highres_imu`), which feeds the same IMU queue from the MAVLink receive thread.

use crate::camera::Rig;
use crate::dataset::player::Frame;
use crate::dataset::{EurocSequence, Event, Player, PlayerOptions};

/// A sensor source that pushes events in time order (IMU before a frame of the same time) at
/// their real pace, until it ends, `stopped()` turns true or `sink` returns false.
pub trait Source: Send {
    /// Delivers events until the end of the source or a stop. Problems with single items (an
    /// undecodable image) are logged and skipped. Waits longer than 100 ms check `stopped`.
    fn run(self: Box<Self>, stopped: &dyn Fn() -> bool, sink: &mut dyn FnMut(Event) -> bool);
    /// For logs.
    fn describe(&self) -> String;
}

/// Replay of an EuRoC ASL folder at `speed` x wall clock (the stand-in for live sensors), on
/// the recording's clock.
pub struct EurocReplay {
    pub seq: EurocSequence,
    pub speed: f64,
    /// Deliver cam1 with cam0 (stereo pairs).
    pub stereo: bool,
}

impl Source for EurocReplay {
    fn run(self: Box<Self>, _stopped: &dyn Fn() -> bool, sink: &mut dyn FnMut(Event) -> bool) {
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

/// Live cameras (`[source] kind = "camera"`): the rig's frames on CLOCK_MONOTONIC, cam1 only
/// when the run is stereo. A lost or stalled camera is reopened inside the rig; until it is
/// back no frames come, and the health check sees that.
pub struct LiveCameras {
    pub rig: Rig,
    pub stereo: bool,
}

impl Source for LiveCameras {
    fn run(self: Box<Self>, stopped: &dyn Fn() -> bool, sink: &mut dyn FnMut(Event) -> bool) {
        let stereo = self.stereo;
        let mut index = 0;
        self.rig.run(stopped, &mut |f| {
            let frame = Frame {
                t_ns: f.t_ns,
                index,
                cam0: f.cam0,
                cam1: f.cam1.filter(|_| stereo),
            };
            index += 1;
            sink(Event::Frame(frame))
        });
    }

    fn describe(&self) -> String {
        self.rig.describe()
    }
}
