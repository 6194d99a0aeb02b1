//! Stereo from two devices: frames paired by timestamp. Two free-running cameras (or two that
//! are hardware-triggered but stamped apart by their drivers) never give equal times, so a pair
//! is two frames within `tolerance_ns`; a frame that can no longer find a partner (its partner
//! would have to be older than the other side's oldest waiting frame) is dropped and counted.

use std::collections::VecDeque;

use crate::types::TimestampNs;

/// A frame's side of the rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Left,
    Right,
}

/// Frames waiting on one side beyond this are dropped oldest first (a dead partner device must
/// not grow memory without bound).
pub const MAX_WAITING: usize = 8;

/// Pairs left and right frames by time.
#[derive(Debug)]
pub struct StereoPairer<T> {
    tolerance_ns: TimestampNs,
    left: VecDeque<(TimestampNs, T)>,
    right: VecDeque<(TimestampNs, T)>,
    /// Frames dropped without a partner, per side.
    pub unpaired: [u64; 2],
    pub paired: u64,
}

impl<T> StereoPairer<T> {
    pub fn new(tolerance_ns: TimestampNs) -> Self {
        StereoPairer {
            tolerance_ns,
            left: VecDeque::new(),
            right: VecDeque::new(),
            unpaired: [0; 2],
            paired: 0,
        }
    }

    /// Adds a frame; returns the pairs it completes (time = the left frame's), oldest first.
    /// Frames of one side must come in increasing time; one that does not is dropped.
    pub fn push(&mut self, side: Side, t_ns: TimestampNs, item: T) -> Vec<(TimestampNs, T, T)> {
        let (queue, k) = match side {
            Side::Left => (&mut self.left, 0),
            Side::Right => (&mut self.right, 1),
        };
        if queue.back().is_some_and(|(last, _)| t_ns <= *last) {
            self.unpaired[k] += 1;
            return Vec::new();
        }
        queue.push_back((t_ns, item));
        if queue.len() > MAX_WAITING {
            queue.pop_front();
            self.unpaired[k] += 1;
        }
        let mut out = Vec::new();
        while let (Some(&(tl, _)), Some(&(tr, _))) = (self.left.front(), self.right.front()) {
            if (tl - tr).abs() <= self.tolerance_ns {
                let (t, l) = self.left.pop_front().expect("front checked");
                let (_, r) = self.right.pop_front().expect("front checked");
                self.paired += 1;
                out.push((t, l, r));
            } else if tl < tr {
                // Nothing on the right is this old any more: the left frame has no partner.
                self.left.pop_front();
                self.unpaired[0] += 1;
            } else {
                self.right.pop_front();
                self.unpaired[1] += 1;
            }
        }
        out
    }

    /// Frames dropped without a partner, both sides.
    pub fn unpaired_total(&self) -> u64 {
        self.unpaired[0] + self.unpaired[1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: TimestampNs = 1_000_000;

    /// Interleaves two free-running 20 Hz streams (right 0.4 ms late, in arrival order) and
    /// checks every frame pairs with its partner.
    #[test]
    fn pairs_offset_streams_in_arrival_order() {
        let mut p = StereoPairer::new(MS);
        let mut pairs = Vec::new();
        for k in 0..50 {
            let t = k * 50 * MS;
            pairs.extend(p.push(Side::Left, t, k));
            pairs.extend(p.push(Side::Right, t + 400_000, k + 1000));
        }
        assert_eq!(pairs.len(), 50);
        for (k, (t, l, r)) in pairs.into_iter().enumerate() {
            assert_eq!((t, l, r), (k as i64 * 50 * MS, k as i64, k as i64 + 1000));
        }
        assert_eq!(p.unpaired_total(), 0);
    }

    #[test]
    fn a_missing_frame_is_counted_and_the_stream_recovers() {
        let mut p = StereoPairer::new(MS);
        let mut pairs = Vec::new();
        // The right camera drops frame 3 and delivers each frame before the left's.
        for k in 0..10 {
            let t = k * 50 * MS;
            if k != 3 {
                pairs.extend(p.push(Side::Right, t + 200_000, k));
            }
            pairs.extend(p.push(Side::Left, t, k));
        }
        let lefts: Vec<i64> = pairs.iter().map(|(_, l, _)| *l).collect();
        assert_eq!(lefts, [0, 1, 2, 4, 5, 6, 7, 8, 9]);
        assert!(pairs.iter().all(|(_, l, r)| l == r));
        assert_eq!(p.unpaired, [1, 0]);
    }

    #[test]
    fn outside_the_tolerance_nothing_pairs() {
        let mut p = StereoPairer::new(MS);
        let mut n = 0;
        for k in 0..20 {
            let t = k * 50 * MS;
            n += p.push(Side::Left, t, ()).len();
            n += p.push(Side::Right, t + 2 * MS, ()).len();
        }
        assert_eq!(n, 0);
        assert_eq!(p.paired, 0);
        assert!(p.unpaired_total() >= 19);
    }

    #[test]
    fn a_dead_side_does_not_grow_the_queue() {
        let mut p = StereoPairer::new(MS);
        for k in 0..100 {
            assert!(p.push(Side::Left, k * 50 * MS, k).is_empty());
        }
        assert_eq!(p.left.len(), MAX_WAITING);
        assert_eq!(p.unpaired[0], 100 - MAX_WAITING as u64);
        // Out-of-order frames are dropped.
        assert!(p.push(Side::Left, 0, 0).is_empty());
        assert_eq!(p.unpaired[0], 101 - MAX_WAITING as u64);
    }
}
