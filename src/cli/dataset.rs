//! `rpeod dataset --out DIR --frames N`: a YOLO training set of the simulator's target.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use rpeod::shared::shared_path;
use rpeod::sim::target_dataset::{BackdropSplit, DatasetOptions, Sources, generate};

use super::{Context, print_json};

#[derive(clap::Args)]
pub struct Args {
    /// Output folder (images/, labels/, train.txt, val.txt, data.yaml).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Number of images.
    #[arg(long, value_name = "N")]
    pub frames: usize,
    /// Seed (same seed, same bytes).
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Square image side, pixels.
    #[arg(long, value_name = "PX", default_value = "640", value_parser = ["320", "416", "640"])]
    pub size: String,
    /// The target's appearance (default: the simulator's target, the shared
    /// data/images/astronaut.png); the whole image is the target.
    #[arg(long, value_name = "FILE")]
    pub target_image: Option<PathBuf>,
    /// Folders of backdrop photos (default: the shared data/images without the target, and
    /// data/coco128).
    #[arg(long, value_name = "DIR")]
    pub backdrop_dir: Vec<PathBuf>,
    /// Which backdrop files: every fifth (by name) is held out for test sets.
    #[arg(long, value_enum, default_value_t = BackdropSplit::Train)]
    pub backdrops: BackdropSplit,
    /// Fraction of frames without the target.
    #[arg(long, value_name = "F", default_value_t = 0.15)]
    pub negatives: f64,
    /// No occlusion, distractors, lighting, blur, noise or grey frames.
    #[arg(long)]
    pub clean: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

fn image_files(dir: &Path, skip: Option<&Path>) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).with_context(|| format!("cannot list {}", d.display()))? {
            let p = e?.path();
            let ext = p
                .extension()
                .and_then(|e| e.to_str())
                .map(str::to_ascii_lowercase);
            if p.is_dir() {
                stack.push(p);
            } else if matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg"))
                && skip.is_none_or(|s| s.file_name() != p.file_name())
            {
                out.push(p);
            }
        }
    }
    Ok(out)
}

pub fn run(_ctx: &Context, a: Args) -> anyhow::Result<()> {
    let target = match &a.target_image {
        Some(p) => p.clone(),
        None => shared_path("data/images/astronaut.png").context(
            "the simulator's target is the shared data/images/astronaut.png: set RPEOD_SHARED or give --target-image",
        )?,
    };
    let dirs = if a.backdrop_dir.is_empty() {
        ["data/images", "data/coco128/images"]
            .iter()
            .filter_map(|d| shared_path(d))
            .collect()
    } else {
        a.backdrop_dir.clone()
    };
    let mut files = Vec::new();
    for d in &dirs {
        files.extend(image_files(d, Some(&target))?);
    }
    let files = a.backdrops.select(files);
    if files.is_empty() {
        tracing::warn!("no backdrop photos found: plain backgrounds only");
    }
    let src = Sources::load(&target, &files)?;
    let opts = DatasetOptions {
        frames: a.frames,
        seed: a.seed,
        size: a.size.parse().context("--size")?,
        negatives: a.negatives,
        effects: !a.clean,
        ..DatasetOptions::default()
    };
    anyhow::ensure!(
        (0.0..=1.0).contains(&opts.negatives),
        "--negatives must be within [0, 1]"
    );
    let bar = indicatif::ProgressBar::new(a.frames as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "rendering {bar:40} {pos}/{len} images [{elapsed} < {eta}]",
        )
        .expect("static template"),
    );
    let report = generate(&a.out, &src, &opts, &|done| bar.set_position(done as u64))
        .with_context(|| format!("cannot write the dataset {}", a.out.display()))?;
    bar.finish_and_clear();
    if a.json {
        print_json(&report)
    } else {
        println!(
            "wrote {}: {} images ({} with the target, {} negatives; {} train, {} val) at {s}x{s} from {} backdrops, in {:.1} s",
            report.out,
            report.frames,
            report.positives,
            report.negatives,
            report.train,
            report.val,
            files.len(),
            report.elapsed_s,
            s = report.size
        );
        Ok(())
    }
}
