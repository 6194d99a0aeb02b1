//! Repeated frames: a camera driver that stalls can keep handing out its last buffer, so the
//! same image arrives again with a new timestamp. Tracked, it says the vehicle stopped while
//! the IMU says it moves, and the estimator, rightly, finds its window inconsistent and resets
//! on a camera fault rather than riding it out as it rides out a blackout. An image that was
//! moving cannot repeat byte for byte (a real sensor's noise alone makes two exposures
//! differ), so such a repeat is the driver's, and it is skipped before tracking (and counted
//! by the caller). A still image may repeat exactly (a noise-free render at rest, a static
//! scene through aggressive denoising): that one is tracked as usual, and at rest it is right.

use crate::measurement::FrameFeatures;

/// Track speed above which a track moves, px/s: at rest the tracking noise is a few px/s at
/// 20 Hz; 1 m/s at 5 m is about 90 px/s.
const MOVING_TRACK_PX_S: f64 = 20.0;

/// Remembers the previous cam0 image (one buffer, reused: no allocation once warmed up).
#[derive(Debug, Default)]
pub struct RepeatGuard {
    prev: Vec<u8>,
    have: bool,
}

impl RepeatGuard {
    /// Whether `image` repeats the previous one offered byte for byte while the image was
    /// moving: most of `last`'s tracks (the last frame tracked, cam0, `focal_px` its focal
    /// length) faster than [`MOVING_TRACK_PX_S`]. Remembers `image` otherwise.
    pub fn is_frozen(&mut self, image: &[u8], last: &FrameFeatures, focal_px: f64) -> bool {
        if self.have && self.prev.as_slice() == image && moving(last, focal_px) {
            return true;
        }
        self.prev.clear();
        self.prev.extend_from_slice(image);
        self.have = true;
        false
    }

    /// Forgets the previous image (a reopened device starts afresh).
    pub fn clear(&mut self) {
        self.have = false;
    }
}

/// Whether at least half of `f`'s tracked cam0 features move faster than
/// [`MOVING_TRACK_PX_S`].
fn moving(f: &FrameFeatures, focal_px: f64) -> bool {
    let (mut tracked, mut fast) = (0usize, 0usize);
    for o in f.obs.iter().filter(|o| o.cam == 0 && o.track_len > 1) {
        tracked += 1;
        fast += usize::from(o.vx.hypot(o.vy) * focal_px > MOVING_TRACK_PX_S);
    }
    tracked > 0 && 2 * fast >= tracked
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::measurement::FeatureObs;

    fn features(speed_px_s: f64, focal: f64) -> FrameFeatures {
        FrameFeatures {
            obs: (0..10)
                .map(|k| FeatureObs {
                    id: k,
                    cam: 0,
                    u: 0.0,
                    v: 0.0,
                    x: 0.0,
                    y: 0.0,
                    vx: speed_px_s / focal,
                    vy: 0.0,
                    track_len: 5,
                })
                .collect(),
            ..FrameFeatures::default()
        }
    }

    #[test]
    fn only_a_byte_identical_image_that_was_moving_is_frozen() {
        let focal = 458.0;
        let (moving, still) = (features(100.0, focal), features(2.0, focal));
        let mut g = RepeatGuard::default();
        let a = vec![7u8; 64];
        let mut b = a.clone();
        b[63] = 8; // one pixel of sensor noise
        assert!(!g.is_frozen(&a, &moving, focal));
        assert!(g.is_frozen(&a, &moving, focal));
        assert!(g.is_frozen(&a, &moving, focal));
        assert!(!g.is_frozen(&b, &moving, focal));
        // At rest an exact repeat is tracked.
        assert!(!g.is_frozen(&b, &still, focal));
        assert!(!g.is_frozen(&a, &moving, focal));
        g.clear();
        assert!(!g.is_frozen(&a, &moving, focal));
        // A different size is never a repeat; nothing tracked yet is not moving.
        assert!(!g.is_frozen(&a[..32], &moving, focal));
        assert!(!g.is_frozen(&a[..32], &FrameFeatures::default(), focal));
    }
}
