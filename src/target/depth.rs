//! Depth images aligned with cam0: the simulator's `mav0/depth0` (a `data.csv` of
//! `timestamp,filename` rows and 16-bit PNGs of camera z in millimetres, 0 = no return).

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Luma};

use super::TargetError;
use super::locate::BoxPx;
use crate::types::TimestampNs;

/// A 16-bit depth image, millimetres.
pub type DepthImage = ImageBuffer<Luma<u16>, Vec<u16>>;

/// The `depth0` stream of an ASL folder, indexed by timestamp; images are read on demand.
#[derive(Debug, Clone)]
pub struct DepthStream {
    dir: PathBuf,
    rows: Vec<(TimestampNs, String)>,
}

impl DepthStream {
    /// Opens `ROOT/mav0/depth0` (or `ROOT/depth0` when `root` is the `mav0` folder); `None` when
    /// the sequence has no depth stream.
    pub fn open(root: &Path) -> Result<Option<DepthStream>, TargetError> {
        let dir = [root.join("mav0/depth0"), root.join("depth0")]
            .into_iter()
            .find(|d| d.join("data.csv").is_file());
        let Some(dir) = dir else {
            return Ok(None);
        };
        let csv = dir.join("data.csv");
        let text = std::fs::read_to_string(&csv).map_err(|e| TargetError::Depth {
            path: csv.clone(),
            msg: e.to_string(),
        })?;
        let mut rows = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let bad = |msg: &str| TargetError::Depth {
                path: csv.clone(),
                msg: format!("line {}: {msg}", i + 1),
            };
            let (t, name) = line
                .split_once(',')
                .ok_or_else(|| bad("expected `timestamp,filename`"))?;
            let t: TimestampNs = t.trim().parse().map_err(|_| bad("bad timestamp"))?;
            rows.push((t, name.trim().to_string()));
        }
        rows.sort_by_key(|r| r.0);
        Ok(Some(DepthStream {
            dir: dir.join("data"),
            rows,
        }))
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The depth image within `max_dt_ns` of `t_ns` (nearest), if any.
    pub fn load(
        &self,
        t_ns: TimestampNs,
        max_dt_ns: i64,
    ) -> Result<Option<DepthImage>, TargetError> {
        let k = self.rows.partition_point(|r| r.0 < t_ns);
        let best = [k.checked_sub(1), Some(k)]
            .into_iter()
            .flatten()
            .filter_map(|i| self.rows.get(i))
            .min_by_key(|r| (r.0 - t_ns).abs());
        let Some((t, name)) = best.filter(|r| (r.0 - t_ns).abs() <= max_dt_ns) else {
            return Ok(None);
        };
        let _ = t;
        let path = self.dir.join(name);
        let img = image::open(&path).map_err(|e| TargetError::Depth {
            path: path.clone(),
            msg: e.to_string(),
        })?;
        match img {
            image::DynamicImage::ImageLuma16(d) => Ok(Some(d)),
            other => Err(TargetError::Depth {
                path,
                msg: format!("expected a 16-bit grey PNG, found {:?}", other.color()),
            }),
        }
    }
}

/// Range (camera z, m) of a box: the median of the valid pixels (within `[min_m, max_m]`) in
/// the central `window` fraction of the box. The median ignores the background showing
/// through the box's corners and holes. `None` when no pixel is valid.
pub fn median_depth(
    depth: &DepthImage,
    b: &BoxPx,
    window: f64,
    min_m: f64,
    max_m: f64,
) -> Option<f64> {
    let (w, h) = (depth.width() as f64, depth.height() as f64);
    let (cx, cy) = b.centre();
    let half_w = 0.5 * window * (b.x2 - b.x1).abs();
    let half_h = 0.5 * window * (b.y2 - b.y1).abs();
    let x0 = (cx - half_w).floor().clamp(0.0, w - 1.0) as u32;
    let x1 = (cx + half_w).ceil().clamp(0.0, w - 1.0) as u32;
    let y0 = (cy - half_h).floor().clamp(0.0, h - 1.0) as u32;
    let y1 = (cy + half_h).ceil().clamp(0.0, h - 1.0) as u32;
    if !(cx.is_finite() && cy.is_finite()) || w < 1.0 || h < 1.0 {
        return None;
    }
    let mut vals: Vec<u16> = Vec::new();
    for y in y0..=y1 {
        for x in x0..=x1 {
            let mm = depth.get_pixel(x, y).0[0];
            let m = mm as f64 * 1e-3;
            if mm > 0 && m >= min_m && m <= max_m {
                vals.push(mm);
            }
        }
    }
    if vals.is_empty() {
        return None;
    }
    let mid = vals.len() / 2;
    let (_, m, _) = vals.select_nth_unstable(mid);
    Some(*m as f64 * 1e-3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_ignores_background_and_invalid_pixels() {
        let mut d = DepthImage::from_pixel(100, 80, Luma([9000]));
        // The target covers most of the box centre at 3.2 m; some holes (0) and a far corner.
        for y in 30..50 {
            for x in 40..60 {
                d.put_pixel(x, y, Luma([if (x + y) % 7 == 0 { 0 } else { 3200 }]));
            }
        }
        let b = BoxPx {
            x1: 38.0,
            y1: 28.0,
            x2: 62.0,
            y2: 52.0,
        };
        let z = median_depth(&d, &b, 0.5, 0.2, 30.0).unwrap();
        assert!((z - 3.2).abs() < 1e-9, "{z}");
        // Everything out of range: no depth.
        assert_eq!(median_depth(&d, &b, 0.5, 0.2, 1.0), None);
        // A box partly outside the image is clamped, not a panic.
        let edge = BoxPx {
            x1: -50.0,
            y1: -50.0,
            x2: 5.0,
            y2: 5.0,
        };
        assert!(median_depth(&d, &edge, 1.0, 0.2, 30.0).is_some());
    }

    #[test]
    fn stream_index_and_nearest_lookup() {
        let dir = tempfile::tempdir().unwrap();
        let d0 = dir.path().join("mav0/depth0/data");
        std::fs::create_dir_all(&d0).unwrap();
        std::fs::write(
            dir.path().join("mav0/depth0/data.csv"),
            "#timestamp [ns],filename\n100,100.png\n200,200.png\n",
        )
        .unwrap();
        DepthImage::from_pixel(4, 3, Luma([1500]))
            .save(d0.join("100.png"))
            .unwrap();
        let s = DepthStream::open(dir.path()).unwrap().unwrap();
        assert_eq!(s.len(), 2);
        let img = s.load(120, 30).unwrap().unwrap();
        assert_eq!(img.get_pixel(1, 1).0[0], 1500);
        assert!(s.load(150, 10).unwrap().is_none());
        // 200.png is listed but missing: an error naming the file.
        let e = s.load(200, 0).unwrap_err().to_string();
        assert!(e.contains("200.png"), "{e}");
        assert!(
            DepthStream::open(&dir.path().join("nothing"))
                .unwrap()
                .is_none()
        );
    }
}
