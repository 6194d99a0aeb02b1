//! Two-ray triangulation, shared by the estimator (landmark depths) and the target's stereo range.

use nalgebra::Vector3;

/// Scales `(s, t)` of the closest points `ca + s da` and `cb + t db` of two rays; `None` when the
/// rays are (nearly) parallel or the point lies behind either origin. With `da` = `(x, y, 1)`
/// in its camera, `s` is the depth there.
pub fn closest_point_scales(
    ca: &Vector3<f64>,
    da: &Vector3<f64>,
    cb: &Vector3<f64>,
    db: &Vector3<f64>,
) -> Option<(f64, f64)> {
    let w = ca - cb;
    let (a, b, c) = (da.dot(da), da.dot(db), db.dot(db));
    let (d, e) = (da.dot(&w), db.dot(&w));
    let den = a * c - b * b;
    if den.abs() < 1e-12 * a * c {
        return None;
    }
    let s = (b * e - c * d) / den;
    let t = (a * e - b * d) / den;
    (s > 0.0 && t > 0.0).then_some((s, t))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn meets_at_a_known_point_and_refuses_parallel_or_behind() {
        let p = Vector3::new(0.3, -0.2, 4.0);
        let (ca, cb) = (Vector3::zeros(), Vector3::new(0.5, 0.1, 0.0));
        let (da, db) = (p / p.z, (p - cb) / (p - cb).z);
        let (s, t) = closest_point_scales(&ca, &da, &cb, &db).unwrap();
        assert!((s - 4.0).abs() < 1e-12 && (cb + t * db - p).norm() < 1e-12);
        assert!(closest_point_scales(&ca, &da, &cb, &da).is_none());
        assert!(closest_point_scales(&ca, &da, &cb, &(-db)).is_none());
    }
}
