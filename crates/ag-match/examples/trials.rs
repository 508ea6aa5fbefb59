//! Run issue 4's seeded acceptance trials and print the statistics.
//!
//! `cargo run --release -p ag-match --example trials -- [N] [METHOD]` (N per scenario, default
//! 10000; METHOD auto|vote|hash, default auto).

#[path = "../tests/common/trials.rs"]
mod trials;

use ag_match::{MatchConfig, Matcher};
use trials::{generate, judge, Scenario, Verdict};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(10_000);
    let method = args.get(2).cloned().unwrap_or_else(|| "auto".into());
    let matcher = Matcher::new(MatchConfig::default());
    for scenario in [Scenario::Typical, Scenario::Crowded, Scenario::Sparse, Scenario::OffAxis, Scenario::TwoStars] {
        let (mut correct, mut wrong, mut refused) = (0u64, 0u64, 0u64);
        let mut times = Vec::with_capacity(n as usize);
        for seed in 0..n {
            let t = generate(scenario, seed);
            let r = match method.as_str() {
                "vote" => matcher.vote(&t.measured, &t.reference),
                "hash" => matcher.hash(&t.measured, &t.reference),
                _ => matcher.auto(&t.measured, &t.reference, None),
            }
            .expect("valid input");
            times.push(r.elapsed.as_secs_f64() * 1e3);
            match judge(&t, &r) {
                Verdict::Correct => correct += 1,
                Verdict::Wrong => {
                    wrong += 1;
                    eprintln!("WRONG {scenario:?} seed {seed}: {} ({})", r.status.name(), r.message);
                }
                Verdict::Refused => {
                    refused += 1;
                    if std::env::var("SHOW_REFUSED").is_ok() {
                        eprintln!("REFUSED {scenario:?} seed {seed}: {} ({})", r.status.name(), r.message);
                    }
                }
            }
        }
        times.sort_by(|a, b| a.total_cmp(b));
        let med = times[times.len() / 2];
        let p99 = times[(times.len() * 99) / 100];
        println!(
            "{scenario:?}: {n} trials, correct {correct} ({:.2} %), wrong accepted {wrong}, refused {refused}; matching time median {med:.3} ms, 99th percentile {p99:.3} ms",
            100.0 * correct as f64 / n as f64
        );
    }
}
