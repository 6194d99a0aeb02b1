//! Repeated frames: a camera driver that stalls can keep handing out its last buffer, so the
//! same image arrives again with a new timestamp. Tracked, it says the vehicle stopped while
//! the IMU says it moves, and the estimator, rightly, finds its window inconsistent and resets
//! on a camera fault rather than riding it out as it rides out a blackout. A real sensor's
//! noise makes two exposures differ somewhere, so a byte-identical cam0 image is the driver's
//! repeat, not a still scene: it is skipped before tracking (and counted by the caller).

/// Remembers the previous cam0 image (one buffer, reused: no allocation once warmed up).
#[derive(Debug, Default)]
pub struct RepeatGuard {
    prev: Vec<u8>,
    have: bool,
}

impl RepeatGuard {
    /// Whether `image` is byte-identical to the previous one offered; remembers it otherwise.
    pub fn is_repeat(&mut self, image: &[u8]) -> bool {
        if self.have && self.prev.as_slice() == image {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_byte_identical_image_is_a_repeat() {
        let mut g = RepeatGuard::default();
        let a = vec![7u8; 64];
        let mut b = a.clone();
        b[63] = 8; // one pixel of sensor noise
        assert!(!g.is_repeat(&a));
        assert!(g.is_repeat(&a));
        assert!(g.is_repeat(&a));
        assert!(!g.is_repeat(&b));
        assert!(!g.is_repeat(&a));
        g.clear();
        assert!(!g.is_repeat(&a));
        // A different size is never a repeat.
        assert!(!g.is_repeat(&a[..32]));
    }
}
