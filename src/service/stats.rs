//! Counters and latency percentiles for the `status` line and the final report.

use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// Counters shared by the pipeline's threads (relaxed atomics: they are for reading by eye).
#[derive(Debug, Default)]
pub struct Counters {
    pub imu_in: AtomicU64,
    /// Breaks in the IMU stream longer than `imu_guard::MAX_IMU_GAP_NS` (each a reset).
    pub imu_gaps: AtomicU64,
    /// Lone IMU spikes replaced by their neighbours' mean (`imu_guard`).
    pub imu_spikes: AtomicU64,
    pub frames_in: AtomicU64,
    pub frames_tracked: AtomicU64,
    /// Frames skipped as byte-identical repeats of the previous cam0 image (a stalled driver;
    /// `frontend::RepeatGuard`).
    pub frames_repeated: AtomicU64,
    pub frontend_errors: AtomicU64,
    pub estimates: AtomicU64,
    /// Estimates the link thread could not take (its queue full): never blocks the estimator.
    pub estimates_dropped: AtomicU64,
    pub odometry_sent: AtomicU64,
    /// Of those, IMU-propagated states sent while vision was degraded.
    pub odometry_degraded: AtomicU64,
    /// Estimates not sent as ODOMETRY (the stream's rules: `ev_stream::Withheld`).
    pub odometry_withheld: AtomicU64,
    pub heartbeats_sent: AtomicU64,
    pub setpoints_sent: AtomicU64,
    pub timesync_answered: AtomicU64,
    pub detector_runs: AtomicU64,
    pub detections: AtomicU64,
    pub target_updates: AtomicU64,
}

impl Counters {
    pub fn add(c: &AtomicU64, n: u64) {
        c.fetch_add(n, Ordering::Relaxed);
    }

    pub fn get(c: &AtomicU64) -> u64 {
        c.load(Ordering::Relaxed)
    }
}

/// Latency samples in ms: a window since the last status line, and all of them.
#[derive(Debug, Default)]
pub struct Latencies {
    inner: Mutex<(Vec<f64>, Vec<f64>)>,
}

/// Median and 99th percentile, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Percentiles {
    pub count: usize,
    pub median_ms: f64,
    pub p99_ms: f64,
}

/// Percentiles of `v` (nearest rank).
pub fn percentiles(v: &mut [f64]) -> Percentiles {
    if v.is_empty() {
        return Percentiles::default();
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let rank = |p: f64| v[(((p * v.len() as f64).ceil() as usize).max(1) - 1).min(v.len() - 1)];
    Percentiles {
        count: v.len(),
        median_ms: rank(0.5),
        p99_ms: rank(0.99),
    }
}

impl Latencies {
    pub fn push(&self, ms: f64) {
        let mut g = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        g.0.push(ms);
        g.1.push(ms);
    }

    /// Percentiles of the window since the last call, which starts a new window.
    pub fn window(&self) -> Percentiles {
        let mut g = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        let mut w = std::mem::take(&mut g.0);
        percentiles(&mut w)
    }

    /// Percentiles of every sample.
    pub fn total(&self) -> Percentiles {
        let g = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        let mut all = g.1.clone();
        percentiles(&mut all)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let mut v: Vec<f64> = (1..=100).rev().map(|x| x as f64).collect();
        let p = percentiles(&mut v);
        assert_eq!((p.count, p.median_ms, p.p99_ms), (100, 50.0, 99.0));
        assert_eq!(percentiles(&mut []).count, 0);
        let l = Latencies::default();
        l.push(1.0);
        l.push(3.0);
        assert_eq!(l.window().count, 2);
        assert_eq!(l.window().count, 0);
        assert_eq!(l.total().count, 2);
    }
}
