//! Renders the picture in the README: cam0 of each named scenario, 6 s into the flight, in a
//! 2 x 2 grid at half resolution. Run: `cargo run --release --example scenario_montage`
//! (writes docs/scenarios.png; uses the shared photos when present).

use image::GrayImage;
use rpeod::sim::scenarios::Scenario;
use rpeod::sim::{MotionSource, SimOptions, simulate};

fn main() -> anyhow::Result<()> {
    let scenarios = [
        Scenario::ViconEasy,
        Scenario::ViconFast,
        Scenario::HallEasy,
        Scenario::HallHard,
    ];
    let mut montage = GrayImage::new(752, 480);
    for (i, s) in scenarios.iter().enumerate() {
        let dir = tempfile::tempdir()?;
        let opts = SimOptions {
            motion: MotionSource::Scenario(*s),
            seconds: 6.0,
            rate_cam_hz: 1.0,
            ..Default::default()
        };
        simulate(dir.path(), &opts, &|_, _| {})?;
        let seq = rpeod::dataset::EurocSequence::open(dir.path(), &Default::default())?;
        let last = seq
            .cam0
            .as_ref()
            .and_then(|c| c.frames.last())
            .expect("frames written");
        let img = image::open(&last.path)?.to_luma8();
        let half = image::imageops::resize(&img, 376, 240, image::imageops::FilterType::Triangle);
        image::imageops::replace(
            &mut montage,
            &half,
            (376 * (i % 2)) as i64,
            (240 * (i / 2)) as i64,
        );
        println!("{}: {}", s.name(), last.path.display());
    }
    std::fs::create_dir_all("docs")?;
    montage.save("docs/scenarios.png")?;
    println!("wrote docs/scenarios.png");
    Ok(())
}
