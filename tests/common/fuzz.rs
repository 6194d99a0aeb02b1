//! The mutation-fuzzing harness of `tests/fuzz_parsers.rs`: seeded mutations of valid inputs,
//! each case on its own thread under `catch_unwind` with a time budget.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub const DEFAULT_SEED: u64 = 0x5eed_f022;
/// Far above any case here on a loaded 2-core machine: reaching it means a hang.
pub const CASE_BUDGET: Duration = Duration::from_secs(30);

pub fn seed() -> u64 {
    std::env::var("RPEOD_FUZZ_SEED")
        .ok()
        .and_then(|s| {
            let s = s.trim();
            match s.strip_prefix("0x") {
                Some(h) => u64::from_str_radix(h, 16).ok(),
                None => s.parse().ok(),
            }
        })
        .unwrap_or(DEFAULT_SEED)
}

pub fn cases(n: usize) -> usize {
    let scale: f64 = std::env::var("RPEOD_FUZZ_SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1.0);
    ((n as f64 * scale).round() as usize).max(1)
}

/// One parser's seeded stream, independent of the other parsers' case counts.
pub fn rng_for(parser: &str) -> ChaCha8Rng {
    let h = parser.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    });
    ChaCha8Rng::seed_from_u64(seed() ^ h)
}

// ---------------------------------------------------------------------------------------------
// Mutations
// ---------------------------------------------------------------------------------------------

/// Values that break number parsing and range checks.
pub const NUMBERS: &[&str] = &[
    "NaN",
    "nan",
    "inf",
    "-inf",
    "1e309",
    "-1e309",
    "1e-320",
    "0",
    "-0",
    "-1",
    "4294967296",
    "18446744073709551616",
    "9223372036854775807",
    "-9223372036854775808",
    "99999999999999999999999999999999999999",
    "1e18",
    "0.0",
    "1.5",
    "0x10",
];

/// Syntax of the formats parsed here.
pub const SYNTAX: &[&str] = &[
    "",
    "\"",
    "'",
    ",",
    ":",
    "#",
    "%",
    "[",
    "]",
    "{",
    "}",
    "=",
    "\t",
    " ",
    "\n",
    "\r\n",
    "---",
    "%YAML:1.0",
    "&a",
    "*a",
    "!!binary",
    "\\",
    "\u{0}",
    "é",
    "\u{feff}",
    "[[",
    "]]",
    "- ",
    "|",
];

/// Applies 1 to 3 random mutations; `text` adds line, field and token mutations. Returns the
/// bytes and a description of what was done (for reproducing a failure by hand).
pub fn mutate(rng: &mut ChaCha8Rng, base: &[u8], text: bool) -> (Vec<u8>, String) {
    let mut v = base.to_vec();
    let mut what = Vec::new();
    for _ in 0..rng.random_range(1..=3) {
        let kinds = if text { 11 } else { 6 };
        let pos = if v.is_empty() {
            0
        } else {
            rng.random_range(0..v.len())
        };
        match rng.random_range(0..kinds) {
            0 => {
                if !v.is_empty() {
                    let bit = rng.random_range(0..8);
                    v[pos] ^= 1 << bit;
                    what.push(format!("flip bit {bit} at {pos}"));
                }
            }
            1 => {
                v.truncate(pos);
                what.push(format!("truncate at {pos}"));
            }
            2 => {
                let n = rng.random_range(1..=16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                v.splice(pos..pos, bytes);
                what.push(format!("insert {n} random bytes at {pos}"));
            }
            3 => {
                let end = (pos + rng.random_range(1..=64)).min(v.len());
                v.drain(pos..end);
                what.push(format!("delete {pos}..{end}"));
            }
            4 => {
                let end = (pos + rng.random_range(1..=64)).min(v.len());
                let chunk = v[pos..end].to_vec();
                let at = rng.random_range(0..=v.len());
                v.splice(at..at, chunk);
                what.push(format!("copy {pos}..{end} to {at}"));
            }
            5 => {
                if !v.is_empty() {
                    let b =
                        [0u8, 0xff, 0x7f, 0x80, b'\n', b',', b'-', b'.'][rng.random_range(0..8)];
                    v[pos] = b;
                    what.push(format!("set byte {pos} to {b:#x}"));
                }
            }
            6 | 7 => {
                // Replace the number nearest to `pos` (or insert one) with an awkward value.
                let tok = NUMBERS[rng.random_range(0..NUMBERS.len())];
                let (s, e) = number_at(&v, pos);
                v.splice(s..e, tok.bytes());
                what.push(format!("number {s}..{e} -> {tok}"));
            }
            8 => {
                let tok = SYNTAX[rng.random_range(0..SYNTAX.len())];
                v.splice(pos..pos, tok.bytes());
                what.push(format!("insert {tok:?} at {pos}"));
            }
            9 => what.push(mutate_lines(rng, &mut v)),
            _ => what.push(swap_fields(rng, &mut v)),
        }
    }
    (v, what.join("; "))
}

/// The span of the number (digits, sign, point, exponent) at or after `pos`; empty at `pos`
/// when there is none.
pub fn number_at(v: &[u8], pos: usize) -> (usize, usize) {
    let is_num = |b: u8| b.is_ascii_digit() || b == b'.' || b == b'-' || b == b'+' || b == b'e';
    let Some(start) = (pos..v.len()).find(|&i| v[i].is_ascii_digit()) else {
        return (pos, pos);
    };
    let mut s = start;
    while s > 0 && is_num(v[s - 1]) {
        s -= 1;
    }
    let mut e = start;
    while e < v.len() && is_num(v[e]) {
        e += 1;
    }
    (s, e)
}

pub fn split_lines(v: &[u8]) -> Vec<Vec<u8>> {
    v.split(|&b| b == b'\n').map(<[u8]>::to_vec).collect()
}

pub fn mutate_lines(rng: &mut ChaCha8Rng, v: &mut Vec<u8>) -> String {
    let mut lines = split_lines(v);
    let n = lines.len();
    let (a, b) = (rng.random_range(0..n), rng.random_range(0..n));
    let what = match rng.random_range(0..3) {
        0 => {
            lines.remove(a);
            format!("delete line {}", a + 1)
        }
        1 => {
            let l = lines[a].clone();
            lines.insert(b, l);
            format!("copy line {} before line {}", a + 1, b + 1)
        }
        _ => {
            lines.swap(a, b);
            format!("swap lines {} and {}", a + 1, b + 1)
        }
    };
    *v = lines.join(&b'\n');
    what
}

pub fn swap_fields(rng: &mut ChaCha8Rng, v: &mut Vec<u8>) -> String {
    let mut lines = split_lines(v);
    let k = rng.random_range(0..lines.len());
    let sep = if lines[k].contains(&b',') { b',' } else { b' ' };
    let mut fields: Vec<Vec<u8>> = lines[k].split(|&b| b == sep).map(<[u8]>::to_vec).collect();
    let (a, b) = (
        rng.random_range(0..fields.len()),
        rng.random_range(0..fields.len()),
    );
    let what = if rng.random_bool(0.5) {
        fields.swap(a, b);
        format!("line {}: swap fields {} and {}", k + 1, a + 1, b + 1)
    } else {
        fields.remove(a);
        format!("line {}: delete field {}", k + 1, a + 1)
    };
    lines[k] = fields.join(&sep);
    *v = lines.join(&b'\n');
    what
}

/// The first `n` lines of a text file (keeps the real files' header and format, smaller).
pub fn head(path: &Path, n: usize) -> Vec<u8> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut out: String = text.lines().take(n).collect::<Vec<_>>().join("\n");
    out.push('\n');
    out.into_bytes()
}

// ---------------------------------------------------------------------------------------------
// The harness
// ---------------------------------------------------------------------------------------------

/// How one case ended when it did not fail.
pub enum Outcome {
    Accepted,
    Refused,
}

/// A parser's check: the index of the base input a case came from, the case's bytes and a
/// scratch folder.
pub type Check = dyn Fn(usize, Vec<u8>, &Path) -> Result<Outcome, String> + Send + Sync;

/// Runs `check` on `n` mutations of the `bases` (cycled), each on its own thread with a scratch
/// folder; fails with every case that panicked, hung or was refused without naming its input.
pub fn fuzz(parser: &str, bases: &[(String, Vec<u8>)], n: usize, text: bool, check: Arc<Check>) {
    assert!(!bases.is_empty(), "{parser}: no base inputs");
    let mut rng = rng_for(parser);
    let scratch = tempfile::tempdir().unwrap();
    let started = Instant::now();
    let (mut accepted, mut refused, mut failures) = (0, 0, Vec::new());
    let n = cases(n);
    // The unmutated bases must be accepted: otherwise the cases test nothing.
    for (b, (name, data)) in bases.iter().enumerate() {
        match run_case(parser, &check, b, data.clone(), scratch.path()) {
            Ok(Outcome::Accepted) => {}
            Ok(Outcome::Refused) => panic!("{parser}: the valid base `{name}` is refused"),
            Err(e) => panic!("{parser}: the valid base `{name}`: {e}"),
        }
    }
    for k in 0..n {
        let b = k % bases.len();
        let (name, base) = &bases[b];
        let (data, what) = mutate(&mut rng, base, text);
        match run_case(parser, &check, b, data, scratch.path()) {
            Ok(Outcome::Accepted) => accepted += 1,
            Ok(Outcome::Refused) => refused += 1,
            Err(e) => failures.push(format!("case {k} ({name}: {what}): {e}")),
        }
    }
    eprintln!(
        "{parser}: {n} cases (seed {:#x}): {accepted} accepted, {refused} refused, {} failed, {:.1} s",
        seed(),
        failures.len(),
        started.elapsed().as_secs_f64()
    );
    assert!(
        failures.is_empty(),
        "{parser} (RPEOD_FUZZ_SEED={:#x}), {} failures:\n{}",
        seed(),
        failures.len(),
        failures
            .iter()
            .take(12)
            .cloned()
            .collect::<Vec<_>>()
            .join("\n")
    );
}

/// One case on its own thread: its outcome, or why it failed (panic, hang, unnamed input).
pub fn run_case(
    parser: &str,
    check: &Arc<Check>,
    base: usize,
    data: Vec<u8>,
    dir: &Path,
) -> Result<Outcome, String> {
    let (tx, rx) = mpsc::channel();
    let check = Arc::clone(check);
    let dir = dir.to_path_buf();
    std::thread::Builder::new()
        .name(format!("fuzz-{parser}"))
        .spawn(move || {
            let r = catch_unwind(AssertUnwindSafe(|| check(base, data, &dir)));
            let _ = tx.send(r.map_err(|p| {
                p.downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "a non-string panic".into())
            }));
        })
        .unwrap();
    match rx.recv_timeout(CASE_BUDGET) {
        Ok(Ok(r)) => r,
        Ok(Err(panic)) => Err(format!("panicked: {panic}")),
        Err(_) => Err(format!("no result within {CASE_BUDGET:?} (a hang?)")),
    }
}

/// `Refused` when `msg` names `input`, else why not.
pub fn named(msg: String, input: &str) -> Result<Outcome, String> {
    if msg.contains(input) {
        Ok(Outcome::Refused)
    } else {
        Err(format!("the error does not name `{input}`: {msg}"))
    }
}

pub fn write(dir: &Path, name: &str, data: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, data).unwrap();
    p
}

/// A small generated EuRoC sequence (used where the shared data is absent, and beside it).
pub fn fixture_seq(dir: &Path) -> PathBuf {
    let seq = dir.join("fixture");
    rpeod::dataset::fixture::write_fixture(
        &seq,
        &rpeod::dataset::fixture::FixtureSpec {
            seconds: 0.5,
            ..Default::default()
        },
    )
    .unwrap();
    seq
}

pub fn euroc_micro() -> Option<PathBuf> {
    super::common::shared("data/euroc/V1_01_micro")
}

// ---------------------------------------------------------------------------------------------
// The parsers
// ---------------------------------------------------------------------------------------------
