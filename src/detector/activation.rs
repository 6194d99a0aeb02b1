//! Activations fused into the convolution's output pass, and a vectorisable `exp`.
//!
//! SiLU runs on every convolution output of YOLOv5 (about 20 M values per 640x640 frame); libm's
//! scalar `expf` alone would cost more than the convolutions. `exp_fast` is a branch-free
//! Cody-Waite range reduction plus a degree-6 polynomial (relative error about 2e-7, far inside
//! the 1e-3 parity budget) that the compiler vectorises; the pass is compiled twice, for AVX2+FMA
//! (picked at run time) and for the baseline.

/// The activation applied after a convolution's bias.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Act {
    None,
    Relu,
    Sigmoid,
    /// `x * sigmoid(x)` (YOLOv5's Conv + Sigmoid + Mul).
    Silu,
    /// `x * relu6(x + 3) / 6` (MobileNetV3's h-swish, ONNX `HardSwish`).
    HardSwish,
    /// `clamp(alpha * x + beta, 0, 1)` (ONNX `HardSigmoid`; MobileNetV3's h-sigmoid is
    /// `alpha = 1/6, beta = 0.5`).
    HardSigmoid {
        alpha: f32,
        beta: f32,
    },
}

impl Act {
    pub fn name(self) -> &'static str {
        match self {
            Act::None => "none",
            Act::Relu => "relu",
            Act::Sigmoid => "sigmoid",
            Act::Silu => "silu",
            Act::HardSwish => "hardswish",
            Act::HardSigmoid { .. } => "hardsigmoid",
        }
    }

    /// The activation of one value (the reference the vector passes must match).
    #[inline(always)]
    pub fn apply(self, y: f32) -> f32 {
        match self {
            Act::None => y,
            Act::Relu => y.max(0.0),
            Act::Sigmoid => sigmoid_fast(y),
            Act::Silu => y * sigmoid_fast(y),
            Act::HardSwish => y * (y + 3.0).clamp(0.0, 6.0) * (1.0 / 6.0),
            Act::HardSigmoid { alpha, beta } => (alpha * y + beta).clamp(0.0, 1.0),
        }
    }
}

/// `e^x`, accurate to ~2e-7 relative over the f32 range (saturates outside [-87, 88]).
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding then subtracting 1.5 * 2^23 rounds to the nearest integer without a libm call.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * LOG2E + ROUND;
    let k = t - ROUND;
    let r = x - k * LN2_HI - k * LN2_LO;
    // Taylor/minimax polynomial of e^r on |r| <= ln2/2.
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67
                    + r * (0.041_666_668 + r * (0.008_333_452 + r * 0.001_388_89)))));
    // t's low mantissa bits hold k exactly (|k| < 2^22): 2^k from integer ops only, which keeps
    // the loop vectorisable (a float-to-int `as` cast is saturating and blocks it).
    let kbits = t.to_bits().wrapping_sub(ROUND.to_bits());
    let scale = f32::from_bits(kbits.wrapping_add(127) << 23);
    p * scale
}

/// `1 / (1 + e^-x)`.
#[inline(always)]
pub fn sigmoid_fast(x: f32) -> f32 {
    1.0 / (1.0 + exp_fast(-x))
}

#[inline(always)]
fn bias_act_generic(v: &mut [f32], bias: f32, act: Act) {
    match act {
        Act::None => v.iter_mut().for_each(|x| *x += bias),
        Act::Relu => v.iter_mut().for_each(|x| *x = (*x + bias).max(0.0)),
        Act::Sigmoid => v.iter_mut().for_each(|x| *x = sigmoid_fast(*x + bias)),
        Act::Silu => v.iter_mut().for_each(|x| {
            let y = *x + bias;
            *x = y * sigmoid_fast(y)
        }),
        Act::HardSwish => v
            .iter_mut()
            .for_each(|x| *x = Act::HardSwish.apply(*x + bias)),
        Act::HardSigmoid { .. } => v.iter_mut().for_each(|x| *x = act.apply(*x + bias)),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn bias_act_avx2(v: &mut [f32], bias: f32, act: Act) {
    bias_act_generic(v, bias, act)
}

/// AVX-512 version: the same exponential with `scalef` for the 2^k step and a Newton-refined
/// `rcp14` instead of a division (relative error ~1e-7, as the portable version).
#[cfg(all(target_arch = "x86_64", rpeod_avx512))]
#[clippy::msrv = "1.89"]
#[target_feature(enable = "avx512f")]
fn bias_act_avx512(v: &mut [f32], bias: f32, act: Act) {
    use std::arch::x86_64::*;
    let (lo, hi) = (_mm512_set1_ps(-87.0), _mm512_set1_ps(88.0));
    let log2e = _mm512_set1_ps(std::f32::consts::LOG2_E);
    let (ln2_hi, ln2_lo) = (_mm512_set1_ps(0.693_359_4), _mm512_set1_ps(-2.121_944_4e-4));
    let c = [
        0.001_388_89f32,
        0.008_333_452,
        0.041_666_668,
        0.166_666_67,
        0.5,
        1.0,
        1.0,
    ]
    .map(|x| _mm512_set1_ps(x));
    let one = _mm512_set1_ps(1.0);
    let two = _mm512_set1_ps(2.0);
    let b = _mm512_set1_ps(bias);
    let zero = _mm512_setzero_ps();
    let exp = |x: __m512| {
        let x = _mm512_min_ps(_mm512_max_ps(x, lo), hi);
        let k = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(x, log2e),
        );
        let r = _mm512_fnmadd_ps(k, ln2_hi, x);
        let r = _mm512_fnmadd_ps(k, ln2_lo, r);
        let mut p = c[0];
        for ci in &c[1..] {
            p = _mm512_fmadd_ps(p, r, *ci);
        }
        _mm512_scalef_ps(p, k)
    };
    let recip = |d: __m512| {
        let r = _mm512_rcp14_ps(d);
        _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, two))
    };
    let f = |x: __m512| {
        let y = _mm512_add_ps(x, b);
        match act {
            Act::None => y,
            Act::Relu => _mm512_max_ps(y, zero),
            Act::Sigmoid => recip(_mm512_add_ps(one, exp(_mm512_sub_ps(zero, y)))),
            Act::Silu => _mm512_mul_ps(y, recip(_mm512_add_ps(one, exp(_mm512_sub_ps(zero, y))))),
            Act::HardSwish => {
                let r6 = _mm512_min_ps(
                    _mm512_max_ps(_mm512_add_ps(y, _mm512_set1_ps(3.0)), zero),
                    _mm512_set1_ps(6.0),
                );
                _mm512_mul_ps(y, _mm512_mul_ps(r6, _mm512_set1_ps(1.0 / 6.0)))
            }
            Act::HardSigmoid { alpha, beta } => _mm512_min_ps(
                _mm512_max_ps(
                    _mm512_fmadd_ps(y, _mm512_set1_ps(alpha), _mm512_set1_ps(beta)),
                    zero,
                ),
                one,
            ),
        }
    };
    let mut chunks = v.chunks_exact_mut(16);
    for ch in &mut chunks {
        // SAFETY: `ch` holds exactly 16 floats.
        unsafe {
            let x = _mm512_loadu_ps(ch.as_ptr());
            _mm512_storeu_ps(ch.as_mut_ptr(), f(x));
        }
    }
    let rest = chunks.into_remainder();
    if !rest.is_empty() {
        let mask: __mmask16 = (1u32 << rest.len()).wrapping_sub(1) as u16;
        // SAFETY: the mask limits the access to the `rest.len()` floats of `rest`.
        unsafe {
            let x = _mm512_maskz_loadu_ps(mask, rest.as_ptr());
            _mm512_mask_storeu_ps(rest.as_mut_ptr(), mask, f(x));
        }
    }
}

/// `v[i] = act(v[i] + bias)` in place.
pub fn bias_act(v: &mut [f32], bias: f32, act: Act) {
    #[cfg(target_arch = "x86_64")]
    let level = crate::simd::level();
    #[cfg(all(target_arch = "x86_64", rpeod_avx512))]
    if level.avx512() {
        // SAFETY: the level never exceeds what the CPU runs, and this one has AVX-512F.
        unsafe { bias_act_avx512(v, bias, act) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if level.avx2_fma() {
        // SAFETY: the level never exceeds what the CPU runs, and this one has AVX2 and FMA.
        unsafe { bias_act_avx2(v, bias, act) };
        return;
    }
    bias_act_generic(v, bias, act)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simd::{SimdLevel, for_each_level};

    #[test]
    fn exp_matches_libm() {
        let mut worst = 0.0f64;
        let mut x = -80.0f32;
        while x < 80.0 {
            let rel = ((exp_fast(x) as f64) - (x as f64).exp()).abs() / (x as f64).exp();
            worst = worst.max(rel);
            x += 0.013;
        }
        assert!(worst < 1e-6, "worst relative error {worst}");
        assert_eq!(exp_fast(-1000.0), exp_fast(-87.0));
        assert!(exp_fast(1000.0).is_finite());
    }

    /// On every SIMD path.
    #[test]
    fn vector_path_matches_scalar_formula() {
        for_each_level(
            "bias_act",
            &SimdLevel::ALL,
            vector_path_matches_scalar_formula_here,
        );
    }

    fn vector_path_matches_scalar_formula_here(level: SimdLevel) {
        // 37 values: two full vectors and a masked tail on the AVX-512 path.
        for act in [
            Act::None,
            Act::Relu,
            Act::Sigmoid,
            Act::Silu,
            Act::HardSwish,
            Act::HardSigmoid {
                alpha: 0.2,
                beta: 0.5,
            },
        ] {
            let x: Vec<f32> = (0..37).map(|i| (i as f32 - 18.0) * 2.7).collect();
            let mut v = x.clone();
            bias_act(&mut v, 0.25, act);
            for (a, &xi) in v.iter().zip(&x) {
                let y = (xi + 0.25) as f64;
                let s = 1.0 / (1.0 + (-y).exp());
                let want = match act {
                    Act::None => y,
                    Act::Relu => y.max(0.0),
                    Act::Sigmoid => s,
                    Act::Silu => y * s,
                    Act::HardSwish => y * (y + 3.0).clamp(0.0, 6.0) / 6.0,
                    Act::HardSigmoid { alpha, beta } => {
                        (alpha as f64 * y + beta as f64).clamp(0.0, 1.0)
                    }
                };
                assert!(
                    (*a as f64 - want).abs() <= 1e-6 * want.abs().max(1.0),
                    "{level} {act:?} {xi}: {a} vs {want}"
                );
            }
        }
    }

    #[test]
    fn activations() {
        let mut v = vec![-2.0, 0.0, 3.0];
        bias_act(&mut v, 1.0, Act::Silu);
        let want = [-1.0f32, 1.0, 4.0].map(|y| y / (1.0 + (-y).exp()));
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-6);
        }
        let mut v = vec![-2.0, 0.5];
        bias_act(&mut v, 0.0, Act::Relu);
        assert_eq!(v, vec![0.0, 0.5]);
    }
}
