//! The fuzz targets on stable Rust, bounded (CI): every target of `fuzz/` runs on its seed
//! corpus (`fuzz/corpus/<target>/`), on every crash input kept as a regression
//! (`fuzz/regressions/<target>/`), and on seeded random mutations of the seeds. The long runs
//! use cargo-fuzz on nightly (`fuzz/README.md`). `NFSLAM_FUZZ_RUNS` sets the mutations per
//! target (default 300).

#[path = "../fuzz/src/bodies.rs"]
#[allow(missing_docs, clippy::all)]
mod bodies;

use nfslam_tests::repo;
use std::path::PathBuf;

/// SplitMix64: the mutations are the same on every run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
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

/// A few libFuzzer-like mutations of `seed`: bit flips, interesting values, inserted, erased
/// and duplicated runs, truncation.
fn mutate(rng: &mut Rng, seed: &[u8]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        let n = v.len();
        match rng.below(7) {
            0 if n > 0 => {
                let i = rng.below(n);
                v[i] ^= 1 << rng.below(8);
            }
            1 if n > 0 => {
                let i = rng.below(n);
                v[i] = [0u8, 0xff, 0x7f, 0x80, 1][rng.below(5)];
            }
            2 if n >= 8 => {
                let i = rng.below(n - 7);
                let x: u64 = [0, u64::MAX, 1 << 40, u32::MAX as u64, 0x8000_0000][rng.below(5)];
                v[i..i + 8].copy_from_slice(&x.to_le_bytes());
            }
            3 => {
                let i = rng.below(n + 1);
                let len = 1 + rng.below(16);
                let bytes: Vec<u8> = (0..len).map(|_| rng.next() as u8).collect();
                v.splice(i..i, bytes);
            }
            4 if n > 0 => {
                let i = rng.below(n);
                let len = 1 + rng.below((n - i).min(64));
                v.drain(i..i + len);
            }
            5 if n > 0 => {
                let i = rng.below(n);
                let len = 1 + rng.below((n - i).min(64));
                let copy = v[i..i + len].to_vec();
                let at = rng.below(v.len() + 1);
                v.splice(at..at, copy);
            }
            _ if n > 0 => v.truncate(rng.below(n)),
            _ => v.push(rng.next() as u8),
        }
    }
    v
}

fn files(dir: PathBuf) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<_> = std::fs::read_dir(&dir)
        .map(|d| {
            d.flatten()
                .filter(|e| e.path().is_file())
                .map(|e| {
                    (
                        e.path().display().to_string(),
                        std::fs::read(e.path()).unwrap(),
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

#[test]
fn every_fuzz_target_survives_its_corpus_regressions_and_mutations() {
    let runs: usize = std::env::var("NFSLAM_FUZZ_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300);
    let failures_dir = repo().join("target/fuzz-failures");
    let mut failures = Vec::new();
    for (k, (name, target)) in bodies::TARGETS.iter().enumerate() {
        let seeds = files(repo().join("fuzz/corpus").join(name));
        assert!(!seeds.is_empty(), "fuzz/corpus/{name} has no seeds");
        let mut inputs = seeds.clone();
        inputs.extend(files(repo().join("fuzz/regressions").join(name)));
        let mut rng = Rng(0x5eed + k as u64);
        for i in 0..runs {
            let (from, seed) = &seeds[i % seeds.len()];
            inputs.push((format!("mutation {i} of {from}"), mutate(&mut rng, seed)));
        }
        for (what, data) in &inputs {
            let result = std::panic::catch_unwind(|| target(data));
            if result.is_err() {
                std::fs::create_dir_all(&failures_dir).unwrap();
                let path = failures_dir.join(format!("{name}-{}", failures.len()));
                std::fs::write(&path, data).unwrap();
                failures.push(format!("{name}: {what} (input kept in {})", path.display()));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "fuzz targets panicked (replay with cargo +nightly fuzz run TARGET FILE):\n{}",
        failures.join("\n")
    );
}
