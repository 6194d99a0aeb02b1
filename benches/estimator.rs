//! The sliding-window estimator alone, at several window sizes, on identical input.
//!
//! The front end runs once over a sequence and its features are recorded; every estimator run
//! then replays the same features and IMU, so the figures differ only by the estimator's own
//! work (and the machine's noise: each configuration is repeated, interleaved, and the median of
//! the per-run medians is printed). The per-frame time is what `rpeod euroc --json` reports as
//! `estimator_ms`: solve (LM, outliers, covariance) + marginalisation.
//!
//! Run: `cargo bench --bench estimator` (a 20 s simulated hall-easy flight is rendered into
//! `target/bench-estimator/` on the first run), or set `RPEOD_BENCH_SEQ` to an ASL folder.
//! `RPEOD_BENCH_WINDOWS=10,12,15` picks the window sizes, `RPEOD_BENCH_REPS` the repetitions,
//! `RPEOD_BENCH_CONFIGS=a.toml,b.toml` runs each configuration's `[estimator]` (interleaved with
//! the others) instead of the defaults, and `RPEOD_BENCH_TRAP_ALLOCS=N` prints a backtrace of each
//! of the first N allocations after the warm-up quarter.
//! The replay figures cover everything the estimator does per frame, preintegration included;
//! "CPU" is the thread's CPU time (the minimum over the runs); allocations are counted by a
//! counting global allocator.

use std::path::PathBuf;
use std::time::Instant;

use rpeod::dataset::{EurocSequence, ReadOptions, Trajectory};
use rpeod::estimator::EstimatorParams;
use rpeod::eval::{AlignMode, EvalOptions, evaluate};
use rpeod::sim::{SimOptions, simulate};
use rpeod::vio::{VioCore, imu_params};

#[path = "../tests/common/counting_alloc.rs"]
mod counting_alloc;
#[path = "../tests/common/recorded.rs"]
mod recorded;
use recorded::{Recorded, record_frontend};

/// One replay: per-frame median and p95, replay wall and CPU ms, ATE m, allocations per frame
/// over the whole replay and over its last three quarters (once the window and its buffers
/// have reached their working size).
type Run = (f64, f64, f64, f64, f64, f64, f64);

fn sequence() -> PathBuf {
    if let Ok(p) = std::env::var("RPEOD_BENCH_SEQ") {
        return PathBuf::from(p);
    }
    let dir =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/bench-estimator/hall-easy-20s");
    if !dir
        .join("mav0/state_groundtruth_estimate0/data.csv")
        .is_file()
    {
        println!("rendering a 20 s hall-easy flight into {}", dir.display());
        let opts = SimOptions {
            motion: rpeod::sim::MotionSource::Scenario(rpeod::sim::scenarios::Scenario::HallEasy),
            seconds: 20.0,
            photos: rpeod::shared::shared_dir().map(|s| s.join("data/images")),
            ..SimOptions::default()
        };
        simulate(&dir, &opts, &|_, _| {}).expect("simulate");
    }
    dir
}

/// CPU time of this thread, ms: less sensitive than wall time to other jobs on a shared machine.
fn thread_cpu_ms() -> f64 {
    let ts = nix::time::clock_gettime(nix::time::ClockId::CLOCK_THREAD_CPUTIME_ID)
        .expect("CLOCK_THREAD_CPUTIME_ID");
    ts.tv_sec() as f64 * 1e3 + ts.tv_nsec() as f64 * 1e-6
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let dir = sequence();
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).expect("open the sequence");
    let recording = record_frontend(&seq);
    let (stereo, rig) = (recording.stereo, recording.rig);
    let frames = recording.frames();
    println!(
        "{}: {frames} frames of recorded features ({})",
        seq.name,
        if stereo { "stereo" } else { "mono" }
    );
    let windows: Vec<usize> = std::env::var("RPEOD_BENCH_WINDOWS")
        .unwrap_or_else(|_| "10,12,15".into())
        .split(',')
        .map(|w| {
            w.trim()
                .parse()
                .expect("RPEOD_BENCH_WINDOWS: comma-separated counts")
        })
        .collect();
    let reps: usize = std::env::var("RPEOD_BENCH_REPS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(3);
    // (label, estimator parameters) of every configuration to compare.
    let configs: Vec<(String, EstimatorParams)> = match std::env::var("RPEOD_BENCH_CONFIGS") {
        Ok(list) => list
            .split(',')
            .map(|p| {
                let c = rpeod::config::Config::load(std::path::Path::new(p.trim()))
                    .unwrap_or_else(|e| panic!("RPEOD_BENCH_CONFIGS: {e}"));
                (p.trim().to_string(), c.estimator)
            })
            .collect(),
        Err(_) => vec![("defaults".into(), EstimatorParams::default())],
    };
    let imu = imu_params(&seq);
    let gt = seq.groundtruth_trajectory();

    // Backtraces of the first N allocations once warmed up (stderr), to find them.
    let trap_allocs: Option<usize> = std::env::var("RPEOD_BENCH_TRAP_ALLOCS")
        .ok()
        .and_then(|n| n.parse().ok());
    let cases: Vec<(usize, usize)> = (0..configs.len())
        .flat_map(|c| windows.iter().map(move |&w| (c, w)))
        .collect();
    let mut results: Vec<Vec<Run>> = vec![Vec::new(); cases.len()];
    for _ in 0..reps {
        for (wi, &(ci, w)) in cases.iter().enumerate() {
            let params = EstimatorParams {
                window_size: w,
                mono: !stereo,
                ..configs[ci].1
            };
            let mut core = VioCore::new(params, rig, imu);
            let mut per_frame = Vec::with_capacity(frames);
            let mut traj = Trajectory::default();
            let mut record = |core: &VioCore, o: rpeod::estimator::EstimatorOutput| {
                let t = core.estimator().timing();
                per_frame.push(t.solve_ms + t.marginalise_ms);
                traj.push(o.t_ns, o.state.pose());
            };
            let start = Instant::now();
            let cpu0 = thread_cpu_ms();
            let allocs0 = counting_alloc::allocations();
            let warm = frames / 4;
            let (mut seen, mut allocs_warm) = (0, 0);
            for r in &recording.inputs {
                match r {
                    Recorded::Imu(s) => {
                        if let (Some(o), _) = core.push_imu(s).expect("imu") {
                            record(&core, o);
                        }
                    }
                    Recorded::Frame(f) => {
                        seen += 1;
                        if seen == warm + 1 {
                            allocs_warm = counting_alloc::allocations();
                            if let Some(n) = trap_allocs {
                                counting_alloc::trap_next(n);
                            }
                        }
                        if let Some(o) = core.push_frame(f).expect("frame") {
                            record(&core, o);
                        }
                    }
                }
            }
            let wall = start.elapsed().as_secs_f64() * 1e3;
            let cpu = thread_cpu_ms() - cpu0;
            let allocs_end = counting_alloc::allocations();
            let allocs = (allocs_end - allocs0) as f64 / frames as f64;
            let allocs_steady = (allocs_end - allocs_warm) as f64 / (frames - warm) as f64;
            let ate = evaluate(
                &gt,
                &traj,
                &EvalOptions {
                    align: AlignMode::Se3,
                    ..EvalOptions::default()
                },
            )
            .map_or(f64::NAN, |e| e.report.ate_rmse_m);
            let median = percentile(&mut per_frame, 0.5);
            let p95 = percentile(&mut per_frame, 0.95);
            results[wi].push((median, p95, wall, cpu, ate, allocs, allocs_steady));
        }
    }
    for (wi, &(ci, w)) in cases.iter().enumerate() {
        let r = &mut results[wi];
        let mut med: Vec<f64> = r.iter().map(|x| x.0).collect();
        let mut p95: Vec<f64> = r.iter().map(|x| x.1).collect();
        let mut wall: Vec<f64> = r.iter().map(|x| x.2).collect();
        let mut cpu: Vec<f64> = r.iter().map(|x| x.3).collect();
        println!(
            "{}, window {w:>2}: estimator median {:>6.3} ms  p95 {:>6.3} ms  replay {:>7.3} ms/frame wall, {:>7.3} ms/frame CPU (min)  ATE {:.4} m  {:.1} allocations/frame ({:.2} after the first quarter)  ({reps} runs)",
            configs[ci].0,
            percentile(&mut med, 0.5),
            percentile(&mut p95, 0.5),
            percentile(&mut wall, 0.5) / frames as f64,
            percentile(&mut cpu, 0.0) / frames as f64,
            r[0].4,
            r[0].5,
            r[0].6,
        );
    }
}
