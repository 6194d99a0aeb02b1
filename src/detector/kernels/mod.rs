//! CPU kernels. Shapes were checked by the planner; kernels only index. Convolution (the cost of
//! a YOLO network) is in [`conv`]; this module holds the rest: pooling, resizing, concatenation
//! and splits, transposes, element-wise operations, activations and gathers.

use rayon::prelude::*;

use super::activation::{Act, bias_act};
use super::ir::{Bcast, BinKind, MAX_POOL_WIDTH, MAX_RANK, PoolParams};

mod conv;

pub use conv::{conv, gemm_rm, im2col_tile};

/// Max pooling with `-inf` padding (NCHW, `planes` = n * c).
pub fn maxpool(
    p: &PoolParams,
    x: &[f32],
    in_hw: (usize, usize),
    y: &mut [f32],
    out_hw: (usize, usize),
    threads: usize,
) {
    let ((h, w), (oh, ow)) = (in_hw, out_hw);
    let work = |(c, out): (usize, &mut [f32])| {
        let plane = &x[c * h * w..(c + 1) * h * w];
        // Separable: the maximum over the window's rows into `colmax` (a vectorisable running
        // max over whole rows), then over the window's columns.
        let mut colmax = [f32::NEG_INFINITY; MAX_POOL_WIDTH];
        let colmax = &mut colmax[..w];
        for oy in 0..oh {
            let y0 = (oy * p.sh) as isize - p.ph as isize;
            let (ya, yb) = (
                y0.max(0) as usize,
                ((y0 + p.kh as isize).min(h as isize)).max(0) as usize,
            );
            colmax.fill(f32::NEG_INFINITY);
            for iy in ya..yb {
                for (m, &v) in colmax.iter_mut().zip(&plane[iy * w..(iy + 1) * w]) {
                    *m = m.max(v);
                }
            }
            for (ox, o) in out[oy * ow..(oy + 1) * ow].iter_mut().enumerate() {
                let x0 = (ox * p.sw) as isize - p.pw as isize;
                let (xa, xb) = (
                    x0.max(0) as usize,
                    ((x0 + p.kw as isize).min(w as isize)).max(0) as usize,
                );
                *o = colmax[xa..xb.max(xa)]
                    .iter()
                    .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            }
        }
    };
    if threads > 1 {
        y.par_chunks_mut(oh * ow).enumerate().for_each(work);
    } else {
        y.chunks_mut(oh * ow).enumerate().for_each(work);
    }
}

/// Nearest resize of the last two axes with precomputed source rows and columns.
pub fn resize_nearest(x: &[f32], in_hw: (usize, usize), y: &mut [f32], rows: &[u32], cols: &[u32]) {
    let (h, w) = in_hw;
    let (oh, ow) = (rows.len(), cols.len());
    for (c, out) in y.chunks_mut(oh * ow).enumerate() {
        let plane = &x[c * h * w..(c + 1) * h * w];
        for (oy, &sy) in rows.iter().enumerate() {
            let src = &plane[sy as usize * w..(sy as usize + 1) * w];
            for (o, &sx) in out[oy * ow..(oy + 1) * ow].iter_mut().zip(cols) {
                *o = src[sx as usize];
            }
        }
    }
}

/// Copies one input of a concatenation along `axis` into `y` (of `out_shape`), starting at
/// `offset` along the axis.
pub fn concat_part(
    x: &[f32],
    shape: &[usize],
    axis: usize,
    out_shape: &[usize],
    offset: usize,
    y: &mut [f32],
    threads: usize,
) {
    let outer: usize = shape[..axis].iter().product();
    let inner: usize = shape[axis + 1..].iter().product();
    let chunk = shape[axis] * inner;
    let total = out_shape[axis] * inner;
    if chunk == 0 {
        return;
    }
    let work = |(g, ys): (usize, &mut [f32])| {
        for (i, yrow) in ys.chunks_mut(total).enumerate() {
            let o = g * ROWS + i;
            copy_small(
                &mut yrow[offset * inner..offset * inner + chunk],
                &x[o * chunk..(o + 1) * chunk],
            );
        }
    };
    if threads > 1 && outer * chunk >= 2 * PAR_CHUNK && outer >= 2 * ROWS {
        y[..outer * total]
            .par_chunks_mut(ROWS * total)
            .enumerate()
            .for_each(work);
    } else {
        y[..outer * total]
            .chunks_mut(ROWS * total)
            .enumerate()
            .for_each(work);
    }
}

/// Outer rows per task in concat/split.
const ROWS: usize = 256;

/// `dst.copy_from_slice(src)`, as a plain loop for the few-element rows of the Detect head's
/// concatenations (a `memcpy` call per 2 floats costs more than the copy).
#[inline]
fn copy_small(dst: &mut [f32], src: &[f32]) {
    if dst.len() < 16 {
        for (d, s) in dst.iter_mut().zip(src) {
            *d = *s;
        }
    } else {
        dst.copy_from_slice(src);
    }
}

/// Copies `k` entries of axis `axis` starting at `offset` out of `x` (of `shape`) into `y`.
#[allow(clippy::too_many_arguments)]
pub fn split_part(
    x: &[f32],
    shape: &[usize],
    axis: usize,
    offset: usize,
    k: usize,
    y: &mut [f32],
    threads: usize,
) {
    let outer: usize = shape[..axis].iter().product();
    let inner: usize = shape[axis + 1..].iter().product();
    let total = shape[axis] * inner;
    let chunk = k * inner;
    if chunk == 0 {
        return;
    }
    let work = |(g, ys): (usize, &mut [f32])| {
        for (i, yrow) in ys.chunks_mut(chunk).enumerate() {
            let src = (g * ROWS + i) * total + offset * inner;
            copy_small(yrow, &x[src..src + chunk]);
        }
    };
    if threads > 1 && outer * chunk >= 2 * PAR_CHUNK && outer >= 2 * ROWS {
        y[..outer * chunk]
            .par_chunks_mut(ROWS * chunk)
            .enumerate()
            .for_each(work);
    } else {
        y[..outer * chunk]
            .chunks_mut(ROWS * chunk)
            .enumerate()
            .for_each(work);
    }
}

/// General transpose: output axis `d` is input axis `perm[d]`. The innermost output axis runs
/// in a tight strided loop.
pub fn transpose(x: &[f32], shape: &[usize], perm: &[usize], y: &mut [f32]) {
    let rank = shape.len();
    if rank == 0 || rank > MAX_RANK {
        y.copy_from_slice(x);
        return;
    }
    let mut st = [0usize; MAX_RANK];
    let mut acc = 1;
    for d in (0..rank).rev() {
        st[d] = acc;
        acc *= shape[d];
    }
    let mut out = [0usize; MAX_RANK];
    let mut ost = [0usize; MAX_RANK];
    for d in 0..rank {
        out[d] = shape[perm[d]];
        ost[d] = st[perm[d]];
    }
    let inner = out[rank - 1];
    let inner_stride = ost[rank - 1];
    if inner == 0 {
        return;
    }
    let mut coord = [0usize; MAX_RANK];
    let mut base = 0usize;
    for row in y.chunks_mut(inner) {
        for (i, o) in row.iter_mut().enumerate() {
            *o = x[base + i * inner_stride];
        }
        for d in (0..rank - 1).rev() {
            coord[d] += 1;
            base += ost[d];
            if coord[d] < out[d] {
                break;
            }
            base -= coord[d] * ost[d];
            coord[d] = 0;
        }
    }
}

/// `[b, r, c] -> [b, c, r]` in stripes of 16 columns: each input cache line is read once and
/// each stripe's output rows (contiguous, a few KiB) are written once; stripes are spread over
/// the pool when `threads > 1`.
pub fn transpose_2d(x: &[f32], (b, r, c): (usize, usize, usize), y: &mut [f32], threads: usize) {
    const T: usize = 16;
    if r == 0 || c == 0 {
        return;
    }
    for n in 0..b {
        let xs = &x[n * r * c..(n + 1) * r * c];
        let ys = &mut y[n * r * c..(n + 1) * r * c];
        let stripe = |(s, out): (usize, &mut [f32])| {
            let j0 = s * T;
            let w = out.len() / r;
            for i in 0..r {
                let row = &xs[i * c + j0..i * c + j0 + w];
                for (dj, &v) in row.iter().enumerate() {
                    out[dj * r + i] = v;
                }
            }
        };
        if threads > 1 && r * c >= 2 * PAR_CHUNK {
            ys.par_chunks_mut(T * r).enumerate().for_each(stripe);
        } else {
            ys.chunks_mut(T * r).enumerate().for_each(stripe);
        }
    }
}

/// Elements per rayon task in the elementwise passes (large enough to amortise a task).
const PAR_CHUNK: usize = 32_768;

fn binary_serial(kind: BinKind, bcast: &Bcast, a: &[f32], b: &[f32], y: &mut [f32]) {
    match bcast {
        Bcast::Same => match kind {
            BinKind::Add => y
                .iter_mut()
                .zip(a.iter().zip(b))
                .for_each(|(o, (x, z))| *o = x + z),
            BinKind::Mul => y
                .iter_mut()
                .zip(a.iter().zip(b))
                .for_each(|(o, (x, z))| *o = x * z),
            _ => y
                .iter_mut()
                .zip(a.iter().zip(b))
                .for_each(|(o, (x, z))| *o = kind.apply(*x, *z)),
        },
        Bcast::ScalarA => y
            .iter_mut()
            .zip(b)
            .for_each(|(o, z)| *o = kind.apply(a[0], *z)),
        Bcast::ScalarB => {
            let s = b[0];
            match kind {
                BinKind::Mul => y.iter_mut().zip(a).for_each(|(o, x)| *o = x * s),
                BinKind::Add => y.iter_mut().zip(a).for_each(|(o, x)| *o = x + s),
                BinKind::Pow if s == 2.0 => y.iter_mut().zip(a).for_each(|(o, x)| *o = x * x),
                _ => y
                    .iter_mut()
                    .zip(a)
                    .for_each(|(o, x)| *o = kind.apply(*x, s)),
            }
        }
        Bcast::RepeatB(inner) => {
            for ((yc, ac), &z) in y.chunks_mut(*inner).zip(a.chunks(*inner)).zip(b) {
                match kind {
                    BinKind::Mul => yc.iter_mut().zip(ac).for_each(|(o, x)| *o = x * z),
                    BinKind::Add => yc.iter_mut().zip(ac).for_each(|(o, x)| *o = x + z),
                    _ => yc
                        .iter_mut()
                        .zip(ac)
                        .for_each(|(o, x)| *o = kind.apply(*x, z)),
                }
            }
        }
        Bcast::RepeatA(inner) => {
            for ((yc, bc), &x) in y.chunks_mut(*inner).zip(b.chunks(*inner)).zip(a) {
                yc.iter_mut()
                    .zip(bc)
                    .for_each(|(o, z)| *o = kind.apply(x, *z));
            }
        }
        Bcast::Index(ia, ib) => {
            for ((o, &i), &j) in y.iter_mut().zip(ia).zip(ib) {
                *o = kind.apply(a[i as usize], b[j as usize]);
            }
        }
    }
}

/// Elementwise binary op (chunks spread over the pool when large and `threads > 1`).
pub fn binary(kind: BinKind, bcast: &Bcast, a: &[f32], b: &[f32], y: &mut [f32], threads: usize) {
    if threads <= 1 || y.len() < 2 * PAR_CHUNK || matches!(bcast, Bcast::Index(..)) {
        return binary_serial(kind, bcast, a, b, y);
    }
    if let Bcast::RepeatA(inner) | Bcast::RepeatB(inner) = *bcast {
        // Whole runs per task, so each task sees its own slice of the small input.
        let runs = (PAR_CHUNK / inner).max(1);
        let (big, small) = if matches!(bcast, Bcast::RepeatB(_)) {
            (a, b)
        } else {
            (b, a)
        };
        y.par_chunks_mut(runs * inner)
            .zip(big.par_chunks(runs * inner))
            .zip(small.par_chunks(runs))
            .for_each(|((yc, gc), sc)| match bcast {
                Bcast::RepeatB(_) => binary_serial(kind, bcast, gc, sc, yc),
                _ => binary_serial(kind, bcast, sc, gc, yc),
            });
        return;
    }
    y.par_chunks_mut(PAR_CHUNK).enumerate().for_each(|(i, yc)| {
        let r = i * PAR_CHUNK..i * PAR_CHUNK + yc.len();
        let (ac, bc) = match bcast {
            Bcast::Same => (&a[r.clone()], &b[r]),
            Bcast::ScalarA => (a, &b[r]),
            _ => (&a[r], b),
        };
        binary_serial(kind, bcast, ac, bc, yc)
    });
}

/// Standalone activation (one not fused into a convolution).
pub fn activation(act: Act, x: &[f32], y: &mut [f32], threads: usize) {
    let work = |(yc, xc): (&mut [f32], &[f32])| {
        yc.copy_from_slice(xc);
        bias_act(yc, 0.0, act);
    };
    if threads > 1 && y.len() >= 2 * PAR_CHUNK {
        y.par_chunks_mut(PAR_CHUNK)
            .zip(x.par_chunks(PAR_CHUNK))
            .for_each(work);
    } else {
        work((y, x));
    }
}

/// Mean of each plane of `hw` values (`y[i]` = mean of `x[i * hw..(i + 1) * hw]`), summed in
/// `f64` so a large plane loses nothing to rounding.
/// Eight running sums, so the adds are not one dependency chain (one sum cost ~4 cycles per
/// value: the SE pools were 6 % of yznet-yolov5-tiny's time).
pub fn global_avg_pool(x: &[f32], hw: usize, y: &mut [f32]) {
    let scale = 1.0 / hw.max(1) as f64;
    for (o, plane) in y.iter_mut().zip(x.chunks(hw.max(1))) {
        let mut acc = [0f64; 8];
        let lanes = plane.chunks_exact(8);
        let rest: f64 = lanes.remainder().iter().map(|&v| v as f64).sum();
        for c in lanes {
            for (a, &v) in acc.iter_mut().zip(c) {
                *a += v as f64;
            }
        }
        *o = ((acc.iter().sum::<f64>() + rest) * scale) as f32;
    }
}

/// `y[i] = x[index[i]]`.
pub fn gather(x: &[f32], index: &[u32], y: &mut [f32]) {
    for (o, &i) in y.iter_mut().zip(index) {
        *o = x[i as usize];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repeat_broadcast_and_global_pool_match_naive() {
        use crate::detector::tensor::broadcast_index;
        // [2, 3, 5, 7] * [2, 3, 1, 1] (the SE gate) and [1, 3, 1, 1] - [1, 3, 4, 4].
        for (big, small, kind) in [
            (vec![2, 3, 5, 7], vec![2, 3, 1, 1], BinKind::Mul),
            (vec![2, 3, 5, 7], vec![2, 3, 1, 1], BinKind::Add),
            (vec![1, 3, 4, 4], vec![1, 3, 1, 1], BinKind::Sub),
            (vec![1, 64, 40, 40], vec![64, 1, 1], BinKind::Mul),
        ] {
            let (nb, ns): (usize, usize) = (big.iter().product(), small.iter().product());
            let xb: Vec<f32> = (0..nb).map(|i| (i as f32 * 0.37).sin()).collect();
            let xs: Vec<f32> = (0..ns).map(|i| 0.5 + i as f32 * 0.25).collect();
            let (ib, is) = (broadcast_index(&big, &big), broadcast_index(&small, &big));
            let inner = nb / ns;
            for threads in [1, 2] {
                for small_first in [false, true] {
                    let (a, b, bc) = if small_first {
                        (&xs, &xb, Bcast::RepeatA(inner))
                    } else {
                        (&xb, &xs, Bcast::RepeatB(inner))
                    };
                    let mut y = vec![f32::NAN; nb];
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap();
                    pool.install(|| binary(kind, &bc, a, b, &mut y, threads));
                    for i in 0..nb {
                        let (u, v) = (xb[ib[i]], xs[is[i]]);
                        let want = if small_first {
                            kind.apply(v, u)
                        } else {
                            kind.apply(u, v)
                        };
                        assert_eq!(y[i], want, "{big:?} {small:?} {kind:?} at {i}");
                    }
                }
            }
        }
        let x: Vec<f32> = (0..2 * 3 * 49).map(|i| (i % 11) as f32 - 4.0).collect();
        let mut y = vec![0.0; 6];
        global_avg_pool(&x, 49, &mut y);
        for (c, v) in y.iter().enumerate() {
            let want = x[c * 49..(c + 1) * 49].iter().sum::<f32>() / 49.0;
            assert!((v - want).abs() < 1e-6, "{c}: {v} vs {want}");
        }
    }

    #[test]
    fn maxpool_pads_with_neg_inf() {
        let p = PoolParams {
            kh: 3,
            kw: 3,
            sh: 1,
            sw: 1,
            ph: 1,
            pw: 1,
        };
        let x: Vec<f32> = vec![-5.0, -1.0, -3.0, -4.0];
        let mut y = vec![0.0; 4];
        maxpool(&p, &x, (2, 2), &mut y, (2, 2), 1);
        assert_eq!(y, vec![-1.0; 4]);
    }

    #[test]
    fn maxpool_matches_naive() {
        for (k, st, pad, h, w) in [(5, 1, 2, 9, 11), (3, 2, 1, 8, 7), (2, 2, 0, 6, 6)] {
            let p = PoolParams {
                kh: k,
                kw: k,
                sh: st,
                sw: st,
                ph: pad,
                pw: pad,
            };
            let (oh, ow) = ((h + 2 * pad - k) / st + 1, (w + 2 * pad - k) / st + 1);
            let x: Vec<f32> = (0..2 * h * w)
                .map(|i| ((i * 7919 % 97) as f32) - 50.0)
                .collect();
            let mut y = vec![0.0; 2 * oh * ow];
            maxpool(&p, &x, (h, w), &mut y, (oh, ow), 1);
            for c in 0..2 {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut m = f32::NEG_INFINITY;
                        for ky in 0..k {
                            for kx in 0..k {
                                let (iy, ix) = (
                                    (oy * st + ky) as isize - pad as isize,
                                    (ox * st + kx) as isize - pad as isize,
                                );
                                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                    m = m.max(x[c * h * w + iy as usize * w + ix as usize]);
                                }
                            }
                        }
                        assert_eq!(y[(c * oh + oy) * ow + ox], m);
                    }
                }
            }
        }
    }

    #[test]
    fn transpose_matches_index_map() {
        let shape = [2, 3, 4, 5];
        let perm = [0, 2, 3, 1];
        let x: Vec<f32> = (0..120).map(|i| i as f32).collect();
        let mut y = vec![0.0; 120];
        transpose(&x, &shape, &perm, &mut y);
        let (_, idx) = crate::detector::tensor::transpose_index(&shape, &perm);
        let want: Vec<f32> = idx.iter().map(|&i| x[i]).collect();
        assert_eq!(y, want);
        // The Detect head's permutation, as a blocked batched 2-D transpose.
        use crate::detector::tensor::as_batched_2d;
        for (shape, perm) in [
            (vec![1, 3, 5, 4, 7], vec![0, 1, 3, 4, 2]),
            (vec![2, 19, 33], vec![0, 2, 1]),
            (vec![19, 1, 33], vec![2, 1, 0]),
        ] {
            let n: usize = shape.iter().product();
            let x: Vec<f32> = (0..n).map(|i| i as f32).collect();
            let mut y = vec![0.0; n];
            let b = as_batched_2d(&shape, &perm).expect("a batched 2-D transpose");
            transpose_2d(&x, b, &mut y, 1);
            let mut y2 = vec![0.0; n];
            transpose_2d(&x, b, &mut y2, 2);
            assert_eq!(y, y2);
            let (_, idx) = crate::detector::tensor::transpose_index(&shape, &perm);
            let want: Vec<f32> = idx.iter().map(|&i| x[i]).collect();
            assert_eq!(y, want, "{shape:?} {perm:?}");
        }
        assert_eq!(as_batched_2d(&[2, 3, 4], &[1, 0, 2]), None);
    }
}
