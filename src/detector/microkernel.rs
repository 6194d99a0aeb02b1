//! AVX-512 GEMM with the bias and activation applied in registers, for convolution tiles.
//!
//! `C[m, n] = act(A[m, k] x B[k, n] + bias[m])`, all row-major. The convolution's shapes are
//! small in `m` (16..256 output channels) and `k` (16..1152), and the `B` tile (im2col block or
//! a slice of the input) is already laid out row by row, so no packing is done: a 6 x 64 block
//! of `C` lives in 24 zmm accumulators while `k` rows of 64 `B` values stream through L1/L2, and
//! each accumulator gets its bias and SiLU before its only store. This saves the separate
//! activation pass over the output and the `gemm` crate's packing on these thin matrices.
//! Compiled only where the compiler has AVX-512 stable (`rpeod_avx512`, see build.rs) and used
//! only at [`crate::simd::SimdLevel::Avx512`] (the CPU reports `avx512f`; `RPEOD_SIMD` can
//! lower it).

use std::arch::x86_64::*;

use super::activation::Act;

const MR: usize = 6;
const NR: usize = 64;

/// Whether [`gemm_bias_act`] may run: the CPU has AVX-512F and [`crate::simd::level`] allows it.
pub fn available() -> bool {
    crate::simd::level().avx512()
}

#[inline]
#[target_feature(enable = "avx512f")]
fn exp16(x: __m512) -> __m512 {
    let x = _mm512_min_ps(
        _mm512_max_ps(x, _mm512_set1_ps(-87.0)),
        _mm512_set1_ps(88.0),
    );
    let k = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
        _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
    );
    let r = _mm512_fnmadd_ps(k, _mm512_set1_ps(0.693_359_4), x);
    let r = _mm512_fnmadd_ps(k, _mm512_set1_ps(-2.121_944_4e-4), r);
    let mut p = _mm512_set1_ps(0.001_388_89);
    for c in [0.008_333_452f32, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    _mm512_scalef_ps(p, k)
}

/// `act(x)` on 16 lanes.
#[inline]
#[target_feature(enable = "avx512f")]
fn act16(x: __m512, act: Act) -> __m512 {
    match act {
        Act::None => x,
        Act::Relu => _mm512_max_ps(x, _mm512_setzero_ps()),
        Act::Sigmoid => sigmoid16(x),
        Act::Silu => _mm512_mul_ps(x, sigmoid16(x)),
        Act::HardSwish => {
            let r6 = _mm512_min_ps(
                _mm512_max_ps(_mm512_add_ps(x, _mm512_set1_ps(3.0)), _mm512_setzero_ps()),
                _mm512_set1_ps(6.0),
            );
            _mm512_mul_ps(x, _mm512_mul_ps(r6, _mm512_set1_ps(1.0 / 6.0)))
        }
        Act::HardSigmoid { alpha, beta } => _mm512_min_ps(
            _mm512_max_ps(
                _mm512_fmadd_ps(x, _mm512_set1_ps(alpha), _mm512_set1_ps(beta)),
                _mm512_setzero_ps(),
            ),
            _mm512_set1_ps(1.0),
        ),
    }
}

#[inline]
#[target_feature(enable = "avx512f")]
fn sigmoid16(y: __m512) -> __m512 {
    let d = _mm512_add_ps(
        _mm512_set1_ps(1.0),
        exp16(_mm512_sub_ps(_mm512_setzero_ps(), y)),
    );
    let r = _mm512_rcp14_ps(d);
    _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0)))
}

/// One `R x 16Q` block (R <= 6, Q <= 4) of C; `masks` select the valid columns of each 16-lane
/// quarter. A ragged last block runs only the quarters it has, so no FMA is wasted on them.
///
/// # Safety
/// As [`gemm_bias_act`], for rows `0..R` and the columns the masks select.
#[inline]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn block<const R: usize, const Q: usize>(
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    bias: *const f32,
    masks: [__mmask16; 4],
    act: Act,
) {
    let mut acc = [[_mm512_setzero_ps(); Q]; R];
    for l in 0..k {
        // SAFETY: row l of B, columns selected by the masks, are in bounds (caller).
        let bl = unsafe { b.add(l * ldb) };
        // Quarters past the end are fully masked: no access, and `wrapping_add` keeps the
        // pointer arithmetic defined. (Plain loops, not closures, so everything is compiled
        // with this function's AVX-512 features and inlined.)
        let mut bv = [_mm512_setzero_ps(); Q];
        for q in 0..Q {
            bv[q] = unsafe { _mm512_maskz_loadu_ps(masks[q], bl.wrapping_add(16 * q)) };
        }
        for (r, row) in acc.iter_mut().enumerate() {
            // SAFETY: A[r, l] is in bounds (caller).
            let av = _mm512_set1_ps(unsafe { *a.add(r * lda + l) });
            for q in 0..Q {
                row[q] = _mm512_fmadd_ps(av, bv[q], row[q]);
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        // SAFETY: bias[r] and row r of C, masked columns, are in bounds (caller).
        let bv = _mm512_set1_ps(unsafe { *bias.add(r) });
        for q in 0..Q {
            let v = act16(_mm512_add_ps(row[q], bv), act);
            unsafe { _mm512_mask_storeu_ps(c.wrapping_add(r * ldc + 16 * q), masks[q], v) };
        }
    }
}

/// `C = act(A x B + bias)`: `A` is `m x k` (row stride `lda`), `B` is `k x n` (row stride
/// `ldb`), `C` is `m x n` (row stride `ldc`), `bias` has `m` values.
///
/// # Safety
/// The CPU must support AVX-512F ([`available`]); every pointer must be valid for the extents
/// above, and `C` must not overlap `A`, `B` or `bias`.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_bias_act(
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    bias: *const f32,
    act: Act,
) {
    for j0 in (0..n).step_by(NR) {
        let nr = (n - j0).min(NR);
        let mut masks: [__mmask16; 4] = [0; 4];
        for (q, m) in masks.iter_mut().enumerate() {
            let valid = nr.saturating_sub(16 * q).min(16);
            *m = ((1u32 << valid) - 1) as __mmask16;
        }
        for i0 in (0..m).step_by(MR) {
            // SAFETY: block (i0, j0) lies inside the extents the caller guarantees.
            unsafe {
                let (a, c, bias) = (a.add(i0 * lda), c.add(i0 * ldc + j0), bias.add(i0));
                let b = b.add(j0);
                match (m - i0, nr.div_ceil(16)) {
                    (1, 1) => block::<1, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (2, 1) => block::<2, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (3, 1) => block::<3, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (4, 1) => block::<4, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (5, 1) => block::<5, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (_, 1) => block::<6, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (1, 2) => block::<1, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (2, 2) => block::<2, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (3, 2) => block::<3, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (4, 2) => block::<4, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (5, 2) => block::<5, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (_, 2) => block::<6, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (1, 3) => block::<1, 3>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (2, 3) => block::<2, 3>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (3, 3) => block::<3, 3>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (4, 3) => block::<4, 3>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (5, 3) => block::<5, 3>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (_, 3) => block::<6, 3>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (1, _) => block::<1, 4>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (2, _) => block::<2, 4>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (3, _) => block::<3, 4>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (4, _) => block::<4, 4>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (5, _) => block::<5, 4>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (_, _) => block::<6, 4>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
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
        let levels = [crate::simd::SimdLevel::Avx512];
        crate::simd::for_each_level("avx-512 gemm", &levels, |_| matches_naive_here());
    }

    fn matches_naive_here() {
        for (m, n, k) in [(1, 1, 1), (7, 70, 5), (13, 129, 33), (6, 64, 16)] {
            let (lda, ldb, ldc) = (k + 1, n + 3, n + 2);
            let a: Vec<f32> = (0..m * lda)
                .map(|i| ((i * 31 % 17) as f32 - 8.0) * 0.05)
                .collect();
            let b: Vec<f32> = (0..k * ldb)
                .map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.1)
                .collect();
            let bias: Vec<f32> = (0..m).map(|i| i as f32 * 0.01).collect();
            let mut c = vec![f32::NAN; m * ldc];
            // SAFETY: AVX-512F is runnable (`for_each_level`); extents as allocated.
            unsafe {
                gemm_bias_act(
                    m,
                    n,
                    k,
                    a.as_ptr(),
                    lda,
                    b.as_ptr(),
                    ldb,
                    c.as_mut_ptr(),
                    ldc,
                    bias.as_ptr(),
                    Act::Silu,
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
                    let want = s / (1.0 + (-s).exp());
                    assert!((got - want).abs() < 1e-5, "({i},{j}) {got} vs {want}");
                }
            }
        }
    }
}
