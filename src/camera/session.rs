//! One `rpeod record` run: the rig's frames, PX4's IMU and the depth stream into one
//! [`Recorder`], until the caller says stop (SIGTERM, SIGINT) or the frames span `--duration`
//! (counted on the frames' own stamps from the first one written: the time the devices take to
//! open, a `gst:` base time in the future and the wait for PX4's first IMU sample are not part
//! of it).
//!
//! The IMU and depth come from their own threads through channels and are written whenever a
//! camera frame is (and once more at the end), so the writer has one owner and every CSV is
//! flushed by [`Recorder::finish`] on every way out: a stop never leaves half a row.
//!
//! With an IMU the folder starts at the first IMU sample: frames before it (the autopilot not
//! yet answering TIMESYNC) are counted and not written, so the recording is one whose IMU
//! covers its frames.

use std::time::{Duration, Instant};

use crossbeam_channel::Receiver;

use super::depth::{DepthCapture, DepthStats};
use super::record::{RecordSummary, Recorder};
use super::rig::{Rig, RigStats};
use crate::dataset::DatasetError;
use crate::link::imu_capture::{ImuCapture, ImuCaptureStats};

/// What `rpeod record` reports at the end.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SessionReport {
    #[serde(flatten)]
    pub summary: RecordSummary,
    /// Rig frames not written because no IMU sample had come yet.
    pub frames_before_imu: u64,
    pub unpaired: u64,
    pub undecodable: u64,
    pub reopens: u64,
    pub imu: Option<ImuCaptureStats>,
    pub depth: Option<DepthStats>,
}

/// Where the run stands, for the progress line.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub elapsed_s: f64,
    pub frames: u64,
    pub imu_samples: u64,
    pub depth_frames: u64,
    pub unpaired: u64,
    pub reopens: u64,
}

impl std::fmt::Display for Progress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:.0} s: {} frames, {} IMU, {} depth, {} unpaired, {} reopenings",
            self.elapsed_s,
            self.frames,
            self.imu_samples,
            self.depth_frames,
            self.unpaired,
            self.reopens
        )
    }
}

/// Records until `stopped()` or until a frame comes `limit` after the first frame written (not
/// written itself: 5 s at 20 Hz is 100 frames); `progress` is called about once a second. An
/// I/O error ends the run (the folder is still flushed) and is returned.
pub fn record(
    mut rec: Recorder,
    rig: Rig,
    mut imu: Option<ImuCapture>,
    mut depth: Option<DepthCapture>,
    limit: Option<Duration>,
    stopped: &dyn Fn() -> bool,
    progress: &mut dyn FnMut(&Progress),
) -> Result<SessionReport, DatasetError> {
    let limit_ns = limit.map(|l| l.as_nanos().min(i64::MAX as u128) as i64);
    let mut first_ns = None;
    let stats = rig.stats();
    let t0 = Instant::now();
    let mut last_progress = Instant::now();
    let mut error = None;
    let mut before_imu = 0;
    let imu_rx = imu.as_ref().map(|c| c.samples().clone());
    let depth_rx = depth.as_ref().map(|d| d.frames().clone());
    rig.run(stopped, &mut |f| {
        let r = (|| {
            drain(&mut rec, imu_rx.as_ref(), depth_rx.as_ref())?;
            if imu_rx.is_some() && rec.imu_samples() == 0 {
                before_imu += 1;
                return Ok(true);
            }
            let first = *first_ns.get_or_insert(f.t_ns);
            if limit_ns.is_some_and(|l| f.t_ns - first >= l) {
                return Ok(false);
            }
            rec.write(&f).map(|()| true)
        })();
        match r {
            Ok(true) => {}
            Ok(false) => return false,
            Err(e) => {
                error = Some(e);
                return false;
            }
        }
        if last_progress.elapsed() >= Duration::from_secs(1) {
            last_progress = Instant::now();
            progress(&Progress {
                elapsed_s: t0.elapsed().as_secs_f64(),
                frames: rec.frames(),
                imu_samples: rec.imu_samples(),
                depth_frames: rec.depth_frames(),
                unpaired: RigStats::get(&stats.unpaired),
                reopens: RigStats::get(&stats.reopens),
            });
        }
        true
    });
    // What the threads still hold: their last samples, then the flush.
    if let Some(c) = imu.as_mut() {
        c.stop();
    }
    if let Some(d) = depth.as_mut() {
        d.stop();
    }
    if error.is_none() {
        if let Err(e) = drain(&mut rec, imu_rx.as_ref(), depth_rx.as_ref()) {
            error = Some(e);
        }
    }
    let summary = rec.finish()?;
    if let Some(e) = error {
        return Err(e);
    }
    Ok(SessionReport {
        summary,
        frames_before_imu: before_imu,
        unpaired: RigStats::get(&stats.unpaired),
        undecodable: RigStats::get(&stats.undecodable),
        reopens: RigStats::get(&stats.reopens),
        imu: imu.as_ref().map(ImuCapture::stats),
        depth: depth.as_ref().map(DepthCapture::stats),
    })
}

/// Writes every IMU sample and depth image that has come. Depth before the first IMU sample is
/// dropped like the frames.
fn drain(
    rec: &mut Recorder,
    imu: Option<&Receiver<crate::types::ImuSample>>,
    depth: Option<&Receiver<(crate::types::TimestampNs, crate::target::depth::DepthImage)>>,
) -> Result<(), DatasetError> {
    if let Some(rx) = imu {
        for s in rx.try_iter() {
            rec.write_imu(&s)?;
        }
    }
    if let Some(rx) = depth {
        for (t, img) in rx.try_iter() {
            if imu.is_none() || rec.imu_samples() > 0 {
                rec.write_depth(t, &img)?;
            }
        }
    }
    Ok(())
}
