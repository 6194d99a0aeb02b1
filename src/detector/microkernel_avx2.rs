//! The AVX2 + FMA convolution GEMM: `C = act(A x B + bias)` with `B` packed into column
//! panels ([`pack_row`]), a 6 x 16 block of `C` in 12 ymm accumulators, `k` in blocks of
//! [`KC`] so one panel's block (16 KiB) stays in L1 while every row block of `A` passes over it,
//! bias and activation in registers before the last store.
//!
//! Why packed, unlike [`super::microkernel`] (AVX-512, unpacked): on 8-lane registers the
//! unpacked kernel read `B` rows `ldb` apart (a 1x1 convolution's rows are whole feature maps
//! apart, one page per row), and was 1.1-1.2x slower per YOLOv5n inference than the `gemm`
//! crate; the panels are written by the caller into its preallocated scratch (the convolution's
//! im2col writes them directly), so nothing is allocated per call, which the `gemm` crate does
//! (gemm-common 0.18, `gemm_basic_generic`: `MemBuffer::new` and a `vec!` per call) and a
//! warmed-up inference must not (`tests/detector_alloc.rs`). `A` (the weights, a few rows) is
//! read in place: six sequential row streams. 6 x 16 rather than 4 x 24 (which wastes no rows
//! on channel counts that are multiples of 4): 4 x 24 needs all 16 ymm registers and LLVM
//! spills an accumulator in the inner loop (measured 1.4x slower). Used at
//! [`crate::simd::SimdLevel::Avx2Fma`]; `RPEOD_SIMD=portable` lowers it to the crate.

use std::arch::x86_64::*;

use super::activation::Act;

/// Rows of `C` per register block.
pub const MR: usize = 6;
/// Columns per packed panel of `B` (and per register block of `C`): two 8-lane registers.
pub const NR: usize = crate::detector::ir::PACK_COLS;
/// Rows of `B` per pass: a panel's block is `KC x NR` floats (16 KiB).
pub const KC: usize = 256;

/// Whether [`gemm_bias_act`] may run: the CPU has AVX2 and FMA and [`crate::simd::level`]
/// allows them.
pub fn available() -> bool {
    crate::simd::level().avx2_fma()
}

/// `exp(x)` on 8 lanes: the range reduction and polynomial of the AVX-512 kernel, `2^k` built
/// in the exponent bits (AVX2 has no `scalef`); `x` is clamped to [-87, 88], so `k` stays a
/// normal exponent.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn exp8(x: __m256) -> __m256 {
    let x = _mm256_min_ps(
        _mm256_max_ps(x, _mm256_set1_ps(-87.0)),
        _mm256_set1_ps(88.0),
    );
    let k = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm256_fnmadd_ps(k, _mm256_set1_ps(0.693_359_4), x);
    let r = _mm256_fnmadd_ps(k, _mm256_set1_ps(-2.121_944_4e-4), r);
    let mut p = _mm256_set1_ps(0.001_388_89);
    for c in [0.008_333_452f32, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(
        _mm256_cvtps_epi32(k),
        _mm256_set1_epi32(127),
    ));
    _mm256_mul_ps(p, _mm256_castsi256_ps(e))
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn sigmoid8(y: __m256) -> __m256 {
    let one = _mm256_set1_ps(1.0);
    _mm256_div_ps(
        one,
        _mm256_add_ps(one, exp8(_mm256_sub_ps(_mm256_setzero_ps(), y))),
    )
}

/// `act(x)` on 8 lanes.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn act8(x: __m256, act: Act) -> __m256 {
    match act {
        Act::None => x,
        Act::Relu => _mm256_max_ps(x, _mm256_setzero_ps()),
        Act::Sigmoid => sigmoid8(x),
        Act::Silu => _mm256_mul_ps(x, sigmoid8(x)),
        Act::HardSwish => {
            let r6 = _mm256_min_ps(
                _mm256_max_ps(_mm256_add_ps(x, _mm256_set1_ps(3.0)), _mm256_setzero_ps()),
                _mm256_set1_ps(6.0),
            );
            _mm256_mul_ps(x, _mm256_mul_ps(r6, _mm256_set1_ps(1.0 / 6.0)))
        }
        Act::HardSigmoid { alpha, beta } => _mm256_min_ps(
            _mm256_max_ps(
                _mm256_fmadd_ps(x, _mm256_set1_ps(alpha), _mm256_set1_ps(beta)),
                _mm256_setzero_ps(),
            ),
            _mm256_set1_ps(1.0),
        ),
    }
}

/// Floats of the packed form of a `k x n` matrix: `n` rounded up to whole panels.
pub fn packed_len(k: usize, n: usize) -> usize {
    k * n.div_ceil(NR) * NR
}

/// Writes row `r` of a `k`-row matrix (the `row.len()` columns) into its packed form `dst`:
/// panel `s` holds columns `s * NR..`, row-major `k x NR` at `s * k * NR`; the last panel's
/// columns past the row are zero.
#[inline(always)]
pub fn pack_row(row: &[f32], r: usize, k: usize, dst: &mut [f32]) {
    let whole = row.chunks_exact(NR);
    let rest = whole.remainder();
    let mut s = 0;
    for chunk in whole {
        // Fixed-size copies, inlined (a slice copy of run-time length is a `memmove` call).
        let d: &mut [f32; NR] = (&mut dst[(s * k + r) * NR..(s * k + r + 1) * NR])
            .try_into()
            .unwrap();
        *d = chunk.try_into().unwrap();
        s += 1;
    }
    if !rest.is_empty() {
        let d = &mut dst[(s * k + r) * NR..(s * k + r + 1) * NR];
        d[..rest.len()].copy_from_slice(rest);
        d[rest.len()..].fill(0.0);
    }
}

/// Lane masks for the first `valid` (0..=8) lanes of an 8-lane register.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn lane_mask(valid: usize) -> __m256i {
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    _mm256_cmpgt_epi32(_mm256_set1_epi32(valid as i32), lanes)
}

/// One `R x NR` block (R <= 6) of C over `kc` rows of a packed panel `b`: starts from zero
/// (`first`) or from C, ends with bias + activation (`last`). `FULL`: all NR columns are valid,
/// otherwise `masks` select them.
///
/// # Safety
/// As [`gemm_packed`], for rows `0..R` and the columns the masks select.
#[inline]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn block<const R: usize, const FULL: bool>(
    kc: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    bias: *const f32,
    masks: &[__m256i; 2],
    first: bool,
    last: bool,
    act: Act,
) {
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    if !first {
        for (r, row) in acc.iter_mut().enumerate() {
            for (q, v) in row.iter_mut().enumerate() {
                // SAFETY: row r of C, the columns selected, is in bounds (caller).
                let p = unsafe { c.add(r * ldc + 8 * q) };
                *v = if FULL {
                    unsafe { _mm256_loadu_ps(p) }
                } else {
                    unsafe { _mm256_maskload_ps(p, masks[q]) }
                };
            }
        }
    }
    for l in 0..kc {
        // SAFETY: the panel holds kc rows of NR floats (caller).
        let bl = unsafe { b.add(l * NR) };
        let bv = unsafe { [_mm256_loadu_ps(bl), _mm256_loadu_ps(bl.add(8))] };
        for (r, row) in acc.iter_mut().enumerate() {
            // SAFETY: A[r, l] is in bounds (caller).
            let av = _mm256_set1_ps(unsafe { *a.add(r * lda + l) });
            for q in 0..2 {
                row[q] = _mm256_fmadd_ps(av, bv[q], row[q]);
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        // SAFETY: bias[r] and row r of C, the columns selected, are in bounds (caller).
        let bv = _mm256_set1_ps(unsafe { *bias.add(r) });
        for q in 0..2 {
            let v = if last {
                act8(_mm256_add_ps(row[q], bv), act)
            } else {
                row[q]
            };
            let p = c.wrapping_add(r * ldc + 8 * q);
            if FULL {
                unsafe { _mm256_storeu_ps(p, v) };
            } else {
                unsafe { _mm256_maskstore_ps(p, masks[q], v) };
            }
        }
    }
}

/// `C = act(A x B + bias)`: `A` is `m x k` (row stride `lda`), `B` is `k x n` in the packed
/// form of [`pack_row`] (panels `k * NR` floats apart), `C` is `m x n` (row stride `ldc`),
/// `bias` has `m` values.
///
/// # Safety
/// The CPU must support AVX2 and FMA ([`available`]); `a`, `c` and `bias` must be valid for
/// the extents above and `b` for [`packed_len`]`(k, n)` floats; `C` must not overlap the
/// others.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_packed(
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    bias: *const f32,
    act: Act,
) {
    if k == 0 {
        // No products: C is the activated bias (kept out of the block loop, which needs a row).
        for i in 0..m {
            for j in 0..n {
                // SAFETY: C[i, j] and bias[i] are in bounds (caller).
                unsafe { *c.add(i * ldc + j) = act.apply(*bias.add(i)) };
            }
        }
        return;
    }
    let panels = n.div_ceil(NR);
    let tail = n - (panels - 1) * NR;
    let masks = [lane_mask(tail.min(8)), lane_mask(tail.saturating_sub(8))];
    for l0 in (0..k).step_by(KC) {
        let kc = KC.min(k - l0);
        let (first, last) = (l0 == 0, l0 + kc == k);
        for s in 0..panels {
            let full = s + 1 < panels || tail == NR;
            for i0 in (0..m).step_by(MR) {
                // SAFETY: block (i0, s) lies inside the extents the caller guarantees.
                unsafe {
                    let a = a.add(i0 * lda + l0);
                    let bp = b.add((s * k + l0) * NR);
                    let c = c.add(i0 * ldc + s * NR);
                    let bias = bias.add(i0);
                    macro_rules! go {
                        ($r:literal) => {
                            if full {
                                block::<$r, true>(
                                    kc, a, lda, bp, c, ldc, bias, &masks, first, last, act,
                                )
                            } else {
                                block::<$r, false>(
                                    kc, a, lda, bp, c, ldc, bias, &masks, first, last, act,
                                )
                            }
                        };
                    }
                    match m - i0 {
                        1 => go!(1),
                        2 => go!(2),
                        3 => go!(3),
                        4 => go!(4),
                        5 => go!(5),
                        _ => go!(6),
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_naive_on_ragged_shapes() {
        let levels = [crate::simd::SimdLevel::Avx2Fma];
        crate::simd::for_each_level("avx2 gemm", &levels, |_| matches_naive_here());
    }

    fn matches_naive_here() {
        let acts = [
            Act::Silu,
            Act::None,
            Act::Relu,
            Act::Sigmoid,
            Act::HardSwish,
            Act::HardSigmoid {
                alpha: 0.2,
                beta: 0.5,
            },
        ];
        // Ragged rows and panels, k across KC blocks (600), and k = 0.
        let shapes = [
            (1, 1, 1),
            (7, 70, 5),
            (13, 129, 33),
            (6, 16, 16),
            (6, 9, 3),
            (5, 25, 600),
            (12, 48, 256),
            (3, 23, 257),
            (2, 5, 0),
        ];
        for (i_case, (m, n, k)) in shapes.into_iter().enumerate() {
            let act = acts[i_case % acts.len()];
            let (lda, ldb, ldc) = (k + 1, n + 3, n + 2);
            let a: Vec<f32> = (0..m * lda)
                .map(|i| ((i * 31 % 17) as f32 - 8.0) * 0.05)
                .collect();
            let b: Vec<f32> = (0..k * ldb)
                .map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.1)
                .collect();
            let mut packed = vec![f32::NAN; packed_len(k, n)];
            for l in 0..k {
                pack_row(&b[l * ldb..l * ldb + n], l, k, &mut packed);
            }
            assert!(packed.iter().all(|v| !v.is_nan()), "packing left a gap");
            let bias: Vec<f32> = (0..m).map(|i| i as f32 * 0.01).collect();
            let mut c = vec![f32::NAN; m * ldc];
            // SAFETY: AVX2 + FMA are runnable (`for_each_level`); extents as allocated.
            unsafe {
                gemm_packed(
                    m,
                    n,
                    k,
                    a.as_ptr(),
                    lda,
                    packed.as_ptr(),
                    c.as_mut_ptr(),
                    ldc,
                    bias.as_ptr(),
                    act,
                )
            };
            for i in 0..m {
                for j in 0..ldc {
                    let got = c[i * ldc + j];
                    if j >= n {
                        assert!(got.is_nan(), "wrote past column {n}");
                        continue;
                    }
                    let s: f32 =
                        (0..k).map(|l| a[i * lda + l] * b[l * ldb + j]).sum::<f32>() + bias[i];
                    let want = match act {
                        Act::None => s,
                        Act::Relu => s.max(0.0),
                        Act::Sigmoid => 1.0 / (1.0 + (-s).exp()),
                        Act::Silu => s / (1.0 + (-s).exp()),
                        Act::HardSwish => s * (s + 3.0).clamp(0.0, 6.0) / 6.0,
                        Act::HardSigmoid { alpha, beta } => (alpha * s + beta).clamp(0.0, 1.0),
                    };
                    let tol = 1e-5 * (1.0 + s.abs());
                    assert!(
                        (got - want).abs() < tol,
                        "{act:?} {m}x{n}x{k} ({i},{j}) {got} vs {want}"
                    );
                }
            }
        }
    }
}
