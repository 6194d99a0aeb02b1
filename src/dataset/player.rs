//! Replays a sequence as one time-ordered stream of IMU samples and camera frames.
//!
//! This is the stand-in for live sensors: the same consumer code runs on a replay and on a robot.
//! Ordering rule: an IMU sample and a frame with the same timestamp come IMU first, so a frame
//! always finds the IMU data up to its own time already delivered. Decoding errors are yielded
//! as `Err` items and the stream goes on, so a live consumer can log the bad frame and continue.

use std::time::{Duration, Instant};

use image::GrayImage;

use super::DatasetError;
use super::euroc::{EurocSequence, load_image};
use crate::types::{ImuSample, TimestampNs};

/// How to replay.
#[derive(Debug, Clone, Copy)]
pub struct PlayerOptions {
    /// Playback speed relative to the recording: 1.0 = real time, 2.0 = twice as fast,
    /// 0.0 = as fast as possible (no sleeping).
    pub speed: f64,
    /// Deliver stereo pairs when the sequence has them; otherwise cam0 alone.
    pub stereo: bool,
    /// Decode the PNGs (false delivers frames with empty images, for timing-only consumers).
    pub load_images: bool,
}

impl Default for PlayerOptions {
    fn default() -> Self {
        PlayerOptions {
            speed: 0.0,
            stereo: true,
            load_images: true,
        }
    }
}

/// A camera frame: cam0, and cam1 when replaying stereo.
#[derive(Debug, Clone)]
pub struct Frame {
    pub t_ns: TimestampNs,
    /// Position of this frame in the replayed frame list.
    pub index: usize,
    pub cam0: GrayImage,
    pub cam1: Option<GrayImage>,
}

/// One replayed item.
#[derive(Debug, Clone)]
pub enum Event {
    Imu(ImuSample),
    Frame(Frame),
}

impl Event {
    pub fn t_ns(&self) -> TimestampNs {
        match self {
            Event::Imu(s) => s.t_ns,
            Event::Frame(f) => f.t_ns,
        }
    }
}

/// Iterator over a sequence's events in time order.
pub struct Player<'a> {
    seq: &'a EurocSequence,
    opts: PlayerOptions,
    /// (cam0 frame index, optional cam1 frame index) per replayed frame.
    frames: Vec<(usize, Option<usize>)>,
    next_frame: usize,
    next_imu: usize,
    clock: Option<(Instant, TimestampNs)>,
}

impl<'a> Player<'a> {
    pub fn new(seq: &'a EurocSequence, opts: PlayerOptions) -> Self {
        let frames = if opts.stereo && !seq.stereo_pairs.is_empty() {
            seq.stereo_pairs
                .iter()
                .map(|p| (p.left, Some(p.right)))
                .collect()
        } else {
            (0..seq.cam0.as_ref().map_or(0, |c| c.frames.len()))
                .map(|i| (i, None))
                .collect()
        };
        Player {
            seq,
            opts,
            frames,
            next_frame: 0,
            next_imu: 0,
            clock: None,
        }
    }

    /// Number of frames this player will deliver.
    pub fn frame_count(&self) -> usize {
        self.frames.len()
    }

    fn frame_time(&self, k: usize) -> Option<TimestampNs> {
        let (l, _) = *self.frames.get(k)?;
        Some(self.seq.cam0.as_ref()?.frames[l].t_ns)
    }

    fn pace(&mut self, t: TimestampNs) {
        if self.opts.speed <= 0.0 {
            return;
        }
        let (start, t0) = *self.clock.get_or_insert((Instant::now(), t));
        let due =
            start + Duration::from_secs_f64(((t - t0).max(0) as f64 * 1e-9) / self.opts.speed);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
    }

    fn load_frame(&self, k: usize) -> Result<Frame, DatasetError> {
        let (l, r) = self.frames[k];
        let cam0 = self.seq.cam0.as_ref().expect("frames exist only with cam0");
        let row = &cam0.frames[l];
        let load = |path, calib| {
            if self.opts.load_images {
                load_image(path, Some(calib))
            } else {
                Ok(GrayImage::new(0, 0))
            }
        };
        let left = load(&row.path, &cam0.calib)?;
        let right = match (r, self.seq.cam1.as_ref()) {
            (Some(r), Some(cam1)) => Some(load(&cam1.frames[r].path, &cam1.calib)?),
            _ => None,
        };
        Ok(Frame {
            t_ns: row.t_ns,
            index: k,
            cam0: left,
            cam1: right,
        })
    }
}

impl Iterator for Player<'_> {
    type Item = Result<Event, DatasetError>;

    fn next(&mut self) -> Option<Self::Item> {
        let imu = self
            .seq
            .imu
            .as_ref()
            .and_then(|i| i.samples.get(self.next_imu));
        let frame_t = self.frame_time(self.next_frame);
        let take_imu = match (imu, frame_t) {
            (Some(s), Some(tf)) => s.t_ns <= tf,
            (Some(_), None) => true,
            (None, Some(_)) => false,
            (None, None) => return None,
        };
        if take_imu {
            let s = *imu.expect("checked above");
            self.next_imu += 1;
            self.pace(s.t_ns);
            Some(Ok(Event::Imu(s)))
        } else {
            let k = self.next_frame;
            self.next_frame += 1;
            self.pace(frame_t.expect("checked above"));
            Some(self.load_frame(k).map(Event::Frame))
        }
    }
}
