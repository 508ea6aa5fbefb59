//! Measurement harness (not a test): a simulated night of one-hour OBs (LIFU and MOS in turn,
//! nominal conditions) in one process, each with random faults, printing one JSON line per OB
//! (its faults, outcome, largest correction, RSS, file descriptors) and a summary.
//!
//! `cargo run --release -p ag-harness --example soak [HOURS] [FAULTS_PER_OB] [SEED]`

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let hours: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(10);
    let faults: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3);
    let seed: u64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(1);
    let t0 = std::time::Instant::now();
    let obs = ag_harness::soak::soak(hours, 3600.0, faults, seed, &mut |o| {
        println!("{}", serde_json::to_string(o).unwrap());
    })
    .unwrap_or_else(|e| panic!("the soak stopped: {e}"));
    let rss: Vec<u64> = obs.iter().map(|o| o.rss_kib).collect();
    let (lo, hi) = (rss.iter().min().copied().unwrap_or(0), rss.iter().max().copied().unwrap_or(0));
    let second_half_growth = rss.get(rss.len() / 2).map(|m| (*rss.last().unwrap() as f64 / *m as f64) - 1.0);
    println!(
        "{}",
        serde_json::json!({
            "obs": obs.len(),
            "done": obs.iter().filter(|o| o.outcome == "done").count(),
            "faults": obs.iter().map(|o| o.faults.split(',').filter(|f| !f.is_empty()).count()).sum::<usize>(),
            "max_correction_arcsec": obs.iter().map(|o| o.max_correction_arcsec).fold(0.0, f64::max),
            "rss_kib_min": lo, "rss_kib_max": hi,
            "rss_growth_second_half": second_half_growth,
            "fds_first": obs.first().map(|o| o.fds), "fds_last": obs.last().map(|o| o.fds),
            "wall_s": t0.elapsed().as_secs_f64(),
        })
    );
}
