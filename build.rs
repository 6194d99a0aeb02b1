//! Build script: enables the detector's AVX-512 kernels where the compiler has them stable.
//!
//! The crate's MSRV is 1.85, but AVX-512 intrinsics and `target_feature(enable = "avx512f")`
//! are stable only from Rust 1.89; older compilers build the AVX2/portable paths alone.

use std::process::Command;

fn main() {
    println!("cargo::rustc-check-cfg=cfg(rpeod_avx512)");
    println!("cargo::rerun-if-env-changed=RUSTC");
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let minor = Command::new(rustc)
        .arg("--version")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|v| v.split_whitespace().nth(1).map(str::to_string))
        .and_then(|v| v.split('.').nth(1).and_then(|m| m.parse::<u32>().ok()));
    if minor.is_some_and(|m| m >= 89) {
        println!("cargo::rustc-cfg=rpeod_avx512");
    }
}
