//! Plots of an evaluation: the aligned estimate over the ground truth seen from above, and the
//! translation error over time, because people look at trajectories before they read numbers.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use super::Evaluation;

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("{}: unsupported plot format (use .svg or .png)", .0.display())]
    Format(std::path::PathBuf),
    #[error(
        "no TrueType font found for plot labels (looked for DejaVuSans/LiberationSans under \
         /usr/share/fonts); install fonts-dejavu-core"
    )]
    NoFont,
    #[error("{}: {msg}", path.display())]
    Draw {
        path: std::path::PathBuf,
        msg: String,
    },
}

static FONT: OnceLock<bool> = OnceLock::new();

/// Registers a system sans-serif font with plotters once (its text layout needs real metrics).
fn ensure_font() -> Result<(), PlotError> {
    let ok = *FONT.get_or_init(|| {
        let candidates = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
        ];
        for c in candidates {
            if let Ok(bytes) = std::fs::read(c) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    });
    if ok { Ok(()) } else { Err(PlotError::NoFont) }
}

/// Draws `ev` to `path` (`.svg` or `.png`, 1200x1000 px).
pub fn plot_evaluation(ev: &Evaluation, path: &Path, title: &str) -> Result<(), PlotError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let size = (1200, 1000);
    ensure_font()?;
    let folder = path.parent().filter(|p| !p.as_os_str().is_empty());
    if let Some(f) = folder.filter(|f| !f.is_dir()) {
        return Err(PlotError::Draw {
            path: path.to_path_buf(),
            msg: format!("the folder {} does not exist", f.display()),
        });
    }
    // plotters nests its errors ("backend error: Drawing backend error: ..."): keep the cause.
    let draw_err = |e: String| PlotError::Draw {
        path: path.to_path_buf(),
        msg: e.rsplit("error: ").next().unwrap_or(&e).to_string(),
    };
    match ext.as_deref() {
        Some("svg") => {
            let root = SVGBackend::new(path, size).into_drawing_area();
            draw(&root, ev, title).map_err(draw_err)?;
            root.present().map_err(|e| draw_err(e.to_string()))
        }
        Some("png") => {
            let root = BitMapBackend::new(path, size).into_drawing_area();
            draw(&root, ev, title).map_err(draw_err)?;
            root.present().map_err(|e| draw_err(e.to_string()))
        }
        _ => Err(PlotError::Format(path.to_path_buf())),
    }
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    ev: &Evaluation,
    title: &str,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let r = &ev.report;
    let caption = format!(
        "{title}  |  align {}  pairs {}  ATE RMSE {:.4} m  rot RMSE {:.3} deg{}",
        r.align,
        r.pairs,
        r.ate_rmse_m,
        r.rot_rmse_deg,
        if r.align == super::AlignMode::Sim3 {
            format!("  scale {:.4}", r.scale)
        } else {
            String::new()
        }
    );
    let root = root.titled(&caption, ("sans-serif", 22)).map_err(e)?;
    let (top, bottom) = root.split_vertically(700);

    let gt_xy: Vec<(f64, f64)> = ev
        .gt
        .iter()
        .map(|p| (p.translation.x, p.translation.y))
        .collect();
    let est_xy: Vec<(f64, f64)> = ev
        .est_aligned
        .iter()
        .map(|p| (p.translation.x, p.translation.y))
        .collect();
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in gt_xy.iter().chain(&est_xy) {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    // Equal axis scales, so the top view is not distorted.
    let (w, h) = top.dim_in_pixel();
    let aspect = (w as f64 - 80.0) / (h as f64 - 60.0);
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let mut half_w = 0.55 * (x1 - x0).max(1e-3);
    let mut half_h = 0.55 * (y1 - y0).max(1e-3);
    if half_w / half_h < aspect {
        half_w = half_h * aspect;
    } else {
        half_h = half_w / aspect;
    }
    let mut chart = ChartBuilder::on(&top)
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(cx - half_w..cx + half_w, cy - half_h..cy + half_h)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("x [m]")
        .y_desc("y [m]")
        .draw()
        .map_err(e)?;
    chart
        .draw_series(LineSeries::new(gt_xy, BLACK.stroke_width(2)))
        .map_err(e)?
        .label("ground truth")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(2)));
    chart
        .draw_series(LineSeries::new(est_xy, RED.stroke_width(2)))
        .map_err(e)?
        .label("estimate (aligned)")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED.stroke_width(2)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(e)?;

    let t0 = ev.stamps_ns[0];
    let series: Vec<(f64, f64)> = ev
        .stamps_ns
        .iter()
        .zip(&ev.ate_errors_m)
        .map(|(t, err)| ((t - t0) as f64 * 1e-9, *err))
        .collect();
    let t_end = series.last().map_or(1.0, |s| s.0).max(1e-3);
    let e_max = ev
        .ate_errors_m
        .iter()
        .cloned()
        .fold(0.0, f64::max)
        .max(1e-6)
        * 1.1;
    let mut chart = ChartBuilder::on(&bottom)
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_end, 0.0..e_max)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("time [s]")
        .y_desc("ATE [m]")
        .draw()
        .map_err(e)?;
    chart
        .draw_series(LineSeries::new(series, BLUE.stroke_width(2)))
        .map_err(e)?;
    Ok(())
}
