//! Where the pipeline's sensor data comes from. The ingest thread only knows [`Source`]: the
//! live cameras ([`LiveCameras`], `crate::camera`) deliver [`Event::Frame`]s stamped on our
//! clock just as the replays do, and the pipeline does not change. The IMU comes either from the same source (the
//! EuRoC replay) or, with `[source] imu = "mavlink"`, from the autopilot link
//! (`link::highres_imu`), which feeds the same IMU queue from the MAVLink receive thread.

use std::time::Duration;

use crate::camera::Rig;
use crate::dataset::player::Frame;
use crate::dataset::{EurocSequence, Event, Player, PlayerOptions};
use crate::link::clock::monotonic_ns;
use crate::types::TimestampNs;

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

/// The frames of an EuRoC folder replayed as a live camera, in real time, stamped on OUR
/// clock (CLOCK_MONOTONIC): the recording's first cam0 frame is due at `start_ns` and every
/// frame `t - t_first` later; its timestamp is that due time, as a camera driver stamps the
/// exposure. The folder's IMU is not replayed (the IMU comes from the autopilot).
pub struct ReplayCamera {
    pub seq: EurocSequence,
    pub stereo: bool,
    /// When the first cam0 frame is due, our clock, ns.
    pub start_ns: TimestampNs,
}

impl ReplayCamera {
    /// A camera-only replay of `seq` (its IMU samples are dropped here, never replayed).
    pub fn new(mut seq: EurocSequence, stereo: bool, start_ns: TimestampNs) -> Self {
        seq.imu = None;
        ReplayCamera {
            seq,
            stereo,
            start_ns,
        }
    }

    /// Our clock minus the recording's, ns: `t_ours = t_recorded + shift`.
    pub fn shift_ns(&self) -> TimestampNs {
        self.start_ns - first_frame_ns(&self.seq).unwrap_or(0)
    }
}

/// The first cam0 timestamp of a sequence (the replay's anchor).
pub fn first_frame_ns(seq: &EurocSequence) -> Option<TimestampNs> {
    seq.cam0.as_ref()?.frames.first().map(|f| f.t_ns)
}

/// Sleeps until our clock reaches `due_ns`, in steps of at most 100 ms; false when stopped.
fn sleep_until(due_ns: TimestampNs, stopped: &dyn Fn() -> bool) -> bool {
    loop {
        if stopped() {
            return false;
        }
        let left = due_ns - monotonic_ns();
        if left <= 0 {
            return true;
        }
        std::thread::sleep(Duration::from_nanos(left.min(100_000_000) as u64));
    }
}

impl Source for ReplayCamera {
    fn run(self: Box<Self>, stopped: &dyn Fn() -> bool, sink: &mut dyn FnMut(Event) -> bool) {
        let shift = self.shift_ns();
        let late = monotonic_ns() - self.start_ns;
        if late > 1_000_000_000 {
            tracing::warn!(
                "replayed camera: its start is {:.1} s in the past; the first frames go out at once",
                late as f64 * 1e-9
            );
        }
        // Pacing is ours (speed 0 = no sleeping in the player); images decode before the wait.
        let player = Player::new(
            &self.seq,
            PlayerOptions {
                speed: 0.0,
                stereo: self.stereo,
                load_images: true,
            },
        );
        for ev in player {
            match ev {
                Ok(Event::Frame(mut f)) => {
                    f.t_ns += shift;
                    if !sleep_until(f.t_ns, stopped) || !sink(Event::Frame(f)) {
                        return;
                    }
                }
                Ok(Event::Imu(_)) => {}
                Err(e) => tracing::warn!("skipped a frame: {e}"),
            }
        }
    }

    fn describe(&self) -> String {
        format!(
            "camera replay of {} in real time on CLOCK_MONOTONIC (first frame at {} ns)",
            self.seq.root.display(),
            self.start_ns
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
