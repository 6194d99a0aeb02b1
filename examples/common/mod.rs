//! Ground-truth helpers shared by the diagnostics that run on a simulated folder written with
//! `--depth` (`track_drift`, `oracle_vio`).

use nalgebra::Isometry3;
use rpeod::dataset::Trajectory;
use rpeod::target::depth::DepthImage;

/// Bilinear depth (m) at a sub-pixel position; `None` outside the image or near a depth edge
/// (the four taps differ by more than 2 %), where interpolating would mix two surfaces.
pub fn depth_at(d: &DepthImage, u: f64, v: f64) -> Option<f64> {
    let (x0, y0) = (u.floor() as i64, v.floor() as i64);
    if x0 < 0 || y0 < 0 || x0 + 1 >= d.width() as i64 || y0 + 1 >= d.height() as i64 {
        return None;
    }
    let g = |x: i64, y: i64| d.get_pixel(x as u32, y as u32).0[0] as f64 * 1e-3;
    let q = [g(x0, y0), g(x0 + 1, y0), g(x0, y0 + 1), g(x0 + 1, y0 + 1)];
    let (lo, hi) = q
        .iter()
        .fold((f64::MAX, 0.0f64), |a, &z| (a.0.min(z), a.1.max(z)));
    if lo <= 0.0 || hi - lo > 0.02 * lo {
        return None;
    }
    let (fx, fy) = (u - x0 as f64, v - y0 as f64);
    Some(
        q[0] * (1.0 - fx) * (1.0 - fy)
            + q[1] * fx * (1.0 - fy)
            + q[2] * (1.0 - fx) * fy
            + q[3] * fx * fy,
    )
}

/// The ground-truth pose within 1 ms of `t_ns` (the simulator writes one at every frame time).
pub fn pose_at(gt: &Trajectory, t_ns: i64) -> Option<Isometry3<f64>> {
    let k = gt.stamps_ns.partition_point(|&s| s < t_ns);
    [k.checked_sub(1), Some(k)]
        .into_iter()
        .flatten()
        .filter(|&i| i < gt.len() && (gt.stamps_ns[i] - t_ns).abs() < 1_000_000)
        .map(|i| gt.poses[i])
        .next()
}
