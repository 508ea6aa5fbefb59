//! Issue 4's seeded acceptance trials, a smaller number per scenario than the full 10 000 run
//! (`cargo run --release -p ag-match --example trials`, figures in BENCHMARKS.md), so the suite
//! stays fast. Requirements: at least 99.5 % correct and no wrong match accepted; with two stars,
//! never a wrong acceptance.

mod common;

use ag_match::{MatchConfig, Matcher};
use common::trials::{generate, judge, Scenario, Verdict};

fn run(scenario: Scenario, n: u64, method: &str) -> (u64, u64, u64) {
    let matcher = Matcher::new(MatchConfig::default());
    let (mut correct, mut wrong, mut refused) = (0, 0, 0);
    for seed in 0..n {
        let t = generate(scenario, 50_000 + seed);
        let r = match method {
            "hash" => matcher.hash(&t.measured, &t.reference),
            _ => matcher.auto(&t.measured, &t.reference, None),
        }
        .unwrap();
        match judge(&t, &r) {
            Verdict::Correct => correct += 1,
            Verdict::Wrong => wrong += 1,
            Verdict::Refused => refused += 1,
        }
    }
    (correct, wrong, refused)
}

fn assert_rate(scenario: Scenario, n: u64) {
    let (c, w, r) = run(scenario, n, "auto");
    assert_eq!(w, 0, "{scenario:?}: wrong accepted");
    assert!(c as f64 >= 0.995 * n as f64, "{scenario:?}: {c} correct, {r} refused of {n}");
}

#[test]
fn typical_fields() {
    assert_rate(Scenario::Typical, 1000);
}

#[test]
fn crowded_fields() {
    assert_rate(Scenario::Crowded, 200);
}

#[test]
fn sparse_fields() {
    assert_rate(Scenario::Sparse, 1000);
}

#[test]
fn off_axis_geometry() {
    assert_rate(Scenario::OffAxis, 1000);
}

#[test]
fn two_stars_never_wrong() {
    let (c, w, _) = run(Scenario::TwoStars, 1000, "auto");
    assert_eq!(w, 0);
    // Most two-star configurations in these sparse fields are unambiguous.
    assert!(c >= 750, "{c}");
}

#[test]
fn blind_hash_alone_matches_typical_fields() {
    let (c, w, _) = run(Scenario::Typical, 200, "hash");
    assert_eq!(w, 0);
    assert!(c >= 198, "{c}");
}
