//! `rpeod info DIR`: what a sequence holds, so a user sees at once whether a folder is usable.

use std::path::PathBuf;

use anyhow::Context as _;
use rpeod::dataset::EurocSequence;
use rpeod::dataset::euroc::{SequenceSummary, load_image};

use super::{Context, print_json};

#[derive(clap::Args)]
pub struct Args {
    /// The sequence folder (the one holding `mav0`, or `mav0` itself).
    pub dir: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Decode every image and check its size against the calibration.
    #[arg(long)]
    pub verify: bool,
}

pub fn run(ctx: &Context, args: Args) -> anyhow::Result<()> {
    let seq = ctx
        .open_sequence(&args.dir)
        .with_context(|| format!("cannot read sequence {}", args.dir.display()))?;
    if args.verify {
        verify_images(&seq)?;
    }
    let s = seq.summary();
    if args.json {
        print_json(&s)
    } else {
        print_text(&s);
        Ok(())
    }
}

fn verify_images(seq: &EurocSequence) -> anyhow::Result<()> {
    let streams = [seq.cam0.as_ref(), seq.cam1.as_ref()];
    let total: usize = streams.iter().flatten().map(|c| c.frames.len()).sum();
    let bar = indicatif::ProgressBar::new(total as u64).with_message("decoding images");
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} {bar:40} {pos}/{len} [{elapsed}]")
            .expect("static template"),
    );
    for cam in streams.into_iter().flatten() {
        for row in &cam.frames {
            load_image(&row.path, Some(&cam.calib))?;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok(())
}

fn print_text(s: &SequenceSummary) {
    println!("sequence     {}  ({})", s.sequence, s.path);
    if let Some(b) = &s.body {
        println!("body         {b}");
    }
    for (name, frames, skipped, calib) in [
        (
            "cam0",
            s.cam0_frames,
            s.cam0_rows_skipped,
            &s.calibration.cam0,
        ),
        (
            "cam1",
            s.cam1_frames,
            s.cam1_rows_skipped,
            &s.calibration.cam1,
        ),
    ] {
        let Some(c) = calib else {
            println!("{name}         absent");
            continue;
        };
        let k = c.intrinsics;
        let d = c.distortion.coefficients();
        let t = c.t_b_s.translation.vector;
        println!(
            "{name}         {frames} frames{}, {}x{} @ {} Hz, pinhole fx {} fy {} cx {} cy {}, {} [{}, {}, {}, {}], T_BS t = [{:.4}, {:.4}, {:.4}] m",
            if skipped > 0 {
                format!(" ({skipped} rows skipped: image missing)")
            } else {
                String::new()
            },
            c.width,
            c.height,
            c.rate_hz,
            k.fx,
            k.fy,
            k.cx,
            k.cy,
            c.distortion.yaml_name(),
            d[0],
            d[1],
            d[2],
            d[3],
            t.x,
            t.y,
            t.z
        );
    }
    println!("stereo       {} pairs", s.stereo_pairs);
    if s.imu_samples > 0 {
        print!(
            "imu0         {} samples, {:.1} Hz over {:.1} s",
            s.imu_samples, s.imu_rate_hz, s.imu_span_s
        );
        match &s.calibration.imu {
            Some(c) => println!(
                ", noise gyro {:e} rad/s/sqrt(Hz) (walk {:e}), accel {:e} m/s^2/sqrt(Hz) (walk {:e})",
                c.gyro_noise_density,
                c.gyro_random_walk,
                c.accel_noise_density,
                c.accel_random_walk
            ),
            None => println!(", no sensor.yaml (noise model unknown)"),
        }
    } else {
        println!("imu0         absent");
    }
    if s.has_groundtruth {
        println!(
            "groundtruth  {} rows over {:.2} s{}",
            s.groundtruth_rows,
            s.groundtruth_span_s,
            if s.groundtruth_has_biases {
                " (with velocity and biases)"
            } else {
                ""
            }
        );
    } else {
        println!("groundtruth  absent");
    }
    if s.leica_rows > 0 {
        println!("leica0       {} rows", s.leica_rows);
    }
    println!("duration     {:.3} s", s.duration_s);
}
