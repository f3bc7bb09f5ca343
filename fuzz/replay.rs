//! The stable-Rust replay of the fuzz targets, included by `server/tests/fuzz_corpus.rs` and
//! `models/tests/fuzz_corpus.rs` (`#[path]`): every committed seed of `fuzz/corpus/<target>/`
//! through the target's entry point, then a deterministic, seeded loop of byte mutations of the
//! seeds (flips, interesting values, inserts, deletes, duplications, splices) for a fixed time.
//! An input that panics is written to the system temp directory and named in the failure, so
//! that `cargo fuzz run <target> <file>` (or the test again) reproduces it.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Seconds of mutation per target: `LMAP_FUZZ_REPLAY_SECS`, else `default`.
pub fn budget(default: f64) -> Duration {
    let s = std::env::var("LMAP_FUZZ_REPLAY_SECS")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(default);
    Duration::from_secs_f64(s.max(0.0))
}

/// The committed seeds of `target`, sorted by name.
pub fn seeds(corpus: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out: Vec<(PathBuf, Vec<u8>)> = std::fs::read_dir(corpus)
        .unwrap_or_else(|e| panic!("{}: {e}", corpus.display()))
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .map(|p| {
            let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            (p, bytes)
        })
        .collect();
    out.sort();
    out
}

/// SplitMix64: a tiny deterministic generator (no dependency).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

/// Bytes that often matter: boundaries of integers and the bits of special floats.
const INTERESTING: &[&[u8]] = &[
    &[0],
    &[1],
    &[0x7f],
    &[0x80],
    &[0xff],
    &[0xff, 0xff, 0xff, 0xff],
    &[0x00, 0x00, 0xc0, 0x7f], // f32 NaN
    &[0x00, 0x00, 0x80, 0x7f], // f32 +Inf
    &[0x00, 0x00, 0x80, 0xff], // f32 -Inf
    &[0xff, 0xff, 0x7f, 0x7f], // f32::MAX
    &[0x01, 0x00, 0x00, 0x00], // f32 subnormal
    &[0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x7f],
];

/// One to four mutations of `input`, splicing from `other`.
fn mutate(rng: &mut Rng, input: &mut Vec<u8>, other: &[u8]) {
    for _ in 0..1 + rng.below(4) {
        let len = input.len();
        match rng.below(7) {
            0 if len > 0 => {
                let i = rng.below(len);
                input[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                input[i] = rng.next() as u8;
            }
            2 => {
                let v = INTERESTING[rng.below(INTERESTING.len())];
                let i = rng.below(len + 1);
                let end = (i + v.len()).min(len);
                input.splice(i..end, v.iter().copied());
            }
            3 => {
                let i = rng.below(len + 1);
                let n = 1 + rng.below(8);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                input.splice(i..i, bytes);
            }
            4 if len > 0 => {
                let i = rng.below(len);
                let n = 1 + rng.below((len - i).min(16));
                input.drain(i..i + n);
            }
            5 if len > 0 => {
                let i = rng.below(len);
                let n = 1 + rng.below((len - i).min(16));
                let copy = input[i..i + n].to_vec();
                let at = rng.below(len + 1);
                input.splice(at..at, copy);
            }
            _ if !other.is_empty() => {
                let i = rng.below(other.len());
                let n = 1 + rng.below((other.len() - i).min(64));
                let at = rng.below(len + 1);
                let end = (at + n).min(len);
                input.splice(at..end, other[i..i + n].iter().copied());
            }
            _ => input.push(rng.next() as u8),
        }
    }
    input.truncate(1 << 16);
}

/// Runs `entry` on `input`; on a panic, saves the input and fails naming it.
fn run(target: &str, what: &str, entry: fn(&[u8]), input: &[u8]) {
    if catch_unwind(AssertUnwindSafe(|| entry(input))).is_err() {
        let path = std::env::temp_dir().join(format!("{target}-crash-{what}.bin"));
        let _ = std::fs::write(&path, input);
        panic!(
            "{target}: {what} panicked; the input is in {} (replay it with \
             `cargo fuzz run {target} {}` from fuzz/)",
            path.display(),
            path.display()
        );
    }
}

/// Replays every seed of `corpus`, then mutates them for `budget` with the generator seeded
/// by `seed`. Returns (seeds, mutated inputs run).
pub fn replay(
    target: &str,
    corpus: &Path,
    entry: fn(&[u8]),
    budget: Duration,
    seed: u64,
) -> (usize, u64) {
    let seeds = seeds(corpus);
    assert!(!seeds.is_empty(), "{}: no seeds", corpus.display());
    for (path, bytes) in &seeds {
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        run(target, &format!("seed-{name}"), entry, bytes);
    }
    let mut rng = Rng(seed);
    let start = Instant::now();
    let mut runs = 0u64;
    while start.elapsed() < budget {
        let mut input = seeds[rng.below(seeds.len())].1.clone();
        let other = &seeds[rng.below(seeds.len())].1;
        mutate(&mut rng, &mut input, other);
        run(target, &format!("seed{seed}-run{runs}"), entry, &input);
        runs += 1;
    }
    eprintln!(
        "{target}: {} seeds, {runs} mutated inputs in {:.1} s",
        seeds.len(),
        start.elapsed().as_secs_f64()
    );
    (seeds.len(), runs)
}
