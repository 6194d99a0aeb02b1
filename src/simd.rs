//! Which SIMD twin a kernel runs: the CPU is asked once per process, and every kernel with an
//! x86-64 twin (front-end KLT, affine alignment, Shi-Tomasi response; the detector's activation,
//! depthwise convolution and AVX-512 micro-kernel) dispatches on the same [`level`].
//!
//! `RPEOD_SIMD=portable|avx2|avx512` lowers the level (never above what the CPU and the compiler
//! can run), so benches and whole test runs can exercise the portable code on x86-64, the code
//! the aarch64 vehicles run. Unit tests choose a level per thread instead (`for_each_level`),
//! and print the levels this CPU cannot run, so a skipped path is visible in the test log.

use std::fmt;
use std::sync::OnceLock;

/// The environment variable that lowers the SIMD level.
pub const SIMD_ENV: &str = "RPEOD_SIMD";

/// A family of kernels, ordered: each level can run the ones below it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SimdLevel {
    /// Plain Rust, compiled for the target's baseline (SSE2 on x86-64, NEON on aarch64).
    Portable,
    /// x86-64 AVX2 with FMA.
    Avx2Fma,
    /// x86-64 AVX-512F (with AVX2 and FMA); needs a compiler with it stable (cfg `rpeod_avx512`).
    Avx512,
}

impl SimdLevel {
    /// Every level, lowest first.
    pub const ALL: [SimdLevel; 3] = [SimdLevel::Portable, SimdLevel::Avx2Fma, SimdLevel::Avx512];

    /// The name `RPEOD_SIMD` takes.
    pub fn name(self) -> &'static str {
        match self {
            SimdLevel::Portable => "portable",
            SimdLevel::Avx2Fma => "avx2",
            SimdLevel::Avx512 => "avx512",
        }
    }

    /// The level `name` names (as [`SimdLevel::name`] writes it, any case).
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL
            .into_iter()
            .find(|l| l.name().eq_ignore_ascii_case(name.trim()))
    }

    /// Whether the AVX2/FMA kernels may run.
    pub fn avx2_fma(self) -> bool {
        self >= SimdLevel::Avx2Fma
    }

    /// Whether the AVX-512 kernels may run.
    pub fn avx512(self) -> bool {
        self >= SimdLevel::Avx512
    }

    /// Whether this CPU and this build can run the level's kernels.
    pub fn runnable(self) -> bool {
        self <= detected()
    }
}

impl fmt::Display for SimdLevel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The highest level this CPU and this build can run, detected once.
pub fn detected() -> SimdLevel {
    static DETECTED: OnceLock<SimdLevel> = OnceLock::new();
    *DETECTED.get_or_init(detect)
}

#[cfg(target_arch = "x86_64")]
fn detect() -> SimdLevel {
    use std::arch::is_x86_feature_detected as has;
    if !(has!("avx2") && has!("fma")) {
        return SimdLevel::Portable;
    }
    #[cfg(rpeod_avx512)]
    if has!("avx512f") {
        return SimdLevel::Avx512;
    }
    SimdLevel::Avx2Fma
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> SimdLevel {
    SimdLevel::Portable
}

/// Why this CPU or build cannot run `level` (`None` when it can).
pub fn missing(level: SimdLevel) -> Option<&'static str> {
    if level.runnable() {
        return None;
    }
    if !cfg!(target_arch = "x86_64") {
        return Some("not an x86-64 target");
    }
    Some(match level {
        SimdLevel::Avx512 if !cfg!(rpeod_avx512) => {
            "the compiler has no stable AVX-512 (cfg rpeod_avx512, see build.rs)"
        }
        SimdLevel::Avx512 if detected().avx2_fma() => "the CPU lacks AVX-512F",
        _ => "the CPU lacks AVX2 or FMA",
    })
}

/// The level the kernels run at: [`detected`], lowered by `RPEOD_SIMD` when that is set.
/// Decided once per process (in unit tests, `for_each_level` sets it per thread).
pub fn level() -> SimdLevel {
    #[cfg(test)]
    if let Some(l) = FORCED.get() {
        return l;
    }
    static LEVEL: OnceLock<SimdLevel> = OnceLock::new();
    *LEVEL.get_or_init(|| {
        let request = std::env::var(SIMD_ENV).ok();
        let (l, warning) = choose(request.as_deref(), detected());
        if let Some(w) = warning {
            tracing::warn!("{w}");
        }
        l
    })
}

/// The level for a `RPEOD_SIMD` value on a CPU that runs `cpu`, and a warning when the value
/// is not used as given (unknown, or above what the CPU runs). Empty or `auto` means `cpu`.
fn choose(request: Option<&str>, cpu: SimdLevel) -> (SimdLevel, Option<String>) {
    let Some(r) = request.map(str::trim).filter(|r| !r.is_empty()) else {
        return (cpu, None);
    };
    if r.eq_ignore_ascii_case("auto") {
        return (cpu, None);
    }
    match SimdLevel::parse(r) {
        Some(l) if l <= cpu => (l, None),
        Some(l) => (
            cpu,
            Some(format!(
                "{SIMD_ENV}={r}: this CPU and build run at most {cpu}, so {cpu} kernels run instead of {l}"
            )),
        ),
        None => (
            cpu,
            Some(format!(
                "{SIMD_ENV}={r} is not one of auto, portable, avx2, avx512; {cpu} kernels run"
            )),
        ),
    }
}

#[cfg(test)]
thread_local! {
    static FORCED: std::cell::Cell<Option<SimdLevel>> = const { std::cell::Cell::new(None) };
}

/// Runs `f` once per level of `levels` this CPU can run, with [`level`] returning that level on
/// this thread (kernels on other threads, a rayon pool's, keep the process level), and prints
/// each level it cannot run, naming `test`.
#[cfg(test)]
pub(crate) fn for_each_level(test: &str, levels: &[SimdLevel], mut f: impl FnMut(SimdLevel)) {
    struct Reset;
    impl Drop for Reset {
        fn drop(&mut self) {
            FORCED.set(None);
        }
    }
    for &l in levels {
        match missing(l) {
            None => {
                let _reset = Reset;
                FORCED.set(Some(l));
                f(l);
            }
            Some(why) => eprintln!("SKIPPED: {test}: the {l} path, {why}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one line CI's log shows: the SIMD paths the parity tests ran on this machine (each
    /// runs [`for_each_level`] over its kernel's levels) and the ones they could not.
    #[test]
    fn simd_paths_tested() {
        let (run, not): (Vec<_>, Vec<_>) = SimdLevel::ALL.into_iter().partition(|l| l.runnable());
        let names = |v: &[SimdLevel]| v.iter().map(|l| l.name()).collect::<Vec<_>>().join(", ");
        println!("simd paths tested: {}", names(&run));
        for l in &not {
            println!("simd path NOT tested: {l} ({})", missing(*l).unwrap_or(""));
        }
        assert_eq!(run.first(), Some(&SimdLevel::Portable));
        // Detection agrees with the CPU's own answer.
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            assert_eq!(detected().avx2_fma(), has!("avx2") && has!("fma"));
            assert_eq!(
                detected().avx512(),
                cfg!(rpeod_avx512) && has!("avx2") && has!("fma") && has!("avx512f")
            );
        }
        #[cfg(not(target_arch = "x86_64"))]
        assert_eq!(detected(), SimdLevel::Portable);
    }

    #[test]
    fn the_environment_lowers_the_level_but_never_raises_it() {
        use SimdLevel::*;
        assert_eq!(choose(None, Avx512), (Avx512, None));
        assert_eq!(choose(Some(" "), Avx2Fma), (Avx2Fma, None));
        assert_eq!(choose(Some("auto"), Avx2Fma), (Avx2Fma, None));
        assert_eq!(choose(Some("portable"), Avx512), (Portable, None));
        assert_eq!(choose(Some("AVX2"), Avx512), (Avx2Fma, None));
        assert_eq!(choose(Some("avx512"), Avx512), (Avx512, None));
        let (l, w) = choose(Some("avx512"), Avx2Fma);
        assert_eq!(l, Avx2Fma);
        assert!(w.unwrap().contains("at most avx2"));
        let (l, w) = choose(Some("sse9"), Portable);
        assert_eq!(l, Portable);
        assert!(w.unwrap().contains("RPEOD_SIMD=sse9"));
        for l in SimdLevel::ALL {
            assert_eq!(SimdLevel::parse(l.name()), Some(l));
        }
    }

    #[test]
    fn a_forced_level_holds_on_this_thread_only_and_ends_with_the_call() {
        let before = level();
        let mut seen = Vec::new();
        for_each_level("simd", &SimdLevel::ALL, |l| {
            seen.push(level());
            assert_eq!(level(), l);
            let other = std::thread::spawn(level).join().unwrap();
            assert_eq!(other, before);
        });
        assert_eq!(level(), before);
        let want: Vec<_> = SimdLevel::ALL
            .into_iter()
            .filter(|l| l.runnable())
            .collect();
        assert_eq!(seen, want);
    }
}
