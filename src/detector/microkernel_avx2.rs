//! The AVX2 + FMA twin of [`super::microkernel`]: the same unpacked GEMM with bias and
//! activation in registers, on 8-lane registers (a 6 x 16 block of `C` in 12 ymm accumulators).
//!
//! Why a second kernel rather than the `gemm` crate on CPUs without AVX-512: besides skipping
//! the packing these thin matrices do not need, the crate allocates its packing buffers on every
//! call (gemm-common 0.18, `gemm_basic_generic`: `MemBuffer::new` and a `vec!` per call), and a
//! warmed-up inference must not allocate (`tests/detector_alloc.rs`). Used at
//! [`crate::simd::SimdLevel::Avx2Fma`] (and below AVX-512); `RPEOD_SIMD=portable` lowers it to
//! the crate.

use std::arch::x86_64::*;

use super::activation::Act;

const MR: usize = 6;
const NR: usize = 16;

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

/// Lane masks for the first `valid` (0..=8) lanes of an 8-lane register.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn lane_mask(valid: usize) -> __m256i {
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    _mm256_cmpgt_epi32(_mm256_set1_epi32(valid as i32), lanes)
}

/// One `R x 8Q` block (R <= 6, Q <= 2) of C; `masks` select the valid columns of each 8-lane
/// half.
///
/// # Safety
/// As [`gemm_bias_act`], for rows `0..R` and the columns the masks select.
#[inline]
#[target_feature(enable = "avx2,fma")]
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
    masks: [__m256i; 2],
    act: Act,
) {
    let mut acc = [[_mm256_setzero_ps(); Q]; R];
    for l in 0..k {
        // SAFETY: row l of B, columns selected by the masks, are in bounds (caller); masked
        // lanes are not accessed, and `wrapping_add` keeps the pointer arithmetic defined.
        let bl = unsafe { b.add(l * ldb) };
        let mut bv = [_mm256_setzero_ps(); Q];
        for q in 0..Q {
            bv[q] = unsafe { _mm256_maskload_ps(bl.wrapping_add(8 * q), masks[q]) };
        }
        for (r, row) in acc.iter_mut().enumerate() {
            // SAFETY: A[r, l] is in bounds (caller).
            let av = _mm256_set1_ps(unsafe { *a.add(r * lda + l) });
            for q in 0..Q {
                row[q] = _mm256_fmadd_ps(av, bv[q], row[q]);
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        // SAFETY: bias[r] and row r of C, masked columns, are in bounds (caller).
        let bv = _mm256_set1_ps(unsafe { *bias.add(r) });
        for q in 0..Q {
            let v = act8(_mm256_add_ps(row[q], bv), act);
            unsafe { _mm256_maskstore_ps(c.wrapping_add(r * ldc + 8 * q), masks[q], v) };
        }
    }
}

/// `C = act(A x B + bias)`: `A` is `m x k` (row stride `lda`), `B` is `k x n` (row stride
/// `ldb`), `C` is `m x n` (row stride `ldc`), `bias` has `m` values.
///
/// # Safety
/// The CPU must support AVX2 and FMA ([`available`]); every pointer must be valid for the
/// extents above, and `C` must not overlap `A`, `B` or `bias`.
#[target_feature(enable = "avx2,fma")]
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
        let masks = [lane_mask(nr.min(8)), lane_mask(nr.saturating_sub(8))];
        for i0 in (0..m).step_by(MR) {
            // SAFETY: block (i0, j0) lies inside the extents the caller guarantees.
            unsafe {
                let (a, c, bias) = (a.add(i0 * lda), c.add(i0 * ldc + j0), bias.add(i0));
                let b = b.add(j0);
                match (m - i0, nr > 8) {
                    (1, false) => block::<1, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (2, false) => block::<2, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (3, false) => block::<3, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (4, false) => block::<4, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (5, false) => block::<5, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (_, false) => block::<6, 1>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (1, true) => block::<1, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (2, true) => block::<2, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (3, true) => block::<3, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (4, true) => block::<4, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (5, true) => block::<5, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
                    (_, true) => block::<6, 2>(k, a, lda, b, ldb, c, ldc, bias, masks, act),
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
        for (i_case, (m, n, k)) in [(1, 1, 1), (7, 70, 5), (13, 129, 33), (6, 16, 16), (6, 9, 3)]
            .into_iter()
            .enumerate()
        {
            let act = acts[i_case % acts.len()];
            let (lda, ldb, ldc) = (k + 1, n + 3, n + 2);
            let a: Vec<f32> = (0..m * lda)
                .map(|i| ((i * 31 % 17) as f32 - 8.0) * 0.05)
                .collect();
            let b: Vec<f32> = (0..k * ldb)
                .map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.1)
                .collect();
            let bias: Vec<f32> = (0..m).map(|i| i as f32 * 0.01).collect();
            let mut c = vec![f32::NAN; m * ldc];
            // SAFETY: AVX2 + FMA are runnable (`for_each_level`); extents as allocated.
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
                    assert!(
                        (got - want).abs() < 1e-5,
                        "{act:?} {m}x{n}x{k} ({i},{j}) {got} vs {want}"
                    );
                }
            }
        }
    }
}
