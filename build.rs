//! Build script: enables the detector's AVX-512 kernels where the compiler has them stable.
//!
//! The crate's MSRV is 1.85, but AVX-512 intrinsics and `target_feature(enable = "avx512f")`
//! are stable only from Rust 1.89. Rather than parse a version, `autocfg` compiles a small
//! AVX-512 function for the target: where that builds, cfg `rpeod_avx512` is set; older
//! compilers and other targets build the AVX2/portable paths alone.

/// Uses what the kernels use: a safe `target_feature` function, masked loads, `scalef` and a
/// const-generic rounding mode. Lints are off: under `cargo clippy -- -D warnings` the probe is
/// compiled by clippy with the same flags, and must fail only for want of AVX-512.
const AVX512_PROBE: &str = r#"
#![allow(warnings, clippy::all, clippy::pedantic)]
use std::arch::x86_64::*;

#[target_feature(enable = "avx512f")]
pub fn probe(x: &[f32]) -> __m512 {
    let mask: __mmask16 = ((1u32 << x.len().min(16)) - 1) as u16;
    let v = unsafe { _mm512_maskz_loadu_ps(mask, x.as_ptr()) };
    unsafe { _mm512_scalef_ps(v, _mm512_roundscale_ps::<0>(v)) }
}
"#;

fn main() {
    autocfg::emit_possibility("rpeod_avx512");
    autocfg::rerun_path("build.rs");
    if autocfg::new().probe_raw(AVX512_PROBE).is_ok() {
        autocfg::emit("rpeod_avx512");
    }
}
