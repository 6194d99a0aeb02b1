//! Timestamp association exactly as evo's `sync.associate_trajectories`: the shorter trajectory's
//! stamps each take the nearest stamp of the longer one (first on ties) and the pair is kept when
//! the difference is at most `max_diff`. A stamp of the longer trajectory may be used twice, as in evo.

use crate::types::TimestampNs;

/// Returns `(gt_index, est_index)` pairs, in time order. `offset_ns` is added to the estimate's
/// stamps first.
pub fn associate(
    gt: &[TimestampNs],
    est: &[TimestampNs],
    max_diff_ns: TimestampNs,
    offset_ns: TimestampNs,
) -> Vec<(usize, usize)> {
    // evo calls the second trajectory longer only when it is strictly longer.
    let est_longer = est.len() > gt.len();
    let (short, long, short_shift, long_shift) = if est_longer {
        (gt, est, 0, offset_ns)
    } else {
        (est, gt, offset_ns, 0)
    };
    let mut out = Vec::with_capacity(short.len());
    for (i, &s) in short.iter().enumerate() {
        let s = s + short_shift;
        // First index whose shifted stamp is >= s; the nearest is there or just before it.
        let k = long.partition_point(|&l| l + long_shift < s);
        let mut best: Option<(usize, TimestampNs)> = None;
        for j in [k.wrapping_sub(1), k] {
            if let Some(&l) = long.get(j) {
                let d = (l + long_shift - s).abs();
                if best.is_none_or(|(_, bd)| d < bd) {
                    best = Some((j, d));
                }
            }
        }
        if let Some((j, d)) = best
            && d <= max_diff_ns
        {
            out.push(if est_longer { (i, j) } else { (j, i) });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_within_tolerance_first_on_ties() {
        let gt = [0, 10, 20, 30, 40, 50];
        let est = [4, 15, 33, 70];
        // 15 is equally far from 10 and 20: the first (10) wins, as numpy's argmin does.
        assert_eq!(associate(&gt, &est, 5, 0), vec![(0, 0), (1, 1), (3, 2)]);
        // The offset moves the estimate onto the ground-truth clock.
        assert_eq!(associate(&gt, &est, 1, -3), vec![(0, 0), (3, 2)]);
        assert!(associate(&gt, &[], 5, 0).is_empty());
    }

    #[test]
    fn longer_estimate_is_reduced_to_the_ground_truth() {
        let gt = [0, 100];
        let est = [0, 10, 20, 90, 101];
        assert_eq!(associate(&gt, &est, 5, 0), vec![(0, 0), (1, 4)]);
        assert_eq!(associate(&gt, &est, 20, 0), vec![(0, 0), (1, 4)]);
    }
}
