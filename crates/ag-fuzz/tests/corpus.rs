//! The fuzz targets in the test command: every committed corpus entry (`fuzz/corpus/TARGET/`,
//! seeds and what libFuzzer's coverage-guided runs kept, and `fuzz/regressions/TARGET/`, inputs
//! that once crashed a target) replayed through its target, then a
//! short seeded mutation run per target. The mutation run is not coverage-guided (that is
//! `scripts/fuzz.sh`, libFuzzer through cargo fuzz): it is a fixed, repeatable sample of
//! corruptions of the corpus (bit flips, boundary bytes, insertions, deletions, repeats,
//! splices), so a regression that panics on a near-valid input fails here, in every CI run.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use rand::{Rng, SeedableRng};

/// Mutated inputs per target.
const MUTATIONS: usize = 20_000;

fn corpus_dir(target: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../fuzz/corpus")).join(target)
}

fn files(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut out: Vec<(String, Vec<u8>)> = entries
        .map(|e| e.unwrap().path())
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
        .collect();
    out.sort();
    out
}

/// A target's corpus (what libFuzzer kept) and its regressions (`fuzz/regressions/TARGET`: the
/// inputs that once crashed it, kept whether or not they add coverage, which `cmin` does not).
fn corpus(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = corpus_dir(target);
    let mut out = files(&dir);
    assert!(!out.is_empty(), "{}: no corpus", dir.display());
    let regressions = dir.join("../../regressions").join(target);
    out.extend(files(&regressions).into_iter().map(|(n, d)| (format!("regressions/{n}"), d)));
    out
}

/// Run a target; the panic message, if it panicked.
fn run(f: fn(&[u8]), data: &[u8]) -> Option<String> {
    catch_unwind(AssertUnwindSafe(|| f(data))).err().map(|p| {
        p.downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default()
    })
}

#[test]
fn every_corpus_entry_passes_its_target() {
    let mut failures = Vec::new();
    let mut n = 0;
    for (name, f) in ag_fuzz::TARGETS {
        for (file, data) in corpus(name) {
            n += 1;
            if let Some(msg) = run(*f, &data) {
                failures.push(format!("{name}/{file}: {msg}"));
            }
        }
    }
    assert!(failures.is_empty(), "{} of {n} corpus entries fail:\n{}", failures.len(), failures.join("\n"));
}

fn mutate(rng: &mut impl Rng, base: &[u8], other: &[u8]) -> Vec<u8> {
    let mut v = base.to_vec();
    for _ in 0..rng.gen_range(1..=4) {
        let len = v.len();
        match rng.gen_range(0..7) {
            0 if len > 0 => {
                let k = rng.gen_range(0..len);
                v[k] ^= 1 << rng.gen_range(0..8);
            }
            1 if len > 0 => {
                let k = rng.gen_range(0..len);
                v[k] = [0u8, 0xff, b'\n', b'"', b',', b'-', b'9', b'e', 0x02, 0x03, b'{', b']'][rng.gen_range(0..12)];
            }
            2 => {
                let k = rng.gen_range(0..=len);
                let bytes: Vec<u8> = (0..rng.gen_range(1..16)).map(|_| rng.gen()).collect();
                v.splice(k..k, bytes);
            }
            3 if len > 1 => {
                let a = rng.gen_range(0..len);
                let b = rng.gen_range(a..=len.min(a + 64));
                v.drain(a..b);
            }
            4 if len > 1 => {
                let a = rng.gen_range(0..len);
                let b = rng.gen_range(a..=len.min(a + 64));
                let chunk = v[a..b].to_vec();
                v.splice(b..b, chunk.iter().copied().cycle().take(chunk.len() * rng.gen_range(1..8)));
            }
            5 if !other.is_empty() => {
                let cut = rng.gen_range(0..=len);
                let from = rng.gen_range(0..other.len());
                v.truncate(cut);
                v.extend_from_slice(&other[from..]);
            }
            _ if len > 0 => v.truncate(rng.gen_range(0..len)),
            _ => v.push(rng.gen()),
        }
    }
    v
}

#[test]
fn a_short_seeded_mutation_run_of_every_target_finds_no_panic() {
    let mut failures = Vec::new();
    for (t, (name, f)) in ag_fuzz::TARGETS.iter().enumerate() {
        let entries = corpus(name);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1000 + t as u64);
        for k in 0..MUTATIONS {
            let base = &entries[rng.gen_range(0..entries.len())].1;
            let other = &entries[rng.gen_range(0..entries.len())].1;
            let input = mutate(&mut rng, base, other);
            if let Some(msg) = run(*f, &input) {
                // Keep the input for `cargo fuzz run TARGET FILE` and a new corpus entry.
                let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fuzz-failures");
                std::fs::create_dir_all(&dir).unwrap();
                let path = dir.join(format!("{name}-{k}"));
                std::fs::write(&path, &input).unwrap();
                failures.push(format!("{name} mutation {k} ({}): {msg}", path.display()));
            }
        }
    }
    assert!(failures.is_empty(), "{} mutated inputs panicked:\n{}", failures.len(), failures.join("\n"));
}
