//! The convolution GEMM on the detector's real shapes: the AVX-512 micro-kernel
//! (`detector::microkernel`, bias and activation in registers) against the `gemm` crate's path
//! (`kernels::gemm_rm` followed by the `bias_act` pass), side by side in one run.
//!
//! The shapes are those the CPU engine hands either kernel for YOLOv5n (the shared model, at
//! 640x640 or `RPEOD_BENCH_SIZE`): for every non-depthwise convolution, one GEMM per group and
//! per column tile, `m` = output channels of the group, `k` = im2col rows, `n` = tile width, with
//! the right-hand side read in place for pointwise convolutions (row stride = the map size).
//! Each distinct shape runs single-threaded on identical random data, the two kernels
//! interleaved, `RPEOD_BENCH_REPS` times (default 15); the median per call is printed, and the
//! per-inference total weights each shape by how often the network calls it. The two results
//! are compared elementwise so neither kernel can skip work.
//!
//! Run: `cargo bench --bench gemm` (needs `../shared/models/yolov5n/yolov5n.onnx` or
//! `RPEOD_SHARED`; prints why and exits without it, or without AVX-512 on the CPU).

use std::collections::BTreeMap;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rpeod::detector::activation::{Act, bias_act};
use rpeod::detector::ir::Op;
use rpeod::detector::{Plan, PlanOptions};

/// One GEMM the engine runs: (m, n, k, rhs row stride, activation name).
type Shape = (usize, usize, usize, usize, &'static str);

fn shapes(plan: &Plan) -> BTreeMap<Shape, (usize, Act)> {
    let mut out: BTreeMap<Shape, (usize, Act)> = BTreeMap::new();
    for s in &plan.steps {
        let Op::Conv(p) = &s.op else { continue };
        if p.is_depthwise() {
            continue;
        }
        let ohw = p.oh * p.ow;
        let nb = p.tile_cols();
        for j0 in (0..ohw).step_by(nb) {
            let n = nb.min(ohw - j0);
            let ldb = if p.is_pointwise() { ohw } else { n };
            let key = (p.cout / p.group, n, p.k_per_group(), ldb, p.act.name());
            out.entry(key).or_insert((0, p.act)).0 += p.group * p.n;
        }
    }
    out
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[cfg(all(target_arch = "x86_64", rpeod_avx512))]
fn main() {
    use rpeod::detector::{kernels, microkernel};

    if !microkernel::available() {
        println!("SKIPPED: this CPU has no AVX-512F; the micro-kernel cannot run");
        return;
    }
    let Some(model) = rpeod::shared::shared_dir().map(|d| d.join("models/yolov5n/yolov5n.onnx"))
    else {
        println!("SKIPPED: no shared folder (set RPEOD_SHARED)");
        return;
    };
    let size: usize = std::env::var("RPEOD_BENCH_SIZE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(640);
    let reps: usize = std::env::var("RPEOD_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(15)
        .max(1);
    let onnx = rpeod::detector::onnx::load_model(&model).expect("load yolov5n");
    let opts = PlanOptions {
        input_hw: Some((size, size)),
    };
    let plan = Plan::new(&onnx, &opts).expect("plan yolov5n");
    let shapes = shapes(&plan);
    println!(
        "yolov5n {size}x{size}: {} distinct GEMM shapes, {} calls per inference; {reps} reps, \
         1 thread, median us per call",
        shapes.len(),
        shapes.values().map(|v| v.0).sum::<usize>()
    );
    println!(
        "{:>5} {:>5} {:>5} {:>5} {:>5} {:>6} {:>10} {:>10} {:>6}",
        "m", "n", "k", "ldb", "act", "calls", "micro_us", "gemm_us", "ratio"
    );
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut total_micro, mut total_gemm) = (0.0, 0.0);
    for (&(m, n, k, ldb, act_name), &(calls, act)) in &shapes {
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-0.5..0.5)).collect();
        let b: Vec<f32> = (0..k * ldb).map(|_| rng.random_range(-1.0..1.0)).collect();
        let bias: Vec<f32> = (0..m).map(|_| rng.random_range(-0.1..0.1)).collect();
        let ldc = n;
        let (mut c_micro, mut c_gemm) = (vec![0.0f32; m * ldc], vec![0.0f32; m * ldc]);
        let run_micro = |c: &mut [f32]| {
            // SAFETY: AVX-512F checked above; A is m x k, B k x n with row stride ldb >= n,
            // C m x n with row stride ldc, bias m values, all allocated above and disjoint.
            unsafe {
                microkernel::gemm_bias_act(
                    m,
                    n,
                    k,
                    a.as_ptr(),
                    k,
                    b.as_ptr(),
                    ldb,
                    c.as_mut_ptr(),
                    ldc,
                    bias.as_ptr(),
                    act,
                )
            }
        };
        let run_gemm = |c: &mut [f32]| {
            // SAFETY: as above.
            unsafe {
                kernels::gemm_rm(
                    m,
                    n,
                    k,
                    c.as_mut_ptr(),
                    ldc,
                    a.as_ptr(),
                    k,
                    b.as_ptr(),
                    ldb,
                    1,
                )
            };
            for (row, &bv) in c.chunks_mut(ldc).zip(&bias) {
                bias_act(&mut row[..n], bv, act);
            }
        };
        // Warm-up (and the check that both compute the same thing).
        run_micro(&mut c_micro);
        run_gemm(&mut c_gemm);
        let scale = c_gemm.iter().fold(1.0f32, |s, v| s.max(v.abs()));
        let err = c_micro
            .iter()
            .zip(&c_gemm)
            .fold(0.0f32, |e, (x, y)| e.max((x - y).abs()));
        assert!(
            err <= 1e-4 * scale,
            "m {m} n {n} k {k}: kernels differ by {err} (scale {scale})"
        );
        let (mut tm, mut tg) = (Vec::new(), Vec::new());
        for _ in 0..reps {
            let t = Instant::now();
            run_micro(&mut c_micro);
            tm.push(t.elapsed().as_secs_f64() * 1e6);
            let t = Instant::now();
            run_gemm(&mut c_gemm);
            tg.push(t.elapsed().as_secs_f64() * 1e6);
        }
        std::hint::black_box((&c_micro, &c_gemm));
        let (um, ug) = (median(&mut tm), median(&mut tg));
        total_micro += um * calls as f64;
        total_gemm += ug * calls as f64;
        println!(
            "{m:>5} {n:>5} {k:>5} {ldb:>5} {act_name:>5} {calls:>6} {um:>10.1} {ug:>10.1} {:>6.2}",
            ug / um
        );
    }
    println!(
        "per inference (GEMM + bias/activation, 1 thread): micro-kernel {:.1} ms, gemm crate \
         {:.1} ms, ratio {:.2}",
        total_micro / 1e3,
        total_gemm / 1e3,
        total_gemm / total_micro
    );
}

#[cfg(not(all(target_arch = "x86_64", rpeod_avx512)))]
fn main() {
    let _ = (shapes, median);
    println!("SKIPPED: built without AVX-512 support (rustc older than 1.89 or not x86_64)");
}
