//! Timing of the ingest and evaluation stages on the shared real data: reading the reference
//! trajectories, each alignment's full evaluation, indexing V1_01_micro and decoding its images.
//! Run: `cargo bench --bench dataset_eval`. Prints the median and min of repeated runs.

use std::hint::black_box;
use std::time::Instant;

use rpeod::dataset::euroc::load_image;
use rpeod::dataset::trajectory::read_tum;
use rpeod::dataset::{EurocSequence, ReadOptions};
use rpeod::eval::{AlignMode, EvalOptions, RpeUnit, evaluate};

fn time<T>(name: &str, reps: usize, mut f: impl FnMut() -> T) {
    let mut ms: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            black_box(f());
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    println!(
        "{name:<40} median {:>9.3} ms   min {:>9.3} ms   ({reps} runs)",
        ms[reps / 2],
        ms[0]
    );
}

fn main() {
    let Some(shared) = rpeod::shared::shared_dir() else {
        println!("SKIPPED: shared data not found (set RPEOD_SHARED)");
        return;
    };
    let eval_dir = shared.join("data/eval/V1_02_rpg");
    let gt_path = eval_dir.join("stamped_groundtruth.txt");
    let est_path = eval_dir.join("stamped_traj_estimate.txt");
    time("read_tum gt+est (V1_02_rpg)", 20, || {
        (read_tum(&gt_path).unwrap(), read_tum(&est_path).unwrap())
    });
    let gt = read_tum(&gt_path).unwrap();
    let est = read_tum(&est_path).unwrap();
    println!(
        "  ({} ground-truth poses, {} estimated poses)",
        gt.len(),
        est.len()
    );
    for align in [AlignMode::Se3, AlignMode::Sim3, AlignMode::Posyaw] {
        let opts = EvalOptions {
            align,
            rpe: Some((1.0, RpeUnit::Frames)),
            ..Default::default()
        };
        time(&format!("evaluate {align} + RPE (1355 pairs)"), 50, || {
            evaluate(&gt, &est, &opts).unwrap()
        });
    }
    let seq_dir = shared.join("data/euroc/V1_01_micro");
    time("EurocSequence::open (V1_01_micro)", 10, || {
        EurocSequence::open(&seq_dir, &ReadOptions::default()).unwrap()
    });
    let seq = EurocSequence::open(&seq_dir, &ReadOptions::default()).unwrap();
    let cam0 = seq.cam0.as_ref().unwrap();
    time("decode one 752x480 PNG", 50, || {
        load_image(&cam0.frames[0].path, Some(&cam0.calib)).unwrap()
    });
}
