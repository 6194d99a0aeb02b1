//! Convolution, the whole cost of a YOLO network, as a GEMM: `W[cout, k] x col[k, hw]`, where
//! `col` is the input itself for 1x1 stride-1 convolutions and an im2col matrix otherwise. The
//! GEMM is one of the micro-kernels with bias and activation in registers: AVX-512 on `col` as
//! it is (`bias_act_kernel`), else AVX2 + FMA on `col` packed into panels in the thread's
//! scratch, the im2col rows written straight into them (`conv_tile_packed`); below AVX2 or with
//! `RPEOD_SIMD=portable`, the `gemm` crate's blocked kernels followed by one bias + activation
//! pass over each output row (that path allocates its packing buffers per call). Depthwise convolutions run directly (a GEMM with
//! one row per group is all overhead). Work is split over the calling rayon pool: GEMM threads
//! inside `gemm`, rows of im2col and of the output pass with `par_chunks`.

use rayon::prelude::*;

use super::PAR_CHUNK;
use crate::detector::activation::bias_act;
use crate::detector::ir::ConvParams;

/// `dst[m, n] = lhs[m, k] x rhs[k, n]`, all row-major with the given row strides: the `gemm`
/// crate's path of the convolution (public for `benches/gemm.rs`).
///
/// # Safety
/// `dst` must be valid for writes at `i * dst_rs + j` (`i < m`, `j < n`), `lhs` for reads at
/// `i * lhs_rs + l` and `rhs` at `l * rhs_rs + j` (`l < k`), and `dst` must not overlap either.
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_rm(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    lhs: *const f32,
    lhs_rs: usize,
    rhs: *const f32,
    rhs_rs: usize,
    threads: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: forwarded to the caller.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            false,
            lhs,
            1,
            lhs_rs as isize,
            rhs,
            1,
            rhs_rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// im2col of output columns `j0..j0 + nb` of one image into `col` (`[cin * kh * kw, nb]`):
/// row `(c * kh + ky) * kw + kx`, column `j - j0` for output pixel `j = oy * ow + ox`.
pub fn im2col_tile(
    p: &ConvParams,
    x: &[f32],
    j0: usize,
    nb: usize,
    col: &mut [f32],
    threads: usize,
) {
    let rows = p.cin * p.kh * p.kw;
    let col = &mut col[..rows * nb];
    if threads > 1 && rows * nb >= 2 * PAR_CHUNK {
        let per = rows.div_ceil(threads * 2);
        col.par_chunks_mut(per * nb)
            .enumerate()
            .for_each(|(t, part)| im2col_rows(p, x, j0, nb, t * per, part));
    } else {
        im2col_rows(p, x, j0, nb, 0, col);
    }
}

/// Rows `r0..` of an im2col tile (as many as `col` holds). Inlined, so the packed AVX2 path
/// gets an AVX2 build of it.
#[inline(always)]
fn im2col_rows(p: &ConvParams, x: &[f32], j0: usize, nb: usize, r0: usize, col: &mut [f32]) {
    let kk = p.kh * p.kw;
    let j1 = j0 + nb;
    for (r, row) in col.chunks_mut(nb).enumerate() {
        let r = r0 + r;
        let (c, ky, kx) = (r / kk, (r % kk) / p.kw, r % p.kw);
        let plane = &x[c * p.h * p.w..(c + 1) * p.h * p.w];
        let x0 = kx * p.dw;
        // Output columns whose input column lies inside the image.
        let lo = p.pw.saturating_sub(x0).div_ceil(p.sw).min(p.ow);
        let hi = ((p.w + p.pw).saturating_sub(x0))
            .div_ceil(p.sw)
            .clamp(lo, p.ow);
        let mut j = j0;
        while j < j1 {
            let (oy, ox0) = (j / p.ow, j % p.ow);
            let ox1 = (ox0 + (j1 - j)).min(p.ow);
            let out = &mut row[j - j0..j - j0 + (ox1 - ox0)];
            j += ox1 - ox0;
            let iy = (oy * p.sh + ky * p.dh) as isize - p.ph as isize;
            if iy < 0 || iy >= p.h as isize {
                out.fill(0.0);
                continue;
            }
            let src = &plane[iy as usize * p.w..(iy as usize + 1) * p.w];
            let (a, b) = (lo.clamp(ox0, ox1), hi.clamp(ox0, ox1));
            out[..a - ox0].fill(0.0);
            out[b - ox0..].fill(0.0);
            let seg = &mut out[a - ox0..b - ox0];
            if p.sw == 1 {
                let s0 = a + x0 - p.pw;
                seg.copy_from_slice(&src[s0..s0 + (b - a)]);
            } else if a < b {
                let start = a * p.sw + x0 - p.pw;
                strided_copy(&src[start..], p.sw, seg);
            }
        }
    }
}

/// `dst[i] = src[i * stride]`; stride 2 (every downsampling convolution) as a vectorisable
/// de-interleave.
#[inline(always)]
fn strided_copy(src: &[f32], stride: usize, dst: &mut [f32]) {
    if stride == 2 {
        let pairs = (src.len() / 2).min(dst.len());
        for (o, pair) in dst[..pairs].iter_mut().zip(src.chunks_exact(2)) {
            *o = pair[0];
        }
        for (i, o) in dst[pairs..].iter_mut().enumerate() {
            *o = src[(pairs + i) * 2];
        }
    } else {
        for (o, v) in dst.iter_mut().zip(src.iter().step_by(stride)) {
            *o = *v;
        }
    }
}

/// A raw output pointer shared by tasks that write disjoint columns.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: tasks write disjoint elements (distinct column tiles); see `conv_tile`.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// The element `off` past the start (a method, so closures capture the `Sync` wrapper).
    fn at(self, off: usize) -> *mut f32 {
        self.0.wrapping_add(off)
    }
}

/// A GEMM with bias and activation in registers, `C = act(A x B + bias)` (the micro-kernels'
/// signature).
type BiasActKernel = unsafe fn(
    usize,
    usize,
    usize,
    *const f32,
    usize,
    *const f32,
    usize,
    *mut f32,
    usize,
    *const f32,
    crate::detector::activation::Act,
);

/// The unpacked micro-kernel, where this CPU and [`crate::simd::level`] allow AVX-512; `None`
/// leaves the convolution to the packed AVX2 path ([`packed_avx2`]) or the `gemm` crate.
fn bias_act_kernel() -> Option<BiasActKernel> {
    #[cfg(all(target_arch = "x86_64", rpeod_avx512))]
    if crate::detector::microkernel::available() {
        return Some(crate::detector::microkernel::gemm_bias_act);
    }
    None
}

/// Whether the convolution GEMM runs on packed panels ([`packed_avx2`]): AVX2 + FMA and not
/// the AVX-512 kernel.
fn packed_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    if bias_act_kernel().is_none() && crate::detector::microkernel_avx2::available() {
        return true;
    }
    false
}

/// Floats a thread's scratch holds beyond [`ConvParams::scratch_len`]'s packed panels and
/// row, so the panels can start on a 64-byte line.
#[cfg(target_arch = "x86_64")]
const PACK_ALIGN_SLACK: usize = crate::detector::ir::PACK_ALIGN_SLACK;

/// Packs group `g`'s rows of the GEMM right-hand side for output columns `j0..j0 + nb` into
/// panels (`microkernel_avx2::pack_row`): rows of the input itself when pointwise, else each
/// im2col row built in `row_buf` (`nb` floats) and scattered into the panels while it is in
/// L1. With threads, each takes whole panels (and their part of the row buffer).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
fn pack_tile(
    p: &ConvParams,
    x: &[f32],
    g: usize,
    j0: usize,
    nb: usize,
    dst: &mut [f32],
    row_buf: &mut [f32],
    threads: usize,
) {
    use crate::detector::microkernel_avx2::{NR, pack_row};
    let kg = p.k_per_group();
    let panels = nb.div_ceil(NR);
    /// Panels `s0..` (as many as `part` holds); compiled for AVX2, which the copies and the
    /// stride-2 de-interleave of im2col use (the crate's baseline is SSE2).
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    fn pack_part(
        p: &ConvParams,
        x: &[f32],
        g: usize,
        j0: usize,
        nb: usize,
        s0: usize,
        part: &mut [f32],
        buf: &mut [f32],
    ) {
        let (kg, ohw) = (p.k_per_group(), p.oh * p.ow);
        let c0 = j0 + s0 * NR;
        let nc = (nb - s0 * NR).min(part.len() / (kg * NR) * NR);
        if p.is_pointwise() {
            for r in 0..kg {
                let row = &x[(g * kg + r) * ohw + c0..][..nc];
                pack_row(row, r, kg, part);
            }
        } else {
            for r in 0..kg {
                im2col_rows(p, x, c0, nc, g * kg + r, &mut buf[..nc]);
                pack_row(&buf[..nc], r, kg, part);
            }
        }
    }
    // SAFETY: the packed path runs only where AVX2 and FMA are available (`packed_avx2`).
    let pack = |s0: usize, part: &mut [f32], buf: &mut [f32]| unsafe {
        pack_part(p, x, g, j0, nb, s0, part, buf)
    };
    let dst = &mut dst[..panels * kg * NR];
    let row_buf = &mut row_buf[..panels * NR];
    if threads > 1 && panels >= 2 && kg * nb >= 2 * PAR_CHUNK {
        let per = panels.div_ceil(threads);
        dst.par_chunks_mut(per * kg * NR)
            .zip(row_buf.par_chunks_mut(per * NR))
            .enumerate()
            .for_each(|(t, (part, buf))| pack(t * per, part, buf));
    } else {
        pack(0, dst, row_buf);
    }
}

/// One column tile on the packed AVX2 path: per group, pack the right-hand side, then the
/// GEMM with bias and activation in registers, rows split over the pool when the caller has
/// threads to spare.
///
/// # Safety
/// As [`conv_tile`]; the CPU has AVX2 and FMA ([`packed_avx2`]).
#[cfg(target_arch = "x86_64")]
unsafe fn conv_tile_packed(
    p: &ConvParams,
    x: &[f32],
    y: OutPtr,
    j0: usize,
    nb: usize,
    col: &mut [f32],
    gemm_threads: usize,
) {
    use crate::detector::microkernel_avx2::{MR, gemm_packed};
    let ohw = p.oh * p.ow;
    let (cog, kg) = (p.cout / p.group, p.k_per_group());
    // Panels start on a cache line: each panel row is then one whole line, written once by
    // the packing and read by two aligned loads (unaligned, most loads split across lines).
    let skip = col.as_ptr().align_offset(64).min(PACK_ALIGN_SLACK);
    let (col, row_buf) = col[skip..].split_at_mut(p.packed_len());
    let per = cog.div_ceil(gemm_threads.max(1)).div_ceil(MR) * MR;
    let blocks = cog.div_ceil(per);
    for g in 0..p.group {
        pack_tile(p, x, g, j0, nb, col, row_buf, gemm_threads);
        let packed: &[f32] = col;
        let work = |i: usize| {
            let r0 = i * per;
            let co = g * cog + r0;
            // SAFETY: AVX2 + FMA are available (caller); weight rows co.., the packed panels
            // of kg rows and nb columns, output rows co.. columns j0..j0+nb and bias co.. are
            // inside their buffers, and this task alone writes those output elements.
            unsafe {
                gemm_packed(
                    per.min(cog - r0),
                    nb,
                    kg,
                    p.weight[co * kg..].as_ptr(),
                    kg,
                    packed.as_ptr(),
                    y.at(co * ohw + j0),
                    ohw,
                    p.bias[co..].as_ptr(),
                    p.act,
                )
            }
        };
        if gemm_threads > 1 && blocks > 1 {
            (0..blocks).into_par_iter().for_each(work);
        } else {
            (0..blocks).for_each(work);
        }
    }
}

/// One column tile of a (non-depthwise) convolution of one image: im2col (unless pointwise),
/// one GEMM per group into the output columns, then bias + activation while the tile is hot.
///
/// # Safety
/// `y` must point to the image's `[cout, oh * ow]` output, and no other thread may touch
/// columns `j0..j0 + nb` of it meanwhile.
unsafe fn conv_tile(
    p: &ConvParams,
    x: &[f32],
    y: OutPtr,
    j0: usize,
    nb: usize,
    col: &mut [f32],
    gemm_threads: usize,
) {
    #[cfg(target_arch = "x86_64")]
    if packed_avx2() {
        // SAFETY: forwarded to the caller; `packed_avx2` checked the CPU features.
        unsafe { conv_tile_packed(p, x, y, j0, nb, col, gemm_threads) };
        return;
    }
    let ohw = p.oh * p.ow;
    let (cog, kg) = (p.cout / p.group, p.k_per_group());
    let pointwise = p.is_pointwise();
    if !pointwise {
        im2col_tile(p, x, j0, nb, col, gemm_threads);
    }
    if let Some(kernel) = bias_act_kernel() {
        let col: &[f32] = col;
        // Row blocks of whole 6-row micro-tiles, one per thread when the caller has threads
        // to spare (tiles too few to spread).
        let per = cog.div_ceil(gemm_threads.max(1)).div_ceil(6) * 6;
        let work = |(g, r0): (usize, usize)| {
            let rows = per.min(cog - r0);
            let (rhs, rhs_rs) = if pointwise {
                (x[g * kg * ohw + j0..].as_ptr(), ohw)
            } else {
                (col[g * kg * nb..].as_ptr(), nb)
            };
            let co = g * cog + r0;
            // SAFETY: the kernel's CPU features are available (`bias_act_kernel`); weights
            // rows co.., rhs rows of group g, output rows co.. columns j0..j0+nb and bias co..
            // are inside their buffers, and this task alone writes those output elements.
            unsafe {
                kernel(
                    rows,
                    nb,
                    kg,
                    p.weight[co * kg..].as_ptr(),
                    kg,
                    rhs,
                    rhs_rs,
                    y.at(co * ohw + j0),
                    ohw,
                    p.bias[co..].as_ptr(),
                    p.act,
                )
            }
        };
        let per_group = cog.div_ceil(per);
        let block = |i: usize| work((i / per_group, (i % per_group) * per));
        if gemm_threads > 1 {
            (0..p.group * per_group).into_par_iter().for_each(block);
        } else {
            (0..p.group * per_group).for_each(block);
        }
        return;
    }
    for g in 0..p.group {
        let (rhs, rhs_rs) = if pointwise {
            (x[g * kg * ohw + j0..].as_ptr(), ohw)
        } else {
            (col[g * kg * nb..].as_ptr(), nb)
        };
        // SAFETY: rows g*cog.. of the output tile, weights of group g, and rhs rows of group g
        // are inside their buffers (shapes checked by the planner).
        unsafe {
            gemm_rm(
                cog,
                nb,
                kg,
                y.0.add(g * cog * ohw + j0),
                ohw,
                p.weight[g * cog * kg..].as_ptr(),
                kg,
                rhs,
                rhs_rs,
                gemm_threads,
            );
        }
    }
    for co in 0..p.cout {
        // SAFETY: this tile's part of output row `co`, written only by this task.
        let row = unsafe { std::slice::from_raw_parts_mut(y.0.add(co * ohw + j0), nb) };
        bias_act(row, p.bias[co], p.act);
    }
}

/// Widest input row the stride-2 depthwise path splits on the stack (half of it per parity).
const DW_HALF_MAX: usize = 1024;

/// The stride-2 depthwise path's even and odd halves of one input row.
type DwParts = [[f32; DW_HALF_MAX]; 2];

/// One channel of a depthwise convolution: `out` = `plane` convolved with `wt`, plus bias and
/// activation. Stride-1 rows are contiguous slices the compiler vectorises; stride-2 rows are
/// first split into even and odd columns so they are too; other strides run scalar.
#[inline(always)]
fn depthwise_plane(
    p: &ConvParams,
    plane: &[f32],
    wt: &[f32],
    bias: f32,
    out: &mut [f32],
    parts: &mut DwParts,
) {
    out.fill(0.0);
    if p.sw == 2 && p.dw == 1 && p.w <= 2 * DW_HALF_MAX {
        // Each input row is split once and added into every output row it reaches (output
        // row `oy` reads input row `oy * sh + ky * dh - ph`), rather than split again for each
        // of them.
        for iy in 0..p.h {
            let src = &plane[iy * p.w..(iy + 1) * p.w];
            for (i, &v) in src.iter().enumerate() {
                parts[i & 1][i >> 1] = v;
            }
            for ky in 0..p.kh {
                let t = (iy + p.ph) as isize - (ky * p.dh) as isize;
                if t < 0 || t as usize % p.sh != 0 || t as usize / p.sh >= p.oh {
                    continue;
                }
                let oy = t as usize / p.sh;
                let row = &mut out[oy * p.ow..(oy + 1) * p.ow];
                for kx in 0..p.kw {
                    let lo = p.pw.saturating_sub(kx).div_ceil(2).min(p.ow);
                    let hi = ((p.w + p.pw).saturating_sub(kx))
                        .div_ceil(2)
                        .clamp(lo, p.ow);
                    if lo == hi {
                        continue;
                    }
                    // Source column of output `ox` is 2 ox + d = 2 (ox + d div 2) + d mod 2.
                    let d = kx as isize - p.pw as isize;
                    let part = &parts[d.rem_euclid(2) as usize];
                    let a = (lo as isize + d.div_euclid(2)) as usize;
                    let wv = wt[ky * p.kw + kx];
                    for (o, &v) in row[lo..hi].iter_mut().zip(&part[a..a + (hi - lo)]) {
                        *o += wv * v;
                    }
                }
            }
        }
        bias_act(out, bias, p.act);
        return;
    }
    for ky in 0..p.kh {
        for kx in 0..p.kw {
            let wv = wt[ky * p.kw + kx];
            let x0 = kx * p.dw;
            let lo = p.pw.saturating_sub(x0).div_ceil(p.sw).min(p.ow);
            let hi = ((p.w + p.pw).saturating_sub(x0))
                .div_ceil(p.sw)
                .clamp(lo, p.ow);
            if lo == hi {
                continue;
            }
            for oy in 0..p.oh {
                let iy = (oy * p.sh + ky * p.dh) as isize - p.ph as isize;
                if iy < 0 || iy >= p.h as isize {
                    continue;
                }
                let src = &plane[iy as usize * p.w..(iy as usize + 1) * p.w];
                let row = &mut out[oy * p.ow..(oy + 1) * p.ow];
                if p.sw == 1 {
                    let s = &src[lo + x0 - p.pw..hi + x0 - p.pw];
                    for (o, &v) in row[lo..hi].iter_mut().zip(s) {
                        *o += wv * v;
                    }
                } else {
                    for ox in lo..hi {
                        row[ox] += wv * src[ox * p.sw + x0 - p.pw];
                    }
                }
            }
        }
    }
    bias_act(out, bias, p.act);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn depthwise_plane_avx2(
    p: &ConvParams,
    plane: &[f32],
    wt: &[f32],
    bias: f32,
    out: &mut [f32],
    parts: &mut DwParts,
) {
    depthwise_plane(p, plane, wt, bias, out, parts)
}

/// Direct depthwise convolution (one filter per channel), channels spread over the pool.
fn depthwise(p: &ConvParams, x: &[f32], y: &mut [f32], threads: usize) {
    let (hw, ohw, kk) = (p.h * p.w, p.oh * p.ow, p.kh * p.kw);
    #[cfg(target_arch = "x86_64")]
    let avx2 = crate::simd::level().avx2_fma();
    let work = |parts: &mut DwParts, (c, out): (usize, &mut [f32])| {
        let plane = &x[c * hw..(c + 1) * hw];
        let wt = &p.weight[c * kk..(c + 1) * kk];
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: the level never exceeds what the CPU runs, and this one has AVX2 and FMA.
            unsafe { depthwise_plane_avx2(p, plane, wt, p.bias[c], out, parts) };
            return;
        }
        depthwise_plane(p, plane, wt, p.bias[c], out, parts)
    };
    // The split buffer is made once per job, not per channel (zeroing it cost as much as a
    // small channel's convolution).
    let fresh = || [[0f32; DW_HALF_MAX]; 2];
    if threads > 1 {
        y.par_chunks_mut(ohw)
            .enumerate()
            .for_each_init(fresh, |parts, item| work(parts, item));
    } else {
        let mut parts = fresh();
        y.chunks_mut(ohw)
            .enumerate()
            .for_each(|item| work(&mut parts, item));
    }
}

/// Convolution of `x` (`[n, cin, h, w]`) into `y` (`[n, cout, oh, ow]`). `scratch` holds
/// `threads` im2col tiles of [`ConvParams::scratch_len`] floats.
///
/// Output columns are processed in tiles small enough that the im2col block and the output tile
/// stay in L2; with enough tiles each thread takes every `threads`-th tile (GEMM single-threaded
/// inside), otherwise the tiles run in turn with the GEMM itself parallel.
pub fn conv(p: &ConvParams, x: &[f32], y: &mut [f32], scratch: &mut [f32], threads: usize) {
    let (chw, ohw) = (p.cin * p.h * p.w, p.oh * p.ow);
    assert!(x.len() >= p.n * chw && y.len() >= p.n * p.cout * ohw);
    let mut nb = if packed_avx2() {
        p.packed_tile_cols()
    } else {
        p.tile_cols()
    };
    let mut tiles = ohw.div_ceil(nb);
    if threads > 1 {
        // A whole number of (smaller) tiles per thread, widths a multiple of the kernel's
        // register block (16 lanes, or the packed panels), so the threads share the work
        // evenly; never wider than the scratch tile.
        let want = tiles.div_ceil(threads) * threads;
        let quantum = if packed_avx2() {
            crate::detector::ir::PACK_COLS
        } else {
            16
        };
        nb = ohw
            .div_ceil(want)
            .div_ceil(quantum)
            .saturating_mul(quantum)
            .clamp(1, nb);
        tiles = ohw.div_ceil(nb);
    }
    let per = p.scratch_len();
    assert!(scratch.len() >= per * threads.max(1));
    for b in 0..p.n {
        let xb = &x[b * chw..(b + 1) * chw];
        let yb = &mut y[b * p.cout * ohw..(b + 1) * p.cout * ohw];
        if p.is_depthwise() {
            depthwise(p, xb, yb, threads);
            continue;
        }
        let out = OutPtr(yb.as_mut_ptr());
        if threads > 1 && tiles >= threads {
            let work = |w: usize, col: &mut [f32]| {
                for t in (w..tiles).step_by(threads) {
                    let j0 = t * nb;
                    // SAFETY: tile t is processed by worker t % threads only.
                    unsafe { conv_tile(p, xb, out, j0, nb.min(ohw - j0), col, 1) };
                }
            };
            if per == 0 {
                (0..threads).into_par_iter().for_each(|w| work(w, &mut []));
            } else {
                scratch[..per * threads]
                    .par_chunks_mut(per)
                    .enumerate()
                    .for_each(|(w, col)| work(w, col));
            }
        } else {
            for t in 0..tiles {
                let j0 = t * nb;
                // SAFETY: tiles run one after another on this thread.
                unsafe {
                    conv_tile(
                        p,
                        xb,
                        out,
                        j0,
                        nb.min(ohw - j0),
                        &mut scratch[..per],
                        threads,
                    )
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detector::activation::Act;
    use crate::simd::{SimdLevel, for_each_level};

    /// Straightforward reference convolution.
    fn naive(p: &ConvParams, x: &[f32]) -> Vec<f32> {
        let mut y = vec![0.0; p.n * p.cout * p.oh * p.ow];
        let cig = p.cin / p.group;
        let cog = p.cout / p.group;
        for b in 0..p.n {
            for co in 0..p.cout {
                let g = co / cog;
                for oy in 0..p.oh {
                    for ox in 0..p.ow {
                        let mut s = p.bias[co];
                        for ci in 0..cig {
                            for ky in 0..p.kh {
                                for kx in 0..p.kw {
                                    let iy = (oy * p.sh + ky * p.dh) as isize - p.ph as isize;
                                    let ix = (ox * p.sw + kx * p.dw) as isize - p.pw as isize;
                                    if iy < 0 || ix < 0 || iy >= p.h as isize || ix >= p.w as isize
                                    {
                                        continue;
                                    }
                                    let c = g * cig + ci;
                                    let xv = x
                                        [((b * p.cin + c) * p.h + iy as usize) * p.w + ix as usize];
                                    let wv = p.weight[((co * cig + ci) * p.kh + ky) * p.kw + kx];
                                    s += xv * wv;
                                }
                            }
                        }
                        let v = match p.act {
                            Act::None => s,
                            Act::Relu => s.max(0.0),
                            Act::Sigmoid => 1.0 / (1.0 + (-s).exp()),
                            Act::Silu => s / (1.0 + (-s).exp()),
                            Act::HardSwish => s * (s + 3.0).clamp(0.0, 6.0) / 6.0,
                            Act::HardSigmoid { alpha, beta } => (alpha * s + beta).clamp(0.0, 1.0),
                        };
                        y[((b * p.cout + co) * p.oh + oy) * p.ow + ox] = v;
                    }
                }
            }
        }
        y
    }

    #[allow(clippy::too_many_arguments)]
    fn params(
        cin: usize,
        cout: usize,
        hw: (usize, usize),
        k: usize,
        s: usize,
        pad: usize,
        d: usize,
        group: usize,
        act: Act,
    ) -> ConvParams {
        let (h, w) = hw;
        let eff = d * (k - 1) + 1;
        let oh = (h + 2 * pad - eff) / s + 1;
        let ow = (w + 2 * pad - eff) / s + 1;
        let nw = cout * cin / group * k * k;
        ConvParams {
            n: 2,
            cin,
            h,
            w,
            cout,
            oh,
            ow,
            kh: k,
            kw: k,
            sh: s,
            sw: s,
            ph: pad,
            pw: pad,
            dh: d,
            dw: d,
            group,
            weight: (0..nw)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 97.0)
                .collect(),
            bias: (0..cout).map(|i| i as f32 * 0.1 - 0.3).collect(),
            act,
        }
    }

    #[test]
    fn conv_matches_naive() {
        let cases = [
            params(3, 8, (9, 11), 3, 1, 1, 1, 1, Act::Silu),
            params(4, 6, (10, 7), 3, 2, 1, 1, 1, Act::None),
            params(3, 5, (13, 13), 6, 2, 2, 1, 1, Act::Relu),
            params(8, 16, (5, 6), 1, 1, 0, 1, 1, Act::Sigmoid),
            params(6, 6, (8, 9), 3, 1, 1, 1, 6, Act::Silu),
            params(6, 6, (8, 9), 5, 2, 2, 1, 6, Act::None),
            params(8, 4, (7, 7), 3, 1, 2, 2, 2, Act::Relu),
            params(6, 6, (8, 9), 5, 2, 2, 1, 6, Act::HardSwish),
            params(10, 10, (9, 23), 5, 1, 2, 1, 10, Act::HardSwish),
            params(8, 8, (11, 13), 3, 2, 1, 1, 8, Act::Relu),
            params(8, 8, (12, 14), 5, 2, 2, 1, 8, Act::Silu),
            params(4, 4, (10, 9), 3, 2, 0, 1, 4, Act::None),
            params(4, 4, (9, 23), 3, 1, 2, 2, 4, Act::None),
            params(24, 40, (7, 7), 1, 1, 0, 1, 1, Act::HardSwish),
            // k past one pass of the packed kernel (3 * 3 * 32 = 288 rows), and pointwise.
            params(32, 13, (6, 7), 3, 1, 1, 1, 1, Act::Silu),
            params(300, 7, (5, 4), 1, 1, 0, 1, 1, Act::None),
            // A fully connected layer seen as a 1x1 convolution of a 1x1 map (SE, Gemm).
            params(
                40,
                10,
                (1, 1),
                1,
                1,
                0,
                1,
                1,
                Act::HardSigmoid {
                    alpha: 1.0 / 6.0,
                    beta: 0.5,
                },
            ),
        ];
        for p in cases {
            let x: Vec<f32> = (0..p.n * p.cin * p.h * p.w)
                .map(|i| ((i * 7919 % 256) as f32) / 255.0 - 0.4)
                .collect();
            let want = naive(&p, &x);
            let check = |y: &[f32], how: &str| {
                let err = y
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                assert!(err < 1e-4, "{p:?} ({how}): max error {err}");
            };
            // Every SIMD path on one thread (this one, where the forced level holds)...
            for_each_level("conv", &SimdLevel::ALL, |level| {
                let mut y = vec![f32::NAN; want.len()];
                let mut scratch = vec![0.0; p.scratch_len()];
                conv(&p, &x, &mut y, &mut scratch, 1);
                check(&y, level.name());
            });
            // ...and the process's path spread over a pool.
            let threads = 2;
            let mut y = vec![f32::NAN; want.len()];
            let mut scratch = vec![0.0; p.scratch_len() * threads];
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| conv(&p, &x, &mut y, &mut scratch, threads));
            check(&y, "2 threads");
        }
    }
}
